"""`python -m sweeps scenarios`: the robustness suite (docs/scenarios.md).

Classes of scenarios (`[scenarios.classes.NAME]`: plant randomisation, a payload change,
an actuator fault, latency, noise, dropouts, a rate limit, or several at once), each run
over N seeds by every controller. Seed i of every class faces the same wind (Dryden
turbulence, its PRNG key) and sensor-noise key: common random numbers, so classes differ
only by their events. Every row of the batch carries its own `loop.ScenarioEvents`
(pytree leaves), so the whole suite, every class mixed, is ONE compiled chunk function
with every controller inside (as Monte Carlo; chunks, resume and time segments are
`studies.run_chunks`). Payload, fault and sensing impairments start at
`scenarios.event_time`; randomisation acts from t = 0.

Output: results.csv (controller x class x seed), stats.csv (quantiles over seeds per
controller, class, metric), table.md (the suite's table), summary.json, plots/ (per class:
the 5-95 % band of the error before and after the event).
"""
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import loop, metrics, sensing
from plants_jax import events as plant_events
from sweeps import (build, controller_kinds, execution, montecarlo, plant_kinds,
                    scenarios_report, studies)
from sweeps.config import FREE, ConfigError, packaged
from sweeps.paths import LATENCY_MAX

SC_SCHEMA = {
    "seeds": 100,                      # N seeds per class
    "controllers": list(controller_kinds.REGISTRY),
    "reference": "const10",            # the first channel's reference (the others hold 0)
    "event_time": 20.0,                # s: payload, fault and sensing impairments start here
    "window": 5.0,                     # s: RMSE windows before and right after the event
    "band": [0.5],                     # recovery band |r - y| <= band, per channel (one: all)
    "turbulence": "light",             # Dryden level of every run (none, light, ...)
    "altitude": 10.0,                  # m, Dryden scales
    "airspeed": 0.0,                   # m/s; 0 = W20
    "band_every": 1,                   # keep every m-th recorded sample for the error band
    "classes": FREE,                   # name -> class table (CLASS_KEYS)
}
SCHEMA = {"experiment": build.EXPERIMENT_SCHEMA, "plant": FREE,
          **{n: k.schema for n, k in controller_kinds.REGISTRY.items()},
          "scenarios": SC_SCHEMA, "execution": studies.TIMED_EXECUTION_SCHEMA,
          "output": studies.OUTPUT_SCHEMA}
#: a class's keys and their neutral defaults (docs/scenarios.md)
CLASS_KEYS = {
    "randomise": {},                 # plant field -> [lo, hi] factor on its nominal value
    "randomise_abs": {},             # plant field -> [lo, hi] value
    "payload_mass": [0.0, 0.0],      # kg added at event_time
    "payload_x": [0.0, 0.0],         # m, body-frame position of the payload
    "payload_y": [0.0, 0.0],
    "payload_z": [0.0, 0.0],
    "fault_actuator": -1,            # rotor / wing index (0-based); -1: drawn per seed
    "fault_efficiency": [100.0, 100.0],  # % of nominal authority left after event_time
    "latency": 0,                    # control steps
    "noise_std": [0.0],              # extra measurement noise σ per channel (one: all)
    "dropout_rate": 0.0,             # probability per step that a dropout burst starts
    "dropout_length": 1.0,           # mean burst length, control steps (>= 1)
    "rate_limit": [0.0],             # |du/dt| per channel, u per s (0: none; one: all)
}
EVENT_METRICS = ("rmse_before", "rmse_after", "rmse_late", "peak_before", "peak_after",
                 "recovery_time")
STAT_METRICS = EVENT_METRICS + ("rmse", "n_bad_obs", "n_dropped", "n_rate_limited")


# --------------------------------------------------------------------------- config checks


def _key(cls, k):
    return f"scenarios.classes.{cls}.{k}"


