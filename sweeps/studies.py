"""Shared pieces of the batch studies: config sections, time segments, batched inputs,
per-run metrics and tables of `grid`, `montecarlo`, `grad`; with the parameter paths
(`sweeps/paths.py`), the setups (`sweeps/setups.py`) and the command-line plumbing
(`sweeps/study_command.py`), which it re-exports.

A parameter path names a float parameter of one run by a dotted path:

    g.rho_b            G-controller field (short for g.params.rho_b), every channel
    g.alpha_init[0]    one entry of a vector field (g.alpha_init alone: every entry)
    pid.kp             PID field (pid.params.kp)
    plant.mass         plant parameter
    wind.gust_amplitude  wind parameter of the scenario
    events.fault_gain[2] scenario event (plants_jax.events.PlantEvents: payload_t,
                       payload_mass, payload_pos, fault_t, fault_gain; docs/scenarios.md)
    sensing.latency    scenario sensing (gcjax.sensing.SensingParams: t_on, latency,
                       noise_std, drop_start, drop_stop, rate_limit)

Paths are applied INSIDE the traced function (`apply_paths`), so swept values are
traced batch inputs and a sweep compiles once. Values are checked on the host first,
by the component's own `make_params`, so a bad value fails before anything runs.
"""

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import loop, metrics
from gcjax.references import RefParams
from plants_jax import wind as wind_model
from sweeps import build, controller_kinds, execution
from sweeps.config import FREE, ConfigError, check_choice

# a study's pieces, importable from here as one namespace
from sweeps.paths import (
    EVENT_SECTIONS,
    SCENARIO_RANGES,
    ParamPath,
    apply_paths,
    base_value,
    check_path,
    entries,
    max_latency,
    neutral_events,
    params_of,
    parse_path,
    validate_point,
)
from sweeps.setups import Setup, build_setup, simulator
from sweeps.study_command import (
    Opened,
    add_common_arguments,
    load_config,
    open_study,
    plots_enabled,
    pyplot,
    write_summary,
)

EXECUTION_SCHEMA = {"chunk_size": 64, "x64": False}
#: grid and montecarlo also split each run's horizon in time (`time_segments`); 0 = off
TIMED_EXECUTION_SCHEMA = {**EXECUTION_SCHEMA, "time_chunk": 0.0}
OUTPUT_SCHEMA = {"dir": "", "plots": True}
#: the wind every run of a grid / grad study faces (Monte Carlo draws its own)
WIND_SCHEMA = {
    "gust": False,  # the [gust] table's discrete 1-cosine gust
    "turbulence": "none",  # none | light | moderate | severe (Dryden)
    "altitude": 10.0,  # m, for the Dryden scales
    "airspeed": 0.0,
}  # m/s the turbulence sweeps past; 0 = W20
TURBULENCE = ("none", "light", "moderate", "severe")


def base_schema(*extra_sections: tuple[str, Any]) -> dict[str, Any]:
    """experiment, plant, the built controllers' sections, wind, gust, execution, output +
    the given sections."""
    schema = {
        "experiment": build.EXPERIMENT_SCHEMA,
        "plant": FREE,
        **{n: controller_kinds.REGISTRY[n].schema for n in controller_kinds.BUILT},
        "wind": WIND_SCHEMA,
        "gust": build.GUST_SCHEMA,
        "execution": EXECUTION_SCHEMA,
        "output": OUTPUT_SCHEMA,
    }
    for name, sec in extra_sections:
        schema[name] = sec
    return schema


# --------------------------------------------------------------------------- time segments


def time_segments(cfg: dict[str, Any], setup: Setup) -> int:
    """Segments per run from `execution.time_chunk` (s; 0 = the whole horizon at once):
    it must be a whole number of recorded blocks (record_every x dt) dividing the horizon."""
    tc = cfg["execution"].get("time_chunk", 0.0)
    if tc == 0:
        return 1
    block_s = setup.record_every * setup.dt
    n_blocks = setup.horizon_steps // setup.record_every
    blocks = round(tc / block_s) if tc > 0 else 0
    if blocks < 1 or abs(blocks * block_s - tc) > 1e-9 * max(1.0, tc) or n_blocks % blocks:
        raise ConfigError(
            f"config key execution.time_chunk = {tc!r}: must be 0 (off) or a "
            f"whole number of recorded blocks of {block_s:g} s (record_every x "
            f"dt) dividing the horizon of {n_blocks} blocks "
            f"({n_blocks * block_s:g} s)"
        )
    return n_blocks // blocks


