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

import argparse
import os
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from gcjax import loop, metrics
from sweeps import (
    build,
    controller_kinds,
    execution,
    montecarlo,
    plant_kinds,
    scenarios_report,
    studies,
)
from sweeps.config import FREE, ConfigError, packaged
from sweeps.scenario_classes import check_class, draw_events, per_channel, scalar, suite_winds
from sweeps.study import chunked

SC_SCHEMA = {
    "seeds": 100,  # N seeds per class
    "controllers": list(controller_kinds.REGISTRY),
    "reference": "const10",  # the first channel's reference (the others hold 0)
    "event_time": 20.0,  # s: payload, fault and sensing impairments start here
    "window": 5.0,  # s: RMSE windows before and right after the event
    "band": [0.5],  # recovery band |r - y| <= band, per channel (one: all)
    "turbulence": "light",  # Dryden level of every run (none, light, ...)
    "altitude": 10.0,  # m, Dryden scales
    "airspeed": 0.0,  # m/s; 0 = W20
    "band_every": 1,  # keep every m-th recorded sample for the error band
    "classes": FREE,  # name -> class table (scenario_classes.CLASS_KEYS)
}
SCHEMA = {
    "experiment": build.EXPERIMENT_SCHEMA,
    "plant": FREE,
    **{n: k.schema for n, k in controller_kinds.REGISTRY.items()},
    "scenarios": SC_SCHEMA,
    "execution": studies.TIMED_EXECUTION_SCHEMA,
    "output": studies.OUTPUT_SCHEMA,
}
EVENT_METRICS = (
    "rmse_before",
    "rmse_after",
    "rmse_late",
    "peak_before",
    "peak_after",
    "recovery_time",
)
STAT_METRICS = EVENT_METRICS + ("rmse", "n_bad_obs", "n_dropped", "n_rate_limited")


def _draw_classes(cfg, checked, plant, pp, n, t_ev):
    """([ScenarioEvents of each class's n seeds], [what each class drew]), the classes in
    order from one generator seeded by experiment.seed."""
    dtype = np.asarray(jnp.asarray(0.0)).dtype
    rng = np.random.default_rng(int(cfg["experiment"]["seed"]))
    evs, draws = [], []
    for k, c in checked.items():
        ev, d = draw_events(k, c, plant, pp, n, t_ev, dtype, rng, cfg["plant"])
        evs.append(ev)
        draws.append(d)
    return evs, draws


def prepare(cfg: dict[str, Any]) -> dict[str, Any]:
    """Every check and host-side input of the suite, before anything is trained or compiled."""
    sc = cfg["scenarios"]
    names = montecarlo.check_controllers(sc["controllers"], "scenarios")
    n = scalar("scenarios.seeds", sc["seeds"], 1, 10**7, integer=True)
    band_every = scalar("scenarios.band_every", sc["band_every"], 1, 10**9, integer=True)
    montecarlo.check_turbulence_scales(sc, "scenarios")
    if cfg["experiment"]["plant"] not in plant_kinds.with_events():
        raise ConfigError(
            f"config key experiment.plant = {cfg['experiment']['plant']!r}: "
            f"must be one of {', '.join(plant_kinds.with_events())} (the plants "
            f"with payload and fault models)"
        )
    build.check_reference_id(sc["reference"], "scenarios.reference")
    setups = montecarlo.controller_setups(cfg, names)
    base = next(iter(setups.values()))
    plant, pp = base.plant, base.plant_params
    n_ch = len(plant.channels)
    horizon = base.horizon_steps * base.dt
    t_ev = sc["event_time"]
    if not 0 < t_ev < horizon:
        raise ConfigError(
            f"config key scenarios.event_time = {t_ev!r}: must be in (0, "
            f"{horizon:g}) s (the horizon)"
        )
    if not sc["window"] > 0:
        raise ConfigError(f"config key scenarios.window = {sc['window']!r}: must be > 0 (s)")
    band = per_channel("scenarios.band", sc["band"], n_ch, lo=1e-300)
    classes = sc["classes"]
    if not classes:
        raise ConfigError("config key scenarios.classes = {}: must name at least one class")
    # one canonical order (config.json is written with sorted keys, and a resumed study must
    # lay its rows out as the first run did): "nominal" first, then by name
    order = sorted(classes, key=lambda k: (k != "nominal", k))
    checked = {k: check_class(k, classes[k], plant, n_ch) for k in order}
    segments = studies.time_segments(cfg, base)
    evs, draws = _draw_classes(cfg, checked, plant, pp, n, t_ev)
    winds = suite_winds(sc, n, cfg["experiment"]["seed"])
    ref = studies.reference_params(base, sc["reference"], "scenarios.reference")
    return {
        "names": names,
        "n": n,
        "band_every": band_every,
        "setups": setups,
        "base": base,
        "segments": segments,
        "classes": list(checked),
        "class_cfg": checked,
        "events": evs,
        "draws": draws,
        "winds": winds,
        "ref": ref,
        "band": band,
        "max_latency": max(c["latency"] for c in checked.values()),
    }


