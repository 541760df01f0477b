"""The scenario suite's classes (docs/scenarios.md): each class table checked on the host
(one-line errors naming the key), and each class's draws over N seeds: the plant
randomisation (factors or values, checked against the physics: positive inertia, the
triangle inequalities), payload, actuator fault, sensing impairments, and the suite's
winds. Everything here runs before anything is compiled."""

import math
from typing import Any

import numpy as np

from gcjax import loop, sensing
from plants_jax import Plant
from plants_jax import events as plant_events
from plants_jax.wind import WindParams
from sweeps import montecarlo
from sweeps.config import ConfigError
from sweeps.paths import LATENCY_MAX

#: a class's keys and their neutral defaults (docs/scenarios.md)
CLASS_KEYS = {
    "randomise": {},  # plant field -> [lo, hi] factor on its nominal value
    "randomise_abs": {},  # plant field -> [lo, hi] value
    "payload_mass": [0.0, 0.0],  # kg added at event_time
    "payload_x": [0.0, 0.0],  # m, body-frame position of the payload
    "payload_y": [0.0, 0.0],
    "payload_z": [0.0, 0.0],
    "fault_actuator": -1,  # rotor / wing index (0-based); -1: drawn per seed
    "fault_efficiency": [100.0, 100.0],  # % of nominal authority left after event_time
    "latency": 0,  # control steps
    "noise_std": [0.0],  # extra measurement noise σ per channel (one: all)
    "dropout_rate": 0.0,  # probability per step that a dropout burst starts
    "dropout_length": 1.0,  # mean burst length, control steps (>= 1)
    "rate_limit": [0.0],  # |du/dt| per channel, u per s (0: none; one: all)
}


# --------------------------------------------------------------------------- config checks


def _key(cls, k):
    return f"scenarios.classes.{cls}.{k}"


def _number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _span(key, v, lo=-math.inf, hi=math.inf, what=""):
    if (
        not isinstance(v, list)
        or len(v) != 2
        or not all(_number(x) for x in v)
        or v[0] > v[1]
        or v[0] < lo
        or v[1] > hi
    ):
        rng = f" within [{lo:g}, {hi:g}]" if (lo, hi) != (-math.inf, math.inf) else ""
        raise ConfigError(
            f"config key {key} = {v!r}: must be [lo, hi] with finite lo <= hi{rng}{what}"
        )
    return float(v[0]), float(v[1])


def per_channel(key: str, v: Any, n_ch: int, lo: float = 0.0) -> np.ndarray:
    if (
        not isinstance(v, list)
        or len(v) not in (1, n_ch)
        or not all(_number(x) for x in v)
        or any(x < lo for x in v)
    ):
        raise ConfigError(
            f"config key {key} = {v!r}: must be a list of 1 or {n_ch} finite "
            f"numbers >= {lo:g} (one per channel)"
        )
    return np.broadcast_to(np.asarray(v, float), (n_ch,)).copy()


def scalar(key: str, v: Any, lo: float, hi: float = math.inf, integer: bool = False) -> int | float:
    ok = (isinstance(v, int) and not isinstance(v, bool)) if integer else _number(v)
    if not ok or v < lo or v > hi:
        kind = "an integer" if integer else "a number"
        raise ConfigError(f"config key {key} = {v!r}: must be {kind} in [{lo:g}, {hi:g}]")
    return v


def check_class(cls: str, table: Any, plant: Plant, n_ch: int) -> dict[str, Any]:
    """A class table with its neutral defaults filled in and every value checked."""
    if not isinstance(table, dict):
        raise ConfigError(f"config key scenarios.classes.{cls} = {table!r}: must be a table")
    for k in table:
        if k not in CLASS_KEYS:
            raise ConfigError(
                f"config key {_key(cls, k)}: unknown (allowed here: "
                f"{', '.join(sorted(CLASS_KEYS))})"
            )
    c = {**{k: v for k, v in CLASS_KEYS.items()}, **table}
    for k in ("randomise", "randomise_abs"):
        if not isinstance(c[k], dict):
            raise ConfigError(
                f"config key {_key(cls, k)} = {c[k]!r}: must be a table of field = [lo, hi]"
            )
    _span(_key(cls, "payload_mass"), c["payload_mass"], lo=0.0)
    for k in ("payload_x", "payload_y", "payload_z"):
        _span(_key(cls, k), c[k], lo=-1.0, hi=1.0)
    n_act = plant.events.n_actuators
    scalar(_key(cls, "fault_actuator"), c["fault_actuator"], -1, n_act - 1, integer=True)
    _span(
        _key(cls, "fault_efficiency"),
        c["fault_efficiency"],
        lo=0.0,
        hi=100.0,
        what=" (% of nominal)",
    )
    scalar(_key(cls, "latency"), c["latency"], 0, LATENCY_MAX, integer=True)
    c["noise_std"] = per_channel(_key(cls, "noise_std"), c["noise_std"], n_ch)
    c["rate_limit"] = per_channel(_key(cls, "rate_limit"), c["rate_limit"], n_ch)
    scalar(_key(cls, "dropout_rate"), c["dropout_rate"], 0.0, 1.0)
    scalar(_key(cls, "dropout_length"), c["dropout_length"], 1.0)
    return c


