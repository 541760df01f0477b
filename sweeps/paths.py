"""Parameter paths of the studies: a dotted path names one float parameter of a run
(`g.rho_b`, `g.alpha_init[0]`, `pid.kp`, `plant.mass`, `wind.gust_amplitude`,
`events.fault_gain[2]`, `sensing.latency`; the forms are listed in `sweeps.studies`).

Paths are checked against a `Setup` on the host (`check_path`, `validate_point` with
each component's own `make_params`) and applied inside the traced function
(`apply_paths`), so swept values are traced batch inputs and a sweep compiles once.
"""

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from gcjax import loop, sensing
from plants_jax import events as plant_events
from plants_jax import wind as wind_model
from sweeps import controller_kinds, plant_kinds
from sweeps.config import ConfigError
from sweeps.setups import Setup

_PATH_RE = re.compile(
    rf"^({'|'.join(controller_kinds.BUILT)}|plant|wind|events|sensing)(?:\.params)?"
    r"\.([A-Za-z_]\w*)(?:\[(\d+)\])?$"
)
#: the scenario sections of a path (the runs then carry loop.ScenarioEvents)
EVENT_SECTIONS = ("events", "sensing")
LATENCY_MAX = 1000


class ParamPath(NamedTuple):
    text: str
    section: str  # a built controller kind | plant | wind | events | sensing
    field: str
    index: int | None  # entry of a vector field; None = the whole field


def parse_path(text: Any, where: str) -> ParamPath:
    """Parse a dotted path; the error names `where` (the config key holding it)."""
    if not isinstance(text, str):
        raise ConfigError(f"config key {where} = {text!r}: must be a dotted path string")
    m = _PATH_RE.match(text.strip())
    if not m:
        raise ConfigError(
            f"config key {where} = {text!r}: must be a dotted path like "
            f"g.rho_b, g.alpha_init[0], pid.kp, plant.mass, wind.gust_amplitude, "
            f"events.fault_gain[0] or sensing.latency"
        )
    sec, field, idx = m.groups()
    return ParamPath(text.strip(), sec, field, None if idx is None else int(idx))


def params_of(setup: Setup, section: str) -> Any:
    """The base params a path's section points into (controller params: [n_ch, ...])."""
    if section in controller_kinds.BUILT:
        return setup.ctrl_params
    if section == "plant":
        return setup.plant_params
    if section in EVENT_SECTIONS:
        ev = neutral_events(setup)
        return ev.plant if section == "events" else ev.sensing
    return wind_model.none()


def neutral_events(setup: Setup) -> loop.ScenarioEvents:
    """loop.ScenarioEvents that change nothing (host arrays): what a grid with events.* or
    sensing.* paths starts every run from."""
    if not plant_events.supports(setup.plant):
        raise ConfigError(
            f"config key experiment.plant = {setup.plant.name!r}: scenario "
            f"paths need a plant with payload and fault models "
            f"({', '.join(plant_kinds.with_events())})"
        )
    dtype = np.asarray(jax.tree_util.tree_leaves(setup.plant_params)[0]).dtype
    se = jax.tree_util.tree_map(np.asarray, sensing.neutral(len(setup.channels), dtype))
    return loop.ScenarioEvents(plant_events.neutral(setup.plant, setup.plant_params), se)


def max_latency(paths: Sequence[ParamPath], points: ArrayLike) -> int:
    """The latency buffer a grid needs: the largest swept sensing.latency (0 if none)."""
    cols = [j for j, p in enumerate(paths) if (p.section, p.field) == ("sensing", "latency")]
    return int(max((np.max(np.asarray(points)[:, j]) for j in cols), default=0))


def check_path(setup: Setup, path: ParamPath, where: str) -> int:
    """Check the path against the setup; returns the number of entries it names."""
    if path.section in controller_kinds.BUILT and path.section != setup.kind:
        raise ConfigError(
            f"config key {where} = {path.text!r}: this study runs the "
            f"{setup.kind} controller (a {path.section}.* path needs "
            f'controller = "{path.section}")'
        )
    tmpl = params_of(setup, path.section)
    fields = tuple(f for f in tmpl._fields if not (path.section == "events" and f == "scale"))
    if path.section == "events" and path.field == "scale":
        raise ConfigError(
            f"config key {where} = {path.text!r}: sweep the plant's own fields "
            f"instead (plant.<field>): that is the randomisation"
        )
    if path.field not in fields:
        raise ConfigError(
            f"config key {where} = {path.text!r}: unknown field {path.field!r} "
            f"of {path.section} (allowed: {', '.join(fields)})"
        )
    if path.section in controller_kinds.BUILT and path.field == "dt":
        raise ConfigError(
            f"config key {where} = {path.text!r}: {path.section}.dt follows "
            f"the plant step (set experiment.dt)"
        )
    leaf = np.asarray(getattr(tmpl, path.field))
    if not (np.issubdtype(leaf.dtype, np.floating) or path.text == "sensing.latency"):
        raise ConfigError(f"config key {where} = {path.text!r}: not a float parameter")
    shape = leaf.shape[1:] if path.section in controller_kinds.BUILT else leaf.shape
    size = int(np.prod(shape)) if shape else 1
    if path.index is not None:
        if not shape:
            raise ConfigError(
                f"config key {where} = {path.text!r}: {path.field} is a scalar (no [index])"
            )
        if path.index >= shape[-1]:
            raise ConfigError(
                f"config key {where} = {path.text!r}: index {path.index} out "
                f"of range (length {shape[-1]})"
            )
        return 1
    return size


