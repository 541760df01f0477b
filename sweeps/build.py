"""Build plants, controllers, wind and scenarios from checked config tables.

Shared by every command. The config sections it reads (schemas below) are the same
in the paper experiment and the studies, so a study config can reuse a paper config.
"""

import math
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import gcjax
from gcjax import loop, pid, references, ts_fuzzy
from plants_jax import Plant, integrate, wind
from gcjax.validate import InputError
from sweeps import plant_kinds
from sweeps.config import FREE, ConfigError, check_choice

EXPERIMENT_SCHEMA = {
    "plant": "fwmav",  # a name in sweeps.plant_kinds.REGISTRY
    "fidelity": "averaged",  # fwmav: resolved | averaged
    "attitude": "hold",  # fwmav: hold | free
    "dt": 0.0,  # control step, s; 0 = the plant's default
    "n_sub": 1,  # RK4 sub-steps per control step
    "horizon": 100.0,  # s
    "record_every": 1,  # record every m-th step
    "seed": 0,
}
G_SCHEMA = {
    "spec": {
        "capacity": 16,
        "features": ["e", "edot"],
        "g_mode": "global",
        "prune": False,
        "merge": False,
        "width_init": "kfs",
        "consequent_inputs": [],  # [] = the premise features (the paper)
        "g_law": "paper",
        "alpha_law": "paper",
        "alpha_leak": "sigma",
        "learn": ["consequents", "alpha", "structure"],
    },
    "params": FREE,  # gcjax.make_params overrides shared by every channel
    "channels": FREE,  # channel name -> overrides for that channel only
}
PID_SCHEMA = {"params": FREE, "channels": FREE, "found_by": ""}
TS_SCHEMA = {
    "n_rules": 5,
    "inputs": ["e", "edot"],
    "consequents": "local",
    "ridge": 1e-6,
    "train_references": ["step_0_10", "sq01_a4", "sine1", "custom"],
    "found_by": "",
}
GUST_SCHEMA = {
    "amplitude": 40.0,
    "direction": [1.0, 0.0, 0.0],
    "start": 2.0,
    "ramp_up": 1.0,
    "hold": 2.0,
}

TS_INPUTS = ("e", "edot", "int_e")


def _prefixed(where, fn, *args, **kwargs):
    """Call a component's validator, prefixing its one-line error with the config table."""
    try:
        return fn(*args, **kwargs)
    except ValueError as exc:  # InputError, or a component's own one-line ValueError
        raise ConfigError(f"config {where}: {str(exc).splitlines()[0]}") from None
    except TypeError as exc:  # a factory called with a wrong positional argument
        raise ConfigError(f"config {where}: {exc}") from None


SEED_MAX = 2**31 - 1


def _int_at_least(key, value, lo, hi=None):
    if (
        isinstance(value, bool)
        or not isinstance(value, int)
        or value < lo
        or (hi is not None and value > hi)
    ):
        span = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ConfigError(f"config key {key} = {value!r}: must be an integer {span}")
    return value


def check_experiment(exp: dict[str, Any], where: str = "experiment") -> None:
    """The experiment table's ranges (types and finiteness are the schema's)."""
    _int_at_least(f"{where}.seed", exp["seed"], 0, SEED_MAX)
    _int_at_least(f"{where}.n_sub", exp["n_sub"], 1)
    _int_at_least(f"{where}.record_every", exp["record_every"], 1)
    for key in ("horizon", "quick_horizon"):
        if key in exp and not exp[key] > 0:
            raise ConfigError(f"config key {where}.{key} = {exp[key]!r}: must be > 0 (s)")
    if exp["dt"] < 0:
        raise ConfigError(f"config key {where}.dt = {exp['dt']!r}: must be > 0 (0 = plant default)")


def check_ts(tcfg: dict[str, Any], need_train: bool = False) -> gcjax.Controller:
    """The TS table: inputs, rule count, ridge, consequents, training references; returns
    its controller (so nothing about it fails after the PID batch has run)."""
    inputs = tuple(tcfg["inputs"])
    if inputs not in (TS_INPUTS[:2], TS_INPUTS):
        raise ConfigError(
            f'config key ts.inputs = {list(inputs)}: must be ["e", "edot"] '
            f'or ["e", "edot", "int_e"]'
        )
    _int_at_least("ts.n_rules", tcfg["n_rules"], 1)
    if tcfg["ridge"] < 0:
        raise ConfigError(f"config key ts.ridge = {tcfg['ridge']!r}: must be >= 0")
    check_choice("ts.consequents", tcfg["consequents"], ("local", "global"))
    refs = tcfg["train_references"]
    if need_train and not refs:
        raise ConfigError(
            "config key ts.train_references = []: must name at least one reference id"
        )
    for i, r in enumerate(refs):
        check_reference_id(r, f"ts.train_references[{i}]")
    return ts_fuzzy.ts_controller(n_rules=tcfg["n_rules"], n_inputs=len(inputs))