def _targets(plant, pp, name, key):
    """[(field, index or None)] a randomisation name scales."""
    aliases = dict(plant.events.aliases)
    alias = aliases.get(name)
    if alias is not None:
        return [a if isinstance(a, tuple) else (a, None) for a in alias]
    if name not in pp._fields:
        allowed = sorted(set(pp._fields) | set(aliases))
        raise ConfigError(f"config key {key}: unknown plant field (allowed: {', '.join(allowed)})")
    return [(name, None)]


def draw_scale(
    cls: str,
    c: dict[str, Any],
    plant: Plant,
    pp: Any,
    n: int,
    rng: np.random.Generator,
    plant_over: dict[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """(scale tree with [n] leading, host) of a class's randomisation; every draw checked by
    the plant's make_params and the inertia rule (docs/scenarios.md)."""
    base = {f: np.asarray(getattr(pp, f), float) for f in pp._fields}
    scale = {f: np.ones((n,) + base[f].shape) for f in pp._fields}
    spans = []  # (key, span, field, index) of every drawn name, in config order
    for kind in ("randomise", "randomise_abs"):
        for name, span in c[kind].items():
            key = f"{_key(cls, kind)}.{name}"
            lo, hi = _span(key, span, lo=0.0 if kind == "randomise" else -math.inf)
            draw = rng.uniform(lo, hi, size=n)
            for field, idx in _targets(plant, pp, name, key):
                b = base[field] if idx is None else base[field][idx]
                if kind == "randomise_abs":
                    if np.any(np.asarray(b) == 0):
                        raise ConfigError(
                            f"config key {key} = {span!r}: the nominal "
                            f"{field} is 0; use randomise (a factor) on a "
                            f"non-zero field"
                        )
                    if np.ndim(b):
                        raise ConfigError(
                            f"config key {key} = {span!r}: {field} is a "
                            f"vector; set one entry (e.g. inertia_xx)"
                        )
                    f = draw / b
                else:
                    f = draw
                if idx is None:
                    scale[field] = scale[field] * f.reshape((n,) + (1,) * base[field].ndim)
                else:
                    scale[field][:, idx] = scale[field][:, idx] * f
                spans.append((key, span, field, idx))
    if spans:
        check_draws(cls, plant, pp, base, scale, spans, n, plant_over or {})
    return scale


def _culprit(spans, touches):
    """(key, span) of the last drawn name that `touches(field, index)`, else of the first."""
    hits = [sp for sp in spans if touches(sp[2], sp[3])]
    return (hits[-1] if hits else spans[0])[:2]


def check_draws(
    cls: str,
    plant: Plant,
    pp: Any,
    base: dict[str, np.ndarray],
    scale: dict[str, np.ndarray],
    spans: list[tuple[str, list[float], str, int | None]],
    n: int,
    plant_over: dict[str, Any],
) -> None:
    """Every drawn plant passes the plant's own checks, and its principal inertia stays
    physical: positive, and the triangle inequalities hold (where the nominal airframe
    already breaks one, a draw may break it no further)."""
    nominal = plant_events.triangle_defect(plant_events.principal_inertia(plant, pp))
    limit = max(0.0, nominal) + 1e-6  # float32 params round at ~6e-8
    drawn = {sp[2] for sp in spans}
    axes = ("inertia_xx", "inertia_yy", "inertia_zz")
    for i in range(n):
        # the config's own plant table + the drawn fields (the others keep their defaults:
        # the float32 round trip of every field would trip the range checks at their ends)
        fields = {**plant_over, **{f: base[f] * scale[f][i] for f in drawn}}
        try:
            row = plant.make_params(
                **{f: (float(v) if np.ndim(v) == 0 else v) for f, v in fields.items()}
            )
        except ValueError as exc:
            bad = str(exc).split(" ", 1)[0].split(".")[-1]
            key, span = _culprit(spans, lambda f, j: f == bad)
            raise ConfigError(
                f"config key {key} = {span!r}: seed {i} draws {str(exc).splitlines()[0]}"
            ) from None
        inert = plant_events.principal_inertia(plant, row)
        d = plant_events.triangle_defect(inert)
        if d > limit:
            c = int(
                np.argmax(
                    [
                        (inert[c] - inert[a] - inert[b]) / inert[c]
                        for a, b, c in ((1, 2, 0), (0, 2, 1), (0, 1, 2))
                    ]
                )
            )
            key, span = _culprit(
                spans, lambda f, j: f == axes[c] or (f == "inertia_body" and j in (None, c))
            )
            raise ConfigError(
                f"config key {key} = {span!r}: seed {i} draws principal inertia "
                f"{np.array2string(inert, precision=4, separator=', ')}, which breaks "
                f"{axes[c]} <= the sum of the other two by {d:.3g} of it: must be physical "
                f"(positive definite, triangle inequalities; the nominal airframe's defect is "
                f"{max(nominal, 0.0):.3g}); narrow the range"
            )


def draw_events(
    cls: str,
    c: dict[str, Any],
    plant: Plant,
    pp: Any,
    n: int,
    event_time: float,
    dtype: np.dtype,
    rng: np.random.Generator,
    plant_over: dict[str, Any] | None = None,
) -> tuple[loop.ScenarioEvents, dict[str, np.ndarray]]:
    """(loop.ScenarioEvents with [n] leading, host arrays; draws dict of [n] arrays)."""
    scale = draw_scale(cls, c, plant, pp, n, rng, plant_over)
    n_act = plant.events.n_actuators
    n_ch = len(plant.channels)
    d = {"payload_mass": rng.uniform(*c["payload_mass"], size=n)}
    pos = np.stack(
        [rng.uniform(*c[k], size=n) for k in ("payload_x", "payload_y", "payload_z")], -1
    )
    d["fault_efficiency"] = rng.uniform(*c["fault_efficiency"], size=n)
    idx = (
        rng.integers(0, n_act, size=n)
        if c["fault_actuator"] < 0
        else np.full(n, c["fault_actuator"])
    )
    gain = np.ones((n, n_act))
    gain[np.arange(n), idx] = d["fault_efficiency"] / 100.0
    faulty = np.any(gain != 1.0, axis=1)
    d["fault_actuator"] = np.where(faulty, idx, -1)
    on = np.full(n, event_time)
    never = np.full(n, np.inf)
    pe = plant_events.PlantEvents(
        type(pp)(**{f: scale[f].astype(dtype) for f in pp._fields}),
        np.where(d["payload_mass"] > 0, on, never).astype(dtype),
        d["payload_mass"].astype(dtype),
        pos.astype(dtype),
        np.where(faulty, on, never).astype(dtype),
        gain.astype(dtype),
    )
    rate = np.where(c["rate_limit"] > 0, c["rate_limit"], np.inf)
    se = sensing.SensingParams(
        on.astype(dtype),
        np.full(n, c["latency"], np.int32),
        np.broadcast_to(c["noise_std"], (n, n_ch)).astype(dtype),
        np.full(n, c["dropout_rate"], dtype),
        np.full(n, 1.0 / c["dropout_length"], dtype),
        np.broadcast_to(rate, (n, n_ch)).astype(dtype),
    )
    for k, f in (("payload_x", 0), ("payload_y", 1), ("payload_z", 2)):
        d[k] = pos[:, f]
    for f in pp._fields:
        s = scale[f].reshape(n, -1)
        for j in range(s.shape[1]):
            if np.any(s[:, j] != 1.0):
                d[f"scale.{f}" + (f"[{j}]" if s.shape[1] > 1 else "")] = s[:, j]
    return loop.ScenarioEvents(pe, se), d


def suite_winds(sc: dict[str, Any], n: int, seed: int) -> WindParams:
    """The suite's winds: Dryden turbulence only (the Monte Carlo draw without a gust)."""
    mc = {k: [0.0, 0.0] for k in montecarlo.RANGES}
    mc.update(
        gust_ramp_up=[1.0, 1.0],
        turbulence=sc["turbulence"],
        altitude=sc["altitude"],
        airspeed=sc["airspeed"],
    )
    try:
        return montecarlo.draw_winds(mc, n, seed)[0]
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("montecarlo.", "scenarios.")) from None


__all__ = [
    "CLASS_KEYS",
    "check_class",
    "draw_scale",
    "check_draws",
    "draw_events",
    "suite_winds",
    "scalar",
    "per_channel",
]
