"""`python -m sweeps montecarlo`: wind robustness over N keys, every controller on the same winds.

Each key draws Dryden turbulence (its PRNG key) and one discrete 1-cosine gust
(amplitude, direction, onset, ramp and hold uniform in the configured ranges, drawn
on the host from `experiment.seed`). Every controller faces the same N winds
(common random numbers) on every reference; all controllers run inside ONE compiled
chunk function. The TS baseline is trained first on a PID batch (`build.fit_ts_from_traces`)
and its params kept in the output folder, so a resumed study uses the same rules.
Output: results.csv (one row per controller x reference x key), stats.csv (mean,
std, 5/50/95 % quantiles, worst case, failed-run count), summary.json, plots
(RMSE histograms; the 5-95 % band of the error over time). docs/studies.md.
"""

import argparse
import math
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import loop
from plants_jax import wind as wind_model
from sweeps import build, controller_kinds, execution, montecarlo_report, studies
from sweeps.config import FREE, ConfigError, check_choice
from sweeps.fitted_kinds import train_fitted
from sweeps.study import chunked

MC_SCHEMA = {
    "seeds": 1000,  # N wind keys
    "controllers": list(controller_kinds.REGISTRY),
    "references": ["sq01_a4"],
    "turbulence": "light",  # none | light | moderate | severe (Dryden, MIL-F-8785C)
    "altitude": 10.0,  # m, Dryden scales
    "airspeed": 0.0,  # m/s the turbulence sweeps past; 0 = W20
    "gust_amplitude": [0.0, 40.0],  # m/s, uniform in [lo, hi]
    "gust_azimuth": [0.0, 360.0],  # deg, direction in the horizontal plane from world x
    "gust_elevation": [-30.0, 30.0],  # deg above the horizontal
    "gust_onset": [5.0, 90.0],  # s
    "gust_ramp_up": [0.5, 2.0],  # s (ramp_down = ramp_up)
    "gust_hold": [0.0, 3.0],  # s
    "band_every": 1,  # keep every m-th recorded sample for the error band
}
SCHEMA = {
    "experiment": build.EXPERIMENT_SCHEMA,
    "plant": FREE,
    **{n: k.schema for n, k in controller_kinds.REGISTRY.items()},
    "montecarlo": MC_SCHEMA,
    "execution": studies.TIMED_EXECUTION_SCHEMA,
    "output": studies.OUTPUT_SCHEMA,
}
CONTROLLERS = tuple(controller_kinds.REGISTRY)
RANGES = (
    "gust_amplitude",
    "gust_azimuth",
    "gust_elevation",
    "gust_onset",
    "gust_ramp_up",
    "gust_hold",
)
STAT_METRICS = ("rmse", "ise", "max_abs_u", "settling_time", "final_rules")


def _range(mc, key):
    v = mc[key]
    if (
        not isinstance(v, list)
        or len(v) != 2
        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        or not all(math.isfinite(x) for x in v)
        or v[0] > v[1]
    ):
        raise ConfigError(
            f"config key montecarlo.{key} = {v!r}: must be [lo, hi] with finite lo <= hi"
        )
    return float(v[0]), float(v[1])