def _number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _span(key, v, lo=-math.inf, hi=math.inf, what=""):
    if (not isinstance(v, list) or len(v) != 2 or not all(_number(x) for x in v)
            or v[0] > v[1] or v[0] < lo or v[1] > hi):
        rng = f" within [{lo:g}, {hi:g}]" if (lo, hi) != (-math.inf, math.inf) else ""
        raise ConfigError(f"config key {key} = {v!r}: must be [lo, hi] with finite "
                          f"lo <= hi{rng}{what}")
    return float(v[0]), float(v[1])


def _per_channel(key, v, n_ch, lo=0.0):
    if (not isinstance(v, list) or len(v) not in (1, n_ch) or not all(_number(x) for x in v)
            or any(x < lo for x in v)):
        raise ConfigError(f"config key {key} = {v!r}: must be a list of 1 or {n_ch} finite "
                          f"numbers >= {lo:g} (one per channel)")
    return np.broadcast_to(np.asarray(v, float), (n_ch,)).copy()


def _scalar(key, v, lo, hi=math.inf, integer=False):
    ok = (isinstance(v, int) and not isinstance(v, bool)) if integer else _number(v)
    if not ok or v < lo or v > hi:
        kind = "an integer" if integer else "a number"
        raise ConfigError(f"config key {key} = {v!r}: must be {kind} in [{lo:g}, {hi:g}]")
    return v


def check_class(cls, table, plant, n_ch):
    """A class table with its neutral defaults filled in and every value checked."""
    if not isinstance(table, dict):
        raise ConfigError(f"config key scenarios.classes.{cls} = {table!r}: must be a table")
    for k in table:
        if k not in CLASS_KEYS:
            raise ConfigError(f"config key {_key(cls, k)}: unknown (allowed here: "
                              f"{', '.join(sorted(CLASS_KEYS))})")
    c = {**{k: v for k, v in CLASS_KEYS.items()}, **table}
    for k in ("randomise", "randomise_abs"):
        if not isinstance(c[k], dict):
            raise ConfigError(f"config key {_key(cls, k)} = {c[k]!r}: must be a table of "
                              f"field = [lo, hi]")
    _span(_key(cls, "payload_mass"), c["payload_mass"], lo=0.0)
    for k in ("payload_x", "payload_y", "payload_z"):
        _span(_key(cls, k), c[k], lo=-1.0, hi=1.0)
    n_act = plant.events.n_actuators
    _scalar(_key(cls, "fault_actuator"), c["fault_actuator"], -1, n_act - 1, integer=True)
    _span(_key(cls, "fault_efficiency"), c["fault_efficiency"], lo=0.0, hi=100.0,
          what=" (% of nominal)")
    _scalar(_key(cls, "latency"), c["latency"], 0, LATENCY_MAX, integer=True)
    c["noise_std"] = _per_channel(_key(cls, "noise_std"), c["noise_std"], n_ch)
    c["rate_limit"] = _per_channel(_key(cls, "rate_limit"), c["rate_limit"], n_ch)
    _scalar(_key(cls, "dropout_rate"), c["dropout_rate"], 0.0, 1.0)
    _scalar(_key(cls, "dropout_length"), c["dropout_length"], 1.0)
    return c


def _targets(plant, pp, name, key):
    """[(field, index or None)] a randomisation name scales."""
    aliases = dict(plant.events.aliases)
    alias = aliases.get(name)
    if alias is not None:
        return [a if isinstance(a, tuple) else (a, None) for a in alias]
    if name not in pp._fields:
        allowed = sorted(set(pp._fields) | set(aliases))
        raise ConfigError(f"config key {key}: unknown plant field (allowed: "
                          f"{', '.join(allowed)})")
    return [(name, None)]