# --------------------------------------------------------------------------- the run


def event_metrics(
    tr: loop.Trace, t_event: float, window: float, band: ArrayLike, dt_rec: float
) -> dict[str, jax.Array]:
    """Per channel [n_ch]: RMSE over [t_e - w, t_e), [t_e, t_e + w) and after, peak |e| in
    the window before and after t_e, recovery time (from t_e to the start of the last stay
    within the band; inf if the run ends outside it). NaN for a diverged run."""
    t = tr.t[:, None]
    e = jnp.abs(tr.r - tr.y)
    before = (t >= t_event - window) & (t < t_event)
    after = (t >= t_event) & (t < t_event + window)
    late = t >= t_event + window
    since = t >= t_event
    before, after, late, since = (
        jnp.broadcast_to(m, e.shape) for m in (before, after, late, since)
    )
    rm = jax.vmap(lambda r, y, m: metrics.rmse(r, y, m), in_axes=(1, 1, 1))
    out = {
        "rmse_before": rm(tr.r, tr.y, before),
        "rmse_after": rm(tr.r, tr.y, after),
        "rmse_late": rm(tr.r, tr.y, late),
        "peak_before": jnp.max(jnp.where(before, e, 0.0), axis=0),
        "peak_after": jnp.max(jnp.where(since, e, 0.0), axis=0),
    }
    outside = since & ~(e <= jnp.reshape(band, (1, -1)))
    last = jnp.max(jnp.where(outside, t, -jnp.inf), axis=0)
    rec = jnp.where(jnp.any(outside, axis=0), last + dt_rec - t_event, 0.0)
    out["recovery_time"] = jnp.where(outside[-1], jnp.inf, rec)
    nan = jnp.asarray(jnp.nan, e.dtype)
    return {k: jnp.where(tr.diverged, nan, v.astype(e.dtype)) for k, v in out.items()}


def make_chunk_fn(
    sims: dict[str, loop.Simulator],
    dt: float,
    dt_rec: float,
    band_every: int,
    t_event: float,
    window: float,
    band: np.ndarray,
) -> execution.TimeSplit:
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


def _suite_batch(cfg, pl, sims, params):
    """(chunk function, batch, shared inputs, class index, seed index) of the suite: row
    c·n + i is seed i of class c, its wind and key those of seed i in every class."""
    sc, n, base = cfg["scenarios"], pl["n"], pl["base"]
    C = len(pl["classes"])
    i_cls, i_seed = np.unravel_index(np.arange(C * n), (C, n))
    keys = studies.keys(cfg["experiment"]["seed"], n)
    ev = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *pl["events"])
    batch = {
        "events": ev,
        "wind": jax.tree_util.tree_map(lambda x: x[i_seed], pl["winds"]),
        "key": keys[i_seed],
    }
    dtype = np.asarray(jnp.asarray(0.0)).dtype
    n_ch = len(base.channels)
    shared = (base.plant_params, params, np.zeros((n_ch,), dtype), pl["ref"])
    dt_rec = base.dt * base.record_every
    fn = make_chunk_fn(
        sims,
        base.dt,
        dt_rec,
        pl["band_every"],
        sc["event_time"],
        sc["window"],
        pl["band"].astype(dtype),
    )
    return fn, batch, shared, i_cls, i_seed