def draw_winds(
    mc: dict[str, Any], n: int, seed: int
) -> tuple[wind_model.WindParams, dict[str, np.ndarray]]:
    """(WindParams batched [n], draws dict of [n] host arrays): turbulence + one random gust."""
    ranges = {k: _range(mc, k) for k in RANGES}
    rng = np.random.default_rng(int(seed))
    d = {k: rng.uniform(lo, hi, size=n) for k, (lo, hi) in ranges.items()}
    az, el = np.deg2rad(d["gust_azimuth"]), np.deg2rad(d["gust_elevation"])
    direction = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    kind = check_choice("montecarlo.turbulence", mc["turbulence"], studies.TURBULENCE)
    turb = {}
    if kind != "none":
        w20 = wind_model.W20_KNOTS[kind] * wind_model.KNOT
        turb = dict(
            w20=w20, altitude=mc["altitude"], airspeed=mc["airspeed"] if mc["airspeed"] > 0 else w20
        )
    try:
        wp = wind_model.make_params(
            gust_amplitude=d["gust_amplitude"],
            gust_direction=direction,
            gust_start=d["gust_onset"],
            gust_ramp_up=d["gust_ramp_up"],
            gust_ramp_down=d["gust_ramp_up"],
            gust_hold=d["gust_hold"],
            **turb,
        )
    except ValueError as exc:
        raise ConfigError(f"config montecarlo: {str(exc).splitlines()[0]}") from None
    return jax.tree_util.tree_map(np.asarray, wp), d


def make_chunk_fn(
    sims: dict[str, loop.Simulator], dt: float, band_every: int
) -> execution.TimeSplit:
    """Every controller on each row's (reference, wind, key): metrics and the error band."""

    def inputs(row, shared):
        pp, cps, noise = shared
        return pp, cps, loop.Scenario(row["ref"], row["wind"], row["key"], noise)

    def finish(row, shared, traces):
        out = {}
        for name, tr in traces.items():
            learns = controller_kinds.REGISTRY[name].learns
            for k, v in studies.run_metrics(tr, row["ref"], dt, learns).items():
                out[f"{name}.{k}"] = v
            out[f"{name}.e"] = (tr.r - tr.y)[::band_every]
        return out

    return studies.time_split(sims, inputs, finish)


def statistics(values: np.ndarray, failed: np.ndarray) -> dict[str, int | float]:
    """mean, std, q05, q50, q95, worst (max) over the finite, non-failed runs; n_failed."""
    ok = ~failed & np.isfinite(values)
    v = values[ok]
    out = {
        "n": int(values.size),
        "n_failed": int(failed.sum()),
        "n_undefined": int((~failed & ~np.isfinite(values)).sum()),
    }
    if v.size == 0:
        return {**out, **{k: float("nan") for k in ("mean", "std", "q05", "q50", "q95", "worst")}}
    q05, q50, q95 = np.quantile(v, [0.05, 0.5, 0.95])
    return {
        **out,
        "mean": float(v.mean()),
        "std": float(v.std()),
        "q05": float(q05),
        "q50": float(q50),
        "q95": float(q95),
        "worst": float(v.max()),
    }


def check_controllers(names: Any, section: str) -> list[str]:
    """A list of distinct controller names."""
    return controller_kinds.check_names(names, f"{section}.controllers")


def check_turbulence_scales(table: dict[str, Any], section: str) -> None:
    """The Dryden scales' altitude (> 0) and airspeed (>= 0) of a study's table."""
    if table["altitude"] <= 0 or table["airspeed"] < 0:
        bad = "altitude" if table["altitude"] <= 0 else "airspeed"
        raise ConfigError(
            f"config key {section}.{bad} = {table[bad]!r}: must be "
            f"{'> 0' if bad == 'altitude' else '>= 0 (0 = W20)'}"
        )


def controller_setups(cfg: dict[str, Any], names: list[str]) -> dict[str, studies.Setup]:
    """{built kind: Setup} the named controllers fly on (a fitted kind: the kind it is
    fitted on), each fitted kind's table and training references checked."""
    setups = {n: studies.build_setup(cfg, n) for n in controller_kinds.needs(names)}
    for n in names:
        if controller_kinds.REGISTRY[n].fitted_on:
            controller_kinds.REGISTRY[n].check(cfg, need_train=True)
            studies.check_references(cfg[n]["train_references"], f"{n}.train_references")
    return setups