def draw_scale(cls, c, plant, pp, n, rng, plant_over=None):
    """(scale tree with [n] leading, host) of a class's randomisation; every draw checked by
    the plant's make_params and the inertia rule (docs/scenarios.md)."""
    base = {f: np.asarray(getattr(pp, f), float) for f in pp._fields}
    scale = {f: np.ones((n,) + base[f].shape) for f in pp._fields}
    spans = []          # (key, span, field, index) of every drawn name, in config order
    for kind in ("randomise", "randomise_abs"):
        for name, span in c[kind].items():
            key = f"{_key(cls, kind)}.{name}"
            lo, hi = _span(key, span, lo=0.0 if kind == "randomise" else -math.inf)
            draw = rng.uniform(lo, hi, size=n)
            for field, idx in _targets(plant, pp, name, key):
                b = base[field] if idx is None else base[field][idx]
                if kind == "randomise_abs":
                    if np.any(np.asarray(b) == 0):
                        raise ConfigError(f"config key {key} = {span!r}: the nominal "
                                          f"{field} is 0; use randomise (a factor) on a "
                                          f"non-zero field")
                    if np.ndim(b):
                        raise ConfigError(f"config key {key} = {span!r}: {field} is a "
                                          f"vector; set one entry (e.g. inertia_xx)")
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


def check_draws(cls, plant, pp, base, scale, spans, n, plant_over):
    """Every drawn plant passes the plant's own checks, and its principal inertia stays
    physical: positive, and the triangle inequalities hold (where the nominal airframe
    already breaks one, a draw may break it no further)."""
    nominal = plant_events.triangle_defect(plant_events.principal_inertia(plant, pp))
    limit = max(0.0, nominal) + 1e-6     # float32 params round at ~6e-8
    drawn = {sp[2] for sp in spans}
    axes = ("inertia_xx", "inertia_yy", "inertia_zz")
    for i in range(n):
        # the config's own plant table + the drawn fields (the others keep their defaults:
        # the float32 round trip of every field would trip the range checks at their ends)
        fields = {**plant_over, **{f: base[f] * scale[f][i] for f in drawn}}
        try:
            row = plant.make_params(**{f: (float(v) if np.ndim(v) == 0 else v)
                                       for f, v in fields.items()})
        except ValueError as exc:
            bad = str(exc).split(" ", 1)[0].split(".")[-1]
            key, span = _culprit(spans, lambda f, j: f == bad)
            raise ConfigError(f"config key {key} = {span!r}: seed {i} draws "
                              f"{str(exc).splitlines()[0]}") from None
        inert = plant_events.principal_inertia(plant, row)
        d = plant_events.triangle_defect(inert)
        if d > limit:
            c = int(np.argmax([(inert[c] - inert[a] - inert[b]) / inert[c]
                               for a, b, c in ((1, 2, 0), (0, 2, 1), (0, 1, 2))]))
            key, span = _culprit(spans, lambda f, j: f == axes[c] or (
                f == "inertia_body" and j in (None, c)))
            raise ConfigError(
                f"config key {key} = {span!r}: seed {i} draws principal inertia "
                f"{np.array2string(inert, precision=4, separator=', ')}, which breaks "
                f"{axes[c]} <= the sum of the other two by {d:.3g} of it: must be physical "
                f"(positive definite, triangle inequalities; the nominal airframe's defect is "
                f"{max(nominal, 0.0):.3g}); narrow the range")


def draw_events(cls, c, plant, pp, n, event_time, dtype, rng, plant_over=None):
    """(loop.ScenarioEvents with [n] leading, host arrays; draws dict of [n] arrays)."""
    scale = draw_scale(cls, c, plant, pp, n, rng, plant_over)
    n_act = plant.events.n_actuators
    n_ch = len(plant.channels)
    d = {"payload_mass": rng.uniform(*c["payload_mass"], size=n)}
    pos = np.stack([rng.uniform(*c[k], size=n) for k in ("payload_x", "payload_y",
                                                          "payload_z")], -1)
    d["fault_efficiency"] = rng.uniform(*c["fault_efficiency"], size=n)
    idx = (rng.integers(0, n_act, size=n) if c["fault_actuator"] < 0
           else np.full(n, c["fault_actuator"]))
    gain = np.ones((n, n_act))
    gain[np.arange(n), idx] = d["fault_efficiency"] / 100.0
    faulty = np.any(gain != 1.0, axis=1)
    d["fault_actuator"] = np.where(faulty, idx, -1)
    on = np.full(n, event_time)
    never = np.full(n, np.inf)
    pe = plant_events.PlantEvents(
        type(pp)(**{f: scale[f].astype(dtype) for f in pp._fields}),
        np.where(d["payload_mass"] > 0, on, never).astype(dtype),
        d["payload_mass"].astype(dtype), pos.astype(dtype),
        np.where(faulty, on, never).astype(dtype), gain.astype(dtype))
    rate = np.where(c["rate_limit"] > 0, c["rate_limit"], np.inf)
    se = sensing.SensingParams(
        on.astype(dtype), np.full(n, c["latency"], np.int32),
        np.broadcast_to(c["noise_std"], (n, n_ch)).astype(dtype),
        np.full(n, c["dropout_rate"], dtype), np.full(n, 1.0 / c["dropout_length"], dtype),
        np.broadcast_to(rate, (n, n_ch)).astype(dtype))
    for k, f in (("payload_x", 0), ("payload_y", 1), ("payload_z", 2)):
        d[k] = pos[:, f]
    for f in pp._fields:
        s = scale[f].reshape(n, -1)
        for j in range(s.shape[1]):
            if np.any(s[:, j] != 1.0):
                d[f"scale.{f}" + (f"[{j}]" if s.shape[1] > 1 else "")] = s[:, j]
    return loop.ScenarioEvents(pe, se), d