def check_reference_id(name: Any, key: str) -> str:
    """A reference id: a generic preset or one of a plant's own (`plant_kinds.reference`)."""
    if not isinstance(name, str) or not name:
        raise ConfigError(f"config key {key} = {name!r}: must be a reference id")
    try:
        plant_kinds.reference(name)
    except (InputError, TypeError) as exc:
        msg = str(exc).splitlines()[0]
        msg = msg[msg.index("must be") :] if "must be" in msg else msg
        raise ConfigError(f"config key {key} = {name!r}: {msg}") from None
    return name


def check_plant_matches(cfg: dict[str, Any], plant_flag: str) -> None:
    """A config run with `--plant X` must be for plant X."""
    if cfg["experiment"]["plant"] != plant_flag:
        raise ConfigError(
            f"config key experiment.plant = {cfg['experiment']['plant']!r}: "
            f"must match --plant {plant_flag}"
        )


def build_plant(exp: dict[str, Any], plant_overrides: dict[str, Any]) -> tuple[Plant, Any, float]:
    """(plant, plant_params, dt) from the experiment table and the `plant` table."""
    check_experiment(exp)
    plant = plant_kinds.build(exp)
    pp = _prefixed("plant", plant.make_params, **plant_overrides)
    dt = exp["dt"] or plant.dt
    if dt <= 0:
        raise ConfigError(f"config key experiment.dt = {dt!r}: must be > 0 (0 = plant default)")
    return plant, pp, float(dt)


def horizon_steps(
    exp: dict[str, Any], dt: float, horizon: float | None = None, key: str = "experiment.horizon"
) -> int:
    """Number of control steps: the horizon must be a whole number of steps of `dt`, and
    that number a multiple of record_every (nothing is rounded away silently)."""
    m = _int_at_least("experiment.record_every", exp["record_every"], 1)
    h = exp["horizon"] if horizon is None else horizon
    if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
        raise ConfigError(f"config key {key} = {h!r}: must be a finite number > 0 (s)")
    n = h / dt
    steps = int(round(n))
    if abs(n - steps) > 1e-6 * max(1.0, n) or steps < 1:
        raise ConfigError(
            f"config key {key} = {h!r}: must be a whole number of steps of dt = {dt:g} s"
        )
    if steps % m:
        raise ConfigError(
            f"config key {key} = {h!r}: its {steps} steps must be a multiple "
            f"of experiment.record_every = {m}"
        )
    return steps


def _per_channel(table, channels, where):
    extra = sorted(set(table) - set(channels))
    if extra:
        raise ConfigError(
            f"config key {where}.{extra[0]}: unknown channel (allowed: {', '.join(channels)})"
        )
    return [dict(table.get(ch, {})) for ch in channels]


def g_spec(gcfg: dict[str, Any]) -> gcjax.GSpec:
    s = gcfg["spec"]
    return _prefixed(
        "g.spec",
        gcjax.GSpec,
        capacity=s["capacity"],
        features=tuple(s["features"]),
        g_mode=s["g_mode"],
        prune=s["prune"],
        merge=s["merge"],
        width_init=s["width_init"],
        consequent_inputs=tuple(s["consequent_inputs"]) or None,
        g_law=s["g_law"],
        alpha_law=s["alpha_law"],
        alpha_leak=s["alpha_leak"],
        learn=tuple(s["learn"]),
    )


def build_g(
    gcfg: dict[str, Any], plant: Plant, dt: float
) -> tuple[gcjax.Controller, gcjax.GParams]:
    """(controller, params stacked over the plant's channels) of the G-controller."""
    spec = g_spec(gcfg)
    chans = _per_channel(gcfg["channels"], plant.channels, "g.channels")
    params = [
        _prefixed(
            f"g.channels.{ch}" if over else "g.params",
            gcjax.make_params,
            spec,
            **{"dt": dt, **gcfg["params"], **over},
        )
        for ch, over in zip(plant.channels, chans)
    ]
    return gcjax.g_controller(spec), loop.stack(params)


def build_pid(
    pcfg: dict[str, Any], plant: Plant, dt: float
) -> tuple[gcjax.Controller, pid.PIDParams]:
    """(controller, params stacked over channels) of the PID baseline."""
    chans = _per_channel(pcfg["channels"], plant.channels, "pid.channels")
    params = [
        _prefixed(
            f"pid.channels.{ch}" if over else "pid.params",
            pid.make_pid_params,
            **{"dt": dt, **pcfg["params"], **over},
        )
        for ch, over in zip(plant.channels, chans)
    ]
    return pid.pid_controller(), loop.stack(params)


def wind_for(gust_cfg: dict[str, Any], with_gust: bool) -> wind.WindParams:
    """The paper's gust (from the `gust` table) or no wind."""
    if not with_gust:
        return wind.none()
    g = gust_cfg
    if len(g["direction"]) != 3:
        raise ConfigError(f"config key gust.direction = {g['direction']!r}: must be 3 numbers")
    return _prefixed(
        "gust",
        wind.gust,
        amplitude=g["amplitude"],
        direction=tuple(g["direction"]),
        start=g["start"],
        ramp_up=g["ramp_up"],
        hold=g["hold"],
    )