def entries(setup: Setup, path: ParamPath) -> list[ParamPath]:
    """The scalar entries a path names: itself, or one path per entry of a vector field."""
    tmpl = np.asarray(getattr(params_of(setup, path.section), path.field))
    shape = tmpl.shape[1:] if path.section in controller_kinds.BUILT else tmpl.shape
    if path.index is not None or not shape:
        return [path]
    return [
        ParamPath(f"{path.section}.{path.field}[{i}]", path.section, path.field, i)
        for i in range(shape[-1])
    ]


def base_value(setup: Setup, path: ParamPath) -> float:
    """The base value of a scalar entry (channel 0 for controller fields)."""
    leaf = np.asarray(getattr(params_of(setup, path.section), path.field))
    if path.section in controller_kinds.BUILT:
        leaf = leaf[0]
    return float(leaf if path.index is None else leaf[..., path.index])


def _set_leaf(leaf, index, value):
    value = jnp.asarray(value, leaf.dtype)
    if index is None:
        return jnp.broadcast_to(value, leaf.shape)
    return leaf.at[..., index].set(value)


def apply_paths(
    paths: Sequence[ParamPath],
    values: jax.Array,
    plant_params: Any,
    ctrl_params: Any,
    scenario: loop.Scenario,
) -> tuple[Any, Any, loop.Scenario]:
    """Write `values[j]` (traced scalars) at `paths[j]` into ONE run's inputs (controller
    params [n_ch, ...]: every channel). Returns (plant_params, ctrl_params, scenario)."""
    for j, p in enumerate(paths):
        v = values[j]
        if p.section in controller_kinds.BUILT:
            ctrl_params = ctrl_params._replace(
                **{p.field: _set_leaf(getattr(ctrl_params, p.field), p.index, v)}
            )
        elif p.section == "plant":
            plant_params = plant_params._replace(
                **{p.field: _set_leaf(getattr(plant_params, p.field), p.index, v)}
            )
        elif p.section in EVENT_SECTIONS:
            ev = scenario.events
            part = ev.plant if p.section == "events" else ev.sensing
            part = part._replace(**{p.field: _set_leaf(getattr(part, p.field), p.index, v)})
            scenario = scenario._replace(
                events=ev._replace(**{"plant" if p.section == "events" else "sensing": part})
            )
        else:
            w = scenario.wind
            scenario = scenario._replace(
                wind=w._replace(**{p.field: _set_leaf(getattr(w, p.field), p.index, v)})
            )
    return plant_params, ctrl_params, scenario


#: allowed values of the scenario fields a grid may sweep: (lo, hi, integer)
SCENARIO_RANGES = {
    "payload_t": (0.0, math.inf, False),
    "payload_mass": (0.0, math.inf, False),
    "payload_pos": (-1.0, 1.0, False),
    "fault_t": (0.0, math.inf, False),
    "fault_gain": (0.0, 1.0, False),
    "t_on": (0.0, math.inf, False),
    "latency": (0, LATENCY_MAX, True),
    "noise_std": (0.0, math.inf, False),
    "drop_start": (0.0, 1.0, False),
    "drop_stop": (0.0, 1.0, False),
    "rate_limit": (0.0, math.inf, False),
}


def _check_scenario_value(p, v):
    lo, hi, integer = SCENARIO_RANGES[p.field]
    if (
        (integer and float(v) != int(v))
        or not lo <= v <= hi
        or (p.field in ("drop_stop", "rate_limit") and not v > 0)
    ):
        kind = "an integer" if integer else "a number"
        rng = f"({lo:g}, {hi:g}]" if p.field in ("drop_stop", "rate_limit") else f"[{lo:g}, {hi:g}]"
        raise ValueError(f"{p.text} = {v!r}: must be {kind} in {rng}")  # prefixed below


def _host_fields(tree, channel=None):
    def get(f):
        x = np.asarray(getattr(tree, f))
        return x if channel is None else x[channel]

    return {f: get(f) for f in tree._fields}


def _set_host(fields, path, value):
    arr = np.array(fields[path.field], dtype=float)
    if path.index is None:
        arr[...] = value
    else:
        arr[..., path.index] = value
    fields[path.field] = arr


def validate_point(setup: Setup, point: Mapping[ParamPath, float], where: str) -> None:
    """Check one combination {ParamPath: value} with each component's own validator.

    wind.* paths are checked on the no-wind defaults with the value set.
    """
    by_section = {}
    for p, v in point.items():
        by_section.setdefault(p.section, []).append((p, v))
    text = ", ".join(f"{p.text} = {v!r}" for p, v in point.items())
    try:
        for sec, items in by_section.items():
            if sec in controller_kinds.BUILT:
                for ch in range(len(setup.channels)):
                    fields = _host_fields(setup.ctrl_params, ch)
                    for p, v in items:
                        _set_host(fields, p, v)
                    setup.params_check(fields)
            elif sec in EVENT_SECTIONS:
                for p, v in items:
                    _check_scenario_value(p, v)
            elif sec == "plant":
                fields = _host_fields(setup.plant_params)
                for p, v in items:
                    _set_host(fields, p, v)
                setup.plant.make_params(**{k: float(x) for k, x in fields.items()})
            else:
                fields = _host_fields(wind_model.none())
                for p, v in items:
                    _set_host(fields, p, v)
                wind_model.make_params(**fields)
    except ValueError as exc:
        raise ConfigError(f"config {where}: {text}: {str(exc).splitlines()[0]}") from None


__all__ = [
    "ParamPath",
    "parse_path",
    "params_of",
    "neutral_events",
    "max_latency",
    "check_path",
    "entries",
    "base_value",
    "apply_paths",
    "validate_point",
    "SCENARIO_RANGES",
    "EVENT_SECTIONS",
    "LATENCY_MAX",
]