def suite_winds(sc, n, seed):
    """The suite's winds: Dryden turbulence only (the Monte Carlo draw without a gust)."""
    mc = {k: [0.0, 0.0] for k in montecarlo.RANGES}
    mc.update(gust_ramp_up=[1.0, 1.0], turbulence=sc["turbulence"], altitude=sc["altitude"],
              airspeed=sc["airspeed"])
    try:
        return montecarlo.draw_winds(mc, n, seed)[0]
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("montecarlo.", "scenarios.")) from None


def prepare(cfg):
    """Every check and host-side input of the suite, before anything is trained or compiled."""
    sc = cfg["scenarios"]
    names = montecarlo.check_controllers(sc["controllers"], "scenarios")
    n = _scalar("scenarios.seeds", sc["seeds"], 1, 10**7, integer=True)
    band_every = _scalar("scenarios.band_every", sc["band_every"], 1, 10**9, integer=True)
    montecarlo.check_turbulence_scales(sc, "scenarios")
    if cfg["experiment"]["plant"] not in plant_kinds.with_events():
        raise ConfigError(f"config key experiment.plant = {cfg['experiment']['plant']!r}: "
                          f"must be one of {', '.join(plant_kinds.with_events())} (the plants "
                          f"with payload and fault models)")
    build.check_reference_id(sc["reference"], "scenarios.reference")
    setups = montecarlo.controller_setups(cfg, names)
    base = next(iter(setups.values()))
    plant, pp = base.plant, base.plant_params
    n_ch = len(plant.channels)
    horizon = base.horizon_steps * base.dt
    t_ev = sc["event_time"]
    if not 0 < t_ev < horizon:
        raise ConfigError(f"config key scenarios.event_time = {t_ev!r}: must be in (0, "
                          f"{horizon:g}) s (the horizon)")
    if not sc["window"] > 0:
        raise ConfigError(f"config key scenarios.window = {sc['window']!r}: must be > 0 (s)")
    band = _per_channel("scenarios.band", sc["band"], n_ch, lo=1e-300)
    classes = sc["classes"]
    if not classes:
        raise ConfigError("config key scenarios.classes = {}: must name at least one class")
    # one canonical order (config.json is written with sorted keys, and a resumed study must
    # lay its rows out as the first run did): "nominal" first, then by name
    order = sorted(classes, key=lambda k: (k != "nominal", k))
    checked = {k: check_class(k, classes[k], plant, n_ch) for k in order}
    segments = studies.time_segments(cfg, base)
    dtype = np.asarray(jnp.asarray(0.0)).dtype
    rng = np.random.default_rng(int(cfg["experiment"]["seed"]))
    evs, draws = [], []
    for k, c in checked.items():
        ev, d = draw_events(k, c, plant, pp, n, t_ev, dtype, rng, cfg["plant"])
        evs.append(ev)
        draws.append(d)
    winds = suite_winds(sc, n, cfg["experiment"]["seed"])
    ref = studies.reference_params(base, sc["reference"], "scenarios.reference")
    return {"names": names, "n": n, "band_every": band_every, "setups": setups, "base": base,
            "segments": segments, "classes": list(checked), "class_cfg": checked,
            "events": evs, "draws": draws, "winds": winds, "ref": ref, "band": band,
            "max_latency": max(c["latency"] for c in checked.values())}