def parse_run(name: str, channels: Sequence[str], key: str = "paper.runs") -> dict[str, str]:
    """A run's references by channel: 'id' -> {first channel: id}; 'z=a;roll=b' ->
    {'z': 'a', 'roll': 'b'}."""
    if "=" not in name:
        return {channels[0]: name}
    out = {}
    for part in name.split(";"):
        ch, _, ref = part.partition("=")
        ch, ref = ch.strip(), ref.strip()
        if ch not in channels or not ref:
            raise ConfigError(
                f"config key {key}: {name!r}: each part must be channel=id "
                f"with a channel in {', '.join(channels)}"
            )
        out[ch] = ref
    return out


def reference_set(plant: Plant, run_refs: Mapping[str, str]) -> references.RefParams:
    """Per-channel RefParams for one run: `run_refs` maps channel -> reference id.

    Channels not named follow their `reference_alias` (the hexacopter's CG loops: their
    attitude channel), or else hold 0.
    """
    alias = plant_kinds.of(plant).reference_alias
    out = []
    for ch in plant.channels:
        name = run_refs.get(ch) or run_refs.get(alias.get(ch, ""))
        out.append(
            _prefixed(f"reference {ch} = {name!r}", plant_kinds.reference, name)
            if name
            else references.make_reference("step", a1=0.0, a2=0.0)
        )
    return loop.stack(out)


def scenario_batch(
    plant: Plant, runs: Sequence[tuple[Mapping[str, str], wind.WindParams]], seed: int = 0
) -> loop.Scenario:
    """A batched Scenario from (run_refs, wind) pairs; run i draws key seed + i."""
    zeros = jnp.zeros((len(plant.channels),), jnp.asarray(0.0).dtype)
    return loop.stack(
        [
            loop.Scenario(reference_set(plant, refs), w, jax.random.PRNGKey(seed + i), zeros)
            for i, (refs, w) in enumerate(runs)
        ]
    )


def scenarios(
    plant: Plant,
    runs: Sequence[tuple[Mapping[str, str], bool]],
    gust_cfg: dict[str, Any],
    seed: int = 0,
) -> loop.Scenario:
    """A batched Scenario from (run_refs, with_gust) pairs (the paper job's runs)."""
    return scenario_batch(plant, [(refs, wind_for(gust_cfg, g)) for refs, g in runs], seed)


def acceleration_range(plant: Plant, pp: Any, dt: float) -> tuple[float, float]:
    """(lowest, highest) first-channel acceleration from rest at the actuator's two limits
    (what bounds the references a vehicle can follow: gcjax.tracking_floor)."""
    s0 = plant.init_state(pp)
    n_ch = len(plant.channels)
    out = []
    for u in (-1e6, 1e6):
        act, _ = plant.actuator(jnp.full((n_ch,), u), pp)
        s1 = integrate.step(plant, s0, act, jnp.zeros(3), pp, dt, 1)
        out.append(float((plant.outputs(s1, pp)[1] - plant.outputs(s0, pp)[1])[0] / dt))
    return tuple(out)


def fit_ts_from_traces(
    tcfg: dict[str, Any], traces: loop.Trace, dt: float, channel: int = 0
) -> tuple[gcjax.Controller, ts_fuzzy.TSParams, float]:
    """Train the TS baseline on a PID batch's recorded (e, ė(, ∫e)) -> u (record_every = 1)."""
    check_ts(tcfg)
    inputs = tuple(tcfg["inputs"])
    e = np.asarray(traces.e[..., channel])
    cols = [e, np.asarray(traces.edot[..., channel])]
    if "int_e" in inputs:
        sat = np.asarray(traces.saturated[..., channel])
        cols.append(np.cumsum(np.where(sat, 0.0, dt * e), axis=-1))
    z = np.stack([c.reshape(-1) for c in cols], axis=1)
    u = np.asarray(traces.u[..., channel]).reshape(-1)
    ok = np.all(np.isfinite(z), axis=1) & np.isfinite(u)
    params, fit_rmse = ts_fuzzy.fit_ts(
        z[ok],
        u[ok],
        n_rules=tcfg["n_rules"],
        ridge=tcfg["ridge"],
        consequents=tcfg["consequents"],
        dt=dt,
    )
    ctrl = ts_fuzzy.ts_controller(n_rules=tcfg["n_rules"], n_inputs=len(inputs))
    return ctrl, params, float(fit_rmse)


__all__ = [
    "EXPERIMENT_SCHEMA",
    "G_SCHEMA",
    "PID_SCHEMA",
    "TS_SCHEMA",
    "GUST_SCHEMA",
    "check_experiment",
    "check_ts",
    "check_reference_id",
    "check_plant_matches",
    "build_plant",
    "horizon_steps",
    "g_spec",
    "build_g",
    "build_pid",
    "wind_for",
    "reference_set",
    "scenario_batch",
    "scenarios",
    "fit_ts_from_traces",
    "acceleration_range",
]