def run_chunks(
    study: "Opened",
    split: execution.TimeSplit,
    batch: Any,
    shared: Any,
    segments: int,
    desc: str,
    **kw: Any,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """`execution.run_chunks` of a study's batch: its folder, identity and chunk size
    from `study`, `segments` from `time_segments`; `kw`: quiet and the test delays."""
    return execution.run_chunks(
        split,
        batch,
        out_dir=study.out_dir,
        chunk_size=study.cfg["execution"]["chunk_size"],
        study_id=study.study_id,
        shared=shared,
        desc=desc,
        time_segments=segments,
        **kw,
    )


def time_split(
    sims: dict[str, loop.Simulator],
    inputs: Callable[[Any, Any], tuple],
    finish: Callable[..., dict[str, Any]],
) -> execution.TimeSplit:
    """A study's chunk function, cut at the loop's carry (`execution.TimeSplit`).

    sims: name -> simulate (one horizon and stride); inputs(row, shared) -> (plant_params,
    {name: ctrl_params}, scenario) of one row; finish(row, shared, {name: Trace}) -> dict
    of that row's results from its whole traces. Every stage is vmapped over the rows by
    itself, so every carry leaf is per row and the horizon in one piece or in segments
    runs the same arithmetic (docs/scaling.md, "Time segments").
    """
    n_blocks = {s.n_blocks for s in sims.values()}
    if len(n_blocks) != 1:
        raise ValueError(f"simulators with different numbers of blocks {sorted(n_blocks)}")

    def start_row(row, shared):
        pp, cps, sc = inputs(row, shared)
        return {k: s.start(pp, cps[k], sc) for k, s in sims.items()}

    def advance_row(carry, row, shared, n):
        pp, cps, sc = inputs(row, shared)
        out = {k: s.advance(carry[k], pp, cps[k], sc, n) for k, s in sims.items()}
        return {k: o[0] for k, o in out.items()}, {k: o[1] for k, o in out.items()}

    def finish_row(carry, records, row, shared):
        return finish(row, shared, {k: s.finish(carry[k], records[k]) for k, s in sims.items()})

    def advance(carry, batch, shared, n_blocks):
        return jax.vmap(lambda c, b, sh: advance_row(c, b, sh, n_blocks), in_axes=(0, 0, None))(
            carry, batch, shared
        )

    return execution.TimeSplit(
        jax.vmap(start_row, in_axes=(0, None)),
        advance,
        jax.vmap(finish_row, in_axes=(0, 0, 0, None)),
        n_blocks.pop(),
    )


# --------------------------------------------------------------------------- scenarios


def scenario_wind(cfg: dict[str, Any]) -> wind_model.WindParams:
    """The study's wind (section `wind` + `gust`): WindParams for every run."""
    w = cfg["wind"]
    kind = check_choice("wind.turbulence", w["turbulence"], TURBULENCE)
    over = {}
    if w["gust"]:
        g = build.wind_for(cfg["gust"], True)
        over = {f: np.asarray(getattr(g, f)) for f in g._fields if f.startswith("gust_")}
    try:
        if kind == "none":
            return wind_model.make_params(**over)
        kw = dict(level=kind, altitude=w["altitude"], **over)
        if w["airspeed"] > 0:
            kw["airspeed"] = w["airspeed"]
        return wind_model.dryden(**kw)
    except ValueError as exc:
        raise ConfigError(f"config wind: {str(exc).splitlines()[0]}") from None


def check_references(refs: Any, where: str) -> list[str]:
    """A non-empty list of known reference ids."""
    if not isinstance(refs, list) or not refs or not all(isinstance(r, str) for r in refs):
        raise ConfigError(
            f"config key {where} = {refs!r}: must be a non-empty list of reference ids"
        )
    for i, r in enumerate(refs):
        build.check_reference_id(r, f"{where}[{i}]")
    return refs


def reference_params(setup: Setup, name: str, where: str) -> RefParams:
    """Per-channel RefParams of one reference id: the plant's first channel follows it,
    the others hold 0 (a single-channel study is the common case)."""
    try:
        return build.reference_set(setup.plant, {setup.channels[0]: name})
    except ConfigError as exc:
        raise ConfigError(f"config key {where}: {str(exc).removeprefix('config ')}") from None


def keys(seed: int, n: int) -> np.ndarray:
    """n PRNG keys (turbulence and sensor noise) of a study, as a host array."""
    return np.asarray(jax.random.split(jax.random.PRNGKey(int(seed)), int(n)))


def stack_host(trees: Sequence[Any]) -> Any:
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


# --------------------------------------------------------------------------- metrics


G_COUNTERS = ("n_grown", "n_pruned", "n_merged", "n_overflow", "n_repairs")
METRICS = (
    "rmse",
    "ise",
    "effort",
    "rise_time",
    "settling_time",
    "t90",
    "max_abs_u",
    "final_rules",
    "max_rules",
    "mean_rules",
    "nonfinite",
    "blown_up",
    "diverged_at",
)


def run_metrics(
    trace: loop.Trace, ref_params: RefParams, dt: float, with_counters: bool
) -> dict[str, jax.Array]:
    """Per-run scalars: dict of [n_ch] arrays (metrics, and the G counters) and `diverged`.

    A diverged run's error metrics (RMSE, ∫e², ∫u², times, max |u|) are NaN, its
    `diverged_at` the time its plant froze; `blown_up` is `metrics.BLOWUP_FACTOR`'s flag.
    """
    s = metrics.summarize_trace(trace, ref_params)
    out = {k: s[k] for k in METRICS if k in s}
    nan = jnp.asarray(jnp.nan, trace.sum_e2.dtype)
    out["ise"] = jnp.where(trace.diverged, nan, trace.sum_e2 * dt)
    out["effort"] = jnp.where(trace.diverged, nan, trace.sum_u2 * dt)
    if with_counters:
        for c in G_COUNTERS:
            out[c] = getattr(trace.ctrl_state, c)
    out["diverged"] = trace.diverged
    return out


def failed_runs(res: Mapping[str, np.ndarray], prefix: str = "") -> np.ndarray:
    """[N] bool: the run diverged, went non-finite or blew up on any channel."""

    def any_ch(key):
        v = np.asarray(res[f"{prefix}{key}"])
        return v.reshape(v.shape[0], -1).any(-1)

    return np.asarray(res[f"{prefix}diverged"]) | any_ch("nonfinite") | any_ch("blown_up")


def channel_columns(name: str, arr: np.ndarray, channels: Sequence[str]) -> dict[str, np.ndarray]:
    """{column: [N]} of a per-run [N] or [N, n_ch] array: `name` for one channel,
    `name.<channel>` for several."""
    arr = np.asarray(arr)
    if arr.ndim == 1:
        return {name: arr}
    if arr.shape[1] == 1:
        return {name: arr[:, 0]}
    return {f"{name}.{ch}": arr[:, i] for i, ch in enumerate(channels)}


def _cell(x):
    if isinstance(x, (bool, np.bool_)):
        return str(int(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return repr(float(x))
    return str(x)


def write_csv(path: Path | str, columns: dict) -> None:
    """One row per entry of the [N] columns (floats written in full precision), atomically."""
    names = list(columns)
    cols = [np.asarray(columns[k]) for k in names]
    n = len(cols[0]) if cols else 0
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for i in range(n):
        w.writerow([_cell(c[i]) for c in cols])
    execution.atomic_write_text(path, buf.getvalue())


__all__ = [
    "EXECUTION_SCHEMA",
    "TIMED_EXECUTION_SCHEMA",
    "time_segments",
    "time_split",
    "run_chunks",
    "OUTPUT_SCHEMA",
    "WIND_SCHEMA",
    "base_schema",
    "ParamPath",
    "parse_path",
    "Setup",
    "build_setup",
    "simulator",
    "check_path",
    "entries",
    "base_value",
    "apply_paths",
    "validate_point",
    "scenario_wind",
    "check_references",
    "reference_params",
    "keys",
    "stack_host",
    "run_metrics",
    "failed_runs",
    "params_of",
    "channel_columns",
    "write_csv",
    "add_common_arguments",
    "Opened",
    "load_config",
    "open_study",
    "write_summary",
    "plots_enabled",
    "pyplot",
    "G_COUNTERS",
    "METRICS",
    "EVENT_SECTIONS",
    "neutral_events",
    "max_latency",
    "SCENARIO_RANGES",
]