def simulators(
    cfg: dict[str, Any],
    names: list[str],
    setups: dict[str, studies.Setup],
    out_dir: Path | str,
    **sim_kw: Any,
) -> tuple[dict[str, loop.Simulator], dict[str, Any], dict[str, Any]]:
    """({name: simulate}, {name: params stacked over channels}, {fitted kind: fit info}) of
    the named controllers; a fitted kind is fitted (or loaded) first and flies on the setup
    of the kind it is fitted on. `sim_kw`: `studies.simulator`'s options."""
    sims, params, fitted = {}, {}, {}
    for name in names:
        on = controller_kinds.REGISTRY[name].fitted_on
        if on:
            ctrl, params[name], fitted[name] = train_fitted(cfg, name, setups[on], out_dir)
            sims[name] = studies.simulator(setups[on], controller=ctrl, **sim_kw)
        else:
            sims[name] = studies.simulator(setups[name], **sim_kw)
            params[name] = setups[name].ctrl_params
    return sims, params, fitted


def prepare(cfg: dict[str, Any]) -> dict[str, Any]:
    """Everything the study needs from its config, checked on the host before anything is
    trained or compiled: controllers, keys, references (the TS training ones too), the
    setups, segments, the drawn winds and the TS table."""
    mc = cfg["montecarlo"]
    names = check_controllers(mc["controllers"], "montecarlo")
    n_keys = mc["seeds"]
    if not isinstance(n_keys, int) or n_keys < 1:
        raise ConfigError(f"config key montecarlo.seeds = {n_keys!r}: must be an integer >= 1")
    band_every = mc["band_every"]
    if not isinstance(band_every, int) or band_every < 1:
        raise ConfigError(
            f"config key montecarlo.band_every = {band_every!r}: must be an integer >= 1"
        )
    check_turbulence_scales(mc, "montecarlo")
    refs = studies.check_references(mc["references"], "montecarlo.references")
    setups = controller_setups(cfg, names)
    base = next(iter(setups.values()))
    segments = studies.time_segments(cfg, base)
    winds, draws = draw_winds(mc, n_keys, cfg["experiment"]["seed"])
    ref_params = [studies.reference_params(base, r, f"montecarlo.references ({r})") for r in refs]
    return {
        "names": names,
        "n_keys": n_keys,
        "band_every": band_every,
        "refs": refs,
        "setups": setups,
        "base": base,
        "segments": segments,
        "winds": winds,
        "draws": draws,
        "ref_params": ref_params,
    }


def _batch(pl, seed):
    """(reference index, key index, rows) of every (reference, key) pair, references
    outer: each row's reference, wind and PRNG key."""
    R, N = len(pl["refs"]), pl["n_keys"]
    i_ref, i_key = np.unravel_index(np.arange(R * N), (R, N))
    keys = studies.keys(seed, N)
    batch = {
        "ref": studies.stack_host([pl["ref_params"][i] for i in i_ref]),
        "wind": jax.tree_util.tree_map(lambda x: x[i_key], pl["winds"]),
        "key": keys[i_key],
    }
    return i_ref, i_key, batch