# --------------------------------------------------------------------------- the run


def event_metrics(tr, t_event, window, band, dt_rec):
    """Per channel [n_ch]: RMSE over [t_e - w, t_e), [t_e, t_e + w) and after, peak |e| in
    the window before and after t_e, recovery time (from t_e to the start of the last stay
    within the band; inf if the run ends outside it). NaN for a diverged run."""
    t = tr.t[:, None]
    e = jnp.abs(tr.r - tr.y)
    before = (t >= t_event - window) & (t < t_event)
    after = (t >= t_event) & (t < t_event + window)
    late = t >= t_event + window
    since = t >= t_event
    before, after, late, since = (jnp.broadcast_to(m, e.shape) for m in (before, after, late,
                                                                          since))
    rm = jax.vmap(lambda r, y, m: metrics.rmse(r, y, m), in_axes=(1, 1, 1))
    out = {"rmse_before": rm(tr.r, tr.y, before), "rmse_after": rm(tr.r, tr.y, after),
           "rmse_late": rm(tr.r, tr.y, late),
           "peak_before": jnp.max(jnp.where(before, e, 0.0), axis=0),
           "peak_after": jnp.max(jnp.where(since, e, 0.0), axis=0)}
    outside = since & ~(e <= jnp.reshape(band, (1, -1)))
    last = jnp.max(jnp.where(outside, t, -jnp.inf), axis=0)
    rec = jnp.where(jnp.any(outside, axis=0), last + dt_rec - t_event, 0.0)
    out["recovery_time"] = jnp.where(outside[-1], jnp.inf, rec)
    nan = jnp.asarray(jnp.nan, e.dtype)
    return {k: jnp.where(tr.diverged, nan, v.astype(e.dtype)) for k, v in out.items()}


def make_chunk_fn(sims, dt, dt_rec, band_every, t_event, window, band) -> execution.TimeSplit:
    """Every controller on each row's (events, wind, key): whole-run metrics
    (`studies.run_metrics`), the event metrics, what sensing did, the error band."""
    def inputs(row, shared):
        pp, cps, noise, ref = shared
        return pp, cps, loop.Scenario(ref, row["wind"], row["key"], noise, row["events"])

    def finish(row, shared, traces):
        out = {}
        for name, tr in traces.items():
            learns = controller_kinds.REGISTRY[name].learns
            for k, v in studies.run_metrics(tr, shared[3], dt, learns).items():
                out[f"{name}.{k}"] = v
            for k, v in event_metrics(tr, t_event, window, band, dt_rec).items():
                out[f"{name}.{k}"] = v
            out[f"{name}.n_bad_obs"] = tr.ctrl_state.n_bad_obs
            out[f"{name}.n_dropped"] = tr.sense.n_dropped
            out[f"{name}.n_rate_limited"] = tr.sense.n_limited
            out[f"{name}.e"] = (tr.r - tr.y)[::band_every]
        return out

    return studies.time_split(sims, inputs, finish)