def _write_outputs(study, pl, res, info, i_cls, i_seed, wall_run):
    """results.csv, stats.csv, table.md and the plots of the suite's results; returns the
    stats."""
    sc, names, n, base = study.cfg["scenarios"], pl["names"], pl["n"], pl["base"]
    dt_rec = base.dt * base.record_every
    t_rec = np.arange(base.horizon_steps // base.record_every) * dt_rec
    rep = scenarios_report.Report(
        study.out_dir, names, pl["classes"], i_cls, i_seed, res, base.channels, pl["draws"], n
    )
    rep.write_results()
    stats = rep.write_stats(STAT_METRICS)
    meta = {
        "plant": base.plant.name,
        "seeds": n,
        "horizon_s": base.horizon_steps * base.dt,
        "dt": base.dt,
        "event_time": sc["event_time"],
        "window": sc["window"],
        "band": pl["band"].tolist(),
        "reference": sc["reference"],
        "turbulence": sc["turbulence"],
        "wall_s": wall_run,
        "compile_s": info["compile_s"],
        "run_s": info["run_s"],
    }
    rep.write_table(stats, meta, pl["class_cfg"])
    if studies.plots_enabled(study):
        rep.plot(t_rec[:: pl["band_every"]], sc["event_time"], sc["window"])
    return stats


def run_study(
    study: studies.Opened, quiet: bool = False, chunk_delay: float = 0.0, segment_delay: float = 0.0
) -> dict[str, Any] | None:
    t0 = time.perf_counter()
    cfg, pl = study.cfg, study.plan if study.plan is not None else prepare(study.cfg)
    sc = cfg["scenarios"]
    names, n, setups, base = pl["names"], pl["n"], pl["setups"], pl["base"]
    sims, params, fitted = montecarlo.simulators(
        cfg, names, setups, study.out_dir, max_latency=pl["max_latency"]
    )
    t_setup = time.perf_counter() - t0
    fn, batch, shared, i_cls, i_seed = _suite_batch(cfg, pl, sims, params)
    res, info = studies.run_chunks(
        study,
        fn,
        batch,
        shared,
        pl["segments"],
        "scenarios",
        quiet=quiet,
        chunk_delay=chunk_delay,
        segment_delay=segment_delay,
    )
    t1 = time.perf_counter()
    if not execution.is_writer():
        return None
    stats = _write_outputs(study, pl, res, info, i_cls, i_seed, time.perf_counter() - t0)
    results = {
        "plant": base.plant.name,
        "n_seeds": n,
        "classes": pl["classes"],
        "controllers": names,
        "stats": stats,
        **controller_kinds.fit_info(fitted),
        "horizon_steps": base.horizon_steps,
        "dt": base.dt,
        "event_time": sc["event_time"],
    }
    timings = {
        "setup": t_setup,
        "compile": info["compile_s"],
        "chunks": info["run_s"],
        "write": time.perf_counter() - t1,
        "wall": time.perf_counter() - t0,
    }
    studies.write_summary(study, "scenarios", results, timings, info["traces_by_fn"], chunks=info)
    results["execution"] = info
    results["timings"] = timings
    return results


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    studies.add_common_arguments(parser)
    parser.add_argument(
        "--plant",
        choices=plant_kinds.with_config("scenarios"),
        default=None,
        help="run the packaged suite configs/scenarios_<plant>.toml (or "
        "check that --config is for this plant)",
    )
    parser.add_argument("--seeds", type=int, default=None, help="seeds per class (scenarios.seeds)")
    parser.add_argument(
        "--quick", action="store_true", help="a smoke run: 4 seeds per class, no plots"
    )


def _flags(args: argparse.Namespace) -> Callable[[dict[str, Any]], None] | None:
    if args.config is None and args.resume is None:
        if args.plant is None:
            raise ConfigError(
                "scenarios: --plant fwmav|hexacopter or --config FILE is required (or --resume DIR)"
            )
        args.config = str(packaged(f"scenarios_{args.plant}.toml"))
    if args.quick:
        args.set = list(args.set) + ["scenarios.seeds=4"]
        args.no_plots = True
    if args.seeds is not None:
        args.set = list(args.set) + [f"scenarios.seeds={args.seeds}"]
    if args.plant is None:
        return None
    return lambda cfg: build.check_plant_matches(cfg, args.plant)


def _report(study: studies.Opened, results: dict[str, Any], args: argparse.Namespace) -> None:
    print(
        f"scenarios: {results['plant']}, {results['n_seeds']} seeds x "
        f"{len(results['classes'])} classes x {len(results['controllers'])} "
        f"controllers in {results['timings']['wall']:.1f} s -> {study.out_dir}"
    )
    print(open(os.path.join(study.out_dir, "table.md")).read())


STUDY = chunked("scenarios", SCHEMA, prepare, run_study, _report, add_arguments, _flags)