def run_study(
    study: studies.Opened, quiet: bool = False, chunk_delay: float = 0.0, segment_delay: float = 0.0
) -> dict[str, Any] | None:
    t0 = time.perf_counter()
    cfg = study.cfg
    pl = study.plan if study.plan is not None else prepare(cfg)
    names, n_keys, band_every, refs = pl["names"], pl["n_keys"], pl["band_every"], pl["refs"]
    setups, base, segments = pl["setups"], pl["base"], pl["segments"]
    draws = pl["draws"]

    sims, params, fitted = simulators(cfg, names, setups, study.out_dir)
    t_setup = time.perf_counter() - t0

    i_ref, i_key, batch = _batch(pl, cfg["experiment"]["seed"])
    dtype = np.asarray(jnp.asarray(0.0)).dtype
    shared = (base.plant_params, params, np.zeros((len(base.channels),), dtype))
    res, info = studies.run_chunks(
        study,
        make_chunk_fn(sims, base.dt, band_every),
        batch,
        shared,
        segments,
        "montecarlo",
        quiet=quiet,
        chunk_delay=chunk_delay,
        segment_delay=segment_delay,
    )
    t1 = time.perf_counter()
    if not execution.is_writer():
        return None
    t_rec = np.arange(base.horizon_steps // base.record_every) * base.record_every * base.dt
    t_band = t_rec[::band_every]
    montecarlo_report.write_results(
        study.out_dir, names, refs, draws, i_ref, i_key, res, base.channels
    )
    stats = write_stats(study.out_dir, names, refs, i_ref, res, base.channels)
    if studies.plots_enabled(study):
        montecarlo_report.plot(study.out_dir, names, refs, i_ref, res, t_band)
    results = {
        "n_keys": n_keys,
        "references": refs,
        "controllers": names,
        "stats": stats,
        **controller_kinds.fit_info(fitted),
        "horizon_steps": base.horizon_steps,
        "dt": base.dt,
    }
    timings = {
        "setup": t_setup,
        "compile": info["compile_s"],
        "chunks": info["run_s"],
        "write": time.perf_counter() - t1,
        "wall": time.perf_counter() - t0,
    }
    studies.write_summary(study, "montecarlo", results, timings, info["traces_by_fn"], chunks=info)
    results["execution"] = info
    return results


def _failed(res, name):
    """Diverged, non-finite or blown up (docs/studies.md): excluded from the statistics."""
    return studies.failed_runs(res, f"{name}.")


def write_stats(
    out_dir: Path | str,
    names: list[str],
    refs: list[str],
    i_ref: np.ndarray,
    res: dict[str, np.ndarray],
    channels: tuple[str, ...],
) -> dict[str, Any]:
    rows, out = [], {}
    for name in names:
        failed = _failed(res, name)
        for r_i, ref in enumerate(refs):
            sel = i_ref == r_i
            for m in STAT_METRICS:
                key = f"{name}.{m}"
                if key not in res:
                    continue
                v = np.asarray(res[key], float)
                v = v.reshape(v.shape[0], -1).mean(axis=1)
                s = statistics(v[sel], failed[sel])
                s["n_diverged"] = int(np.asarray(res[f"{name}.diverged"])[sel].sum())
                b = np.asarray(res[f"{name}.blown_up"])
                s["n_blown_up"] = int(b.reshape(b.shape[0], -1).any(-1)[sel].sum())
                out.setdefault(name, {}).setdefault(ref, {})[m] = s
                rows.append({"controller": name, "reference": ref, "metric": m, **s})
    cols = {k: np.asarray([r[k] for r in rows], object) for k in rows[0]}
    studies.write_csv(os.path.join(out_dir, "stats.csv"), cols)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    studies.add_common_arguments(parser)
    parser.add_argument("--seeds", type=int, default=None, help="N wind keys (montecarlo.seeds)")


def _flags(args: argparse.Namespace) -> None:
    if args.seeds is not None:
        args.set = list(args.set) + [f"montecarlo.seeds={args.seeds}"]


def _report(study: studies.Opened, results: dict[str, Any], args: argparse.Namespace) -> None:
    print(
        f"montecarlo: {results['n_keys']} keys x {len(results['references'])} references "
        f"x {len(results['controllers'])} controllers -> {study.out_dir}"
    )
    for name, per_ref in results["stats"].items():
        for ref, m in per_ref.items():
            s = m["rmse"]
            print(
                f"  {name:4s} {ref:10s} RMSE mean {s['mean']:.4g} std {s['std']:.3g} "
                f"q05/50/95 {s['q05']:.4g}/{s['q50']:.4g}/{s['q95']:.4g} worst "
                f"{s['worst']:.4g} failed {s['n_failed']}"
            )


STUDY = chunked("montecarlo", SCHEMA, prepare, run_study, _report, add_arguments, _flags)