def run_study(study, quiet=False, chunk_delay=0.0, segment_delay=0.0):
    t0 = time.perf_counter()
    cfg, pl = study.cfg, study.plan if study.plan is not None else prepare(study.cfg)
    sc = cfg["scenarios"]
    names, n, setups, base = pl["names"], pl["n"], pl["setups"], pl["base"]
    sims, params, fitted = montecarlo.simulators(cfg, names, setups, study.out_dir,
                                                 max_latency=pl["max_latency"])
    t_setup = time.perf_counter() - t0
    C = len(pl["classes"])
    i_cls, i_seed = np.unravel_index(np.arange(C * n), (C, n))
    keys = studies.keys(cfg["experiment"]["seed"], n)
    ev = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *pl["events"])
    batch = {"events": ev, "wind": jax.tree_util.tree_map(lambda x: x[i_seed], pl["winds"]),
             "key": keys[i_seed]}
    dtype = np.asarray(jnp.asarray(0.0)).dtype
    n_ch = len(base.channels)
    shared = (base.plant_params, params, np.zeros((n_ch,), dtype), pl["ref"])
    dt_rec = base.dt * base.record_every
    fn = make_chunk_fn(sims, base.dt, dt_rec, pl["band_every"], sc["event_time"], sc["window"],
                       pl["band"].astype(dtype))
    res, info = studies.run_chunks(study, fn, batch, shared, pl["segments"], "scenarios",
                                   quiet=quiet, chunk_delay=chunk_delay,
                                   segment_delay=segment_delay)
    t1 = time.perf_counter()
    if not execution.is_writer():
        return None
    t_rec = np.arange(base.horizon_steps // base.record_every) * dt_rec
    wall_run = time.perf_counter() - t0
    rep = scenarios_report.Report(study.out_dir, names, pl["classes"], i_cls, i_seed, res,
                                  base.channels, pl["draws"], n)
    rep.write_results()
    stats = rep.write_stats(STAT_METRICS)
    meta = {"plant": base.plant.name, "seeds": n, "horizon_s": base.horizon_steps * base.dt,
            "dt": base.dt, "event_time": sc["event_time"], "window": sc["window"],
            "band": pl["band"].tolist(), "reference": sc["reference"],
            "turbulence": sc["turbulence"], "wall_s": wall_run,
            "compile_s": info["compile_s"], "run_s": info["run_s"]}
    rep.write_table(stats, meta, pl["class_cfg"])
    if studies.plots_enabled(study):
        rep.plot(t_rec[::pl["band_every"]], sc["event_time"], sc["window"])
    results = {"plant": base.plant.name, "n_seeds": n, "classes": pl["classes"],
               "controllers": names, "stats": stats, **controller_kinds.fit_info(fitted),
               "horizon_steps": base.horizon_steps, "dt": base.dt,
               "event_time": sc["event_time"]}
    timings = {"setup": t_setup, "compile": info["compile_s"], "chunks": info["run_s"],
               "write": time.perf_counter() - t1, "wall": time.perf_counter() - t0}
    studies.write_summary(study, "scenarios", results, timings, info["traces_by_fn"],
                          chunks=info)
    results["execution"] = info
    results["timings"] = timings
    return results


# --------------------------------------------------------------------------- command line


def add_arguments(parser):
    studies.add_common_arguments(parser)
    parser.add_argument("--plant", choices=plant_kinds.with_config("scenarios"), default=None,
                        help="run the packaged suite configs/scenarios_<plant>.toml (or "
                             "check that --config is for this plant)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per class "
                        "(scenarios.seeds)")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run: 4 seeds per class, no plots")


def run(args) -> int:
    if args.config is None and args.resume is None:
        if args.plant is None:
            raise ConfigError("scenarios: --plant fwmav|hexacopter or --config FILE is "
                              "required (or --resume DIR)")
        args.config = str(packaged(f"scenarios_{args.plant}.toml"))
    if args.quick:
        args.set = list(args.set) + ["scenarios.seeds=4"]
        args.no_plots = True
    if args.seeds is not None:
        args.set = list(args.set) + [f"scenarios.seeds={args.seeds}"]

    def prepare_checked(cfg):
        if args.plant is not None:
            build.check_plant_matches(cfg, args.plant)
        return prepare(cfg)

    study = studies.open_study(args, "scenarios", SCHEMA, prepare_checked)
    results = run_study(study, quiet=args.quiet, chunk_delay=args.chunk_delay,
                        segment_delay=args.segment_delay)
    if results is not None:
        print(f"scenarios: {results['plant']}, {results['n_seeds']} seeds x "
              f"{len(results['classes'])} classes x {len(results['controllers'])} "
              f"controllers in {results['timings']['wall']:.1f} s -> {study.out_dir}")
        print(open(os.path.join(study.out_dir, "table.md")).read())
    return 0
