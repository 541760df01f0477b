"""`python -m sweeps paper`: PID, TS fuzzy and the G-controller on the paper's references.

Every reference x {no gust, gust} runs as one vmapped batch per controller kind
(one compile each, asserted). The TS baseline is trained on the PID batch's
no-gust data before it runs. Writes table.csv, table.md, summary.json and plots.
"""
import argparse
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import loop, metrics, references, tracking_floor
import plants_jax
from sweeps import build, controller_kinds, execution, files, plant_kinds, plotting, report
from sweeps.config import FREE, ConfigError, load, packaged

#: the kinds' result columns, in the order they run (a fitted kind after its base)
CONTROLLERS = tuple(k.column for k in controller_kinds.REGISTRY.values())
METRICS = ("rmse", "rmse_late", "rise_time", "settling_time")
PAPER_METRIC = {"rmse": "rmse", "rise_time": "rise_time_s", "settling_time": "settling_time_s"}

SCHEMA = {
    "experiment": {**build.EXPERIMENT_SCHEMA, "quick_horizon": 20.0},
    "paper": {
        # a run is a reference id for the plant's first channel, or "ch=id;ch=id"
        "runs": ["const10"],
        "gust": [False, True],
        "tracking_plots": [""],   # run names to plot (with and without gust)
        "gust_plot": "",          # run name whose gust case is plotted
        "rule_plots": [""],       # run names whose rule count is plotted
    },
    "plant": FREE,
    "gust": build.GUST_SCHEMA,
    **{n: k.schema for n, k in controller_kinds.REGISTRY.items()},
    # the PID tuning procedure of `python -m sweeps tune-pid` (sweeps/tune.py)
    "tune": {"references": ["step_0_10", "sq01_a4", "sine1"], "horizon": 50.0, "points": 6,
             "rounds": 3, "span": [1e-3, 3.0], "shrink": 4.0},
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plant", choices=plant_kinds.with_config("paper"), default="fwmav")
    p.add_argument("--config", default=None, help="TOML config (default: configs/paper_PLANT.toml)")
    p.add_argument("--out", default=None, help="output folder (default: runs/paper_PLANT)")
    p.add_argument("--quick", action="store_true", help="short horizon (experiment.quick_horizon)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set g.params.g0=5")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true")


def default_config(plant: str) -> Path:
    return packaged(f"paper_{plant}.toml")


def parse_run(name: str, channels: Sequence[str]) -> dict[str, str]:
    """'id' -> {first channel: id}; 'z=a;roll=b' -> {'z': 'a', 'roll': 'b'}."""
    if "=" not in name:
        return {channels[0]: name}
    out = {}
    for part in name.split(";"):
        ch, _, ref = part.partition("=")
        ch, ref = ch.strip(), ref.strip()
        if ch not in channels or not ref:
            raise ConfigError(f"config key paper.runs: {name!r}: each part must be channel=id "
                              f"with a channel in {', '.join(channels)}")
        out[ch] = ref
    return out


def run_batch(sim: loop.Simulator, pp: Any, cp: Any, sc: loop.Scenario
              ) -> tuple[loop.Trace, dict[str, jax.Array], float, float, int]:
    """jit(vmap(sim)) over the scenario axis: (traces, metrics, compile_s, run_s, n_traces)."""
    counter = execution.TraceCounter()
    fn = jax.jit(jax.vmap(counter.wrap(lambda c, s: _with_metrics(sim, pp, c, s)),
                          in_axes=(None, 0)))
    t0 = time.perf_counter()
    compiled = fn.lower(cp, sc).compile()
    t1 = time.perf_counter()
    trace, mets = jax.block_until_ready(compiled(cp, sc))
    t2 = time.perf_counter()
    return trace, mets, t1 - t0, t2 - t1, counter.count


def _with_metrics(sim, pp, cp, sc):
    trace = sim(pp, cp, sc)
    return trace, metrics.summarize_trace(trace, sc.ref)


def run(args: argparse.Namespace) -> int:
    path = args.config or default_config(args.plant)
    cfg = load(SCHEMA, path, args.set)
    build.check_plant_matches(cfg, args.plant)
    out = Path(args.out or f"runs/paper_{args.plant}")
    prepared = execution.claim_out_dir(str(out), lambda: prepare(cfg, quick=args.quick))
    summary = run_study(cfg, out, quick=args.quick, plots=not args.no_plots,
                        say=(lambda *a: None) if args.quiet else print, config_file=path,
                        prepared=prepared)
    if not args.quiet:
        print((out / "table.md").read_text())
        plotted = bool(summary["results"].get("plots"))
        print(f"wrote {out}/ (config.json, study.json, table.csv, table.md, summary.json"
              f"{', plots' if plotted else ''}) in {summary['run']['timings_s']['wall']:.1f} s")
        if not args.no_plots:
            plotting.available()            # one line where matplotlib is missing
    return 0


def prepare(cfg: dict[str, Any], quick: bool = False) -> dict[str, Any]:
    """Every check of the paper job's config and its host-side inputs (no compile)."""
    exp = cfg["experiment"]
    for kind in controller_kinds.REGISTRY.values():
        kind.check(cfg)
    plant, pp, dt = build.build_plant(exp, cfg["plant"])
    hkey = "experiment.quick_horizon" if quick else "experiment.horizon"
    steps = build.horizon_steps(exp, dt, exp["quick_horizon"] if quick else None, key=hkey)
    pc = cfg["paper"]
    run_names = list(pc["runs"])
    if not run_names:
        raise ConfigError("config key paper.runs = []: must name at least one run")
    if len(set(run_names)) != len(run_names):
        raise ConfigError(f"config key paper.runs = {run_names!r}: names a run twice")
    run_refs = [parse_run(n, plant.channels) for n in run_names]
    for i, refs in enumerate(run_refs):
        for ref in refs.values():
            build.check_reference_id(ref, f"paper.runs[{i}]")
    conditions = list(pc["gust"])
    if not conditions or len(set(conditions)) != len(conditions):
        raise ConfigError(f"config key paper.gust = {conditions!r}: must be [false], [true] "
                          f"or [false, true]")
    for key in ("tracking_plots", "rule_plots"):
        for i, name in enumerate(pc[key]):
            if name and name not in run_names:
                raise ConfigError(f"config key paper.{key}[{i}] = {name!r}: must be one of "
                                  f"paper.runs ({', '.join(run_names)}) or \"\"")
    if pc["gust_plot"] and pc["gust_plot"] not in run_names:
        raise ConfigError(f"config key paper.gust_plot = {pc['gust_plot']!r}: must be one of "
                          f"paper.runs ({', '.join(run_names)}) or \"\"")
    runs = [(refs, g) for g in conditions for refs in run_refs]
    sc = build.scenarios(plant, runs, cfg["gust"], exp["seed"])
    built = {n: k.build(cfg, plant, dt) for n, k in controller_kinds.REGISTRY.items()
             if k.build is not None}
    return dict(plant=plant, pp=pp, dt=dt, steps=steps, run_names=run_names, run_refs=run_refs,
                conditions=conditions, runs=runs, sc=sc, built=built)


def run_study(cfg: dict[str, Any], out: Path | str, quick: bool = False, plots: bool = True,
              say: Callable[..., Any] = print, config_file: Path | str = "",
              prepared: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run every run x condition for every controller kind; write the outputs; return the
    summary (`execution.summary`: results, run)."""
    t_start = time.perf_counter()
    exp = cfg["experiment"]
    p = prepared if prepared is not None else prepare(cfg, quick)
    Path(out).mkdir(parents=True, exist_ok=True)
    sid = files.write_study_record(out, "paper", cfg)
    plant, pp, dt, steps = p["plant"], p["pp"], p["dt"], p["steps"]
    run_names, run_refs, conditions, runs = (p["run_names"], p["run_refs"], p["conditions"],
                                             p["runs"])
    sc = p["sc"]

    def sim_for(ctrl):
        return loop.build_simulate(plant, ctrl, physics=plants_jax.physics,
                                   horizon_steps=steps, dt=dt, n_sub=exp["n_sub"],
                                   record_every=exp["record_every"])

    say(f"paper: {plant.name}, {len(runs)} runs x {len(CONTROLLERS)} controllers, "
        f"{steps} steps of {dt:g} s")
    results, timing, traces, fits = {}, {}, {}, {}
    for name, kind in controller_kinds.REGISTRY.items():
        if kind.fitted_on:
            base = controller_kinds.REGISTRY[kind.fitted_on].column
            ctrl, params, fits[name] = _fit(cfg, kind, plant, results[base][0], runs, dt)
        else:
            ctrl, params = p["built"][name]
        results[kind.column] = run_batch(sim_for(ctrl), pp, params, sc)
    for name, (_, _, c_s, r_s, n_tr) in results.items():
        if n_tr != 1:
            raise RuntimeError(f"{name}: the paper batch traced {n_tr} times, expected one compile")
        timing[name] = {"compile_s": round(c_s, 3), "run_s": round(r_s, 3)}
        traces[name] = n_tr
        say(f"  {name:13s} compile {c_s:6.2f} s, run {r_s:6.2f} s")

    out = Path(out)
    rows = _rows(results, run_names, run_refs, conditions, plant)
    paper_table = report.paper_table(plant_kinds.of(plant).paper_table)
    floors = unreachable_rows(plant, pp, dt, run_names, run_refs)
    n_ok, n_rows = report.write_tables(out, rows, paper_table, CONTROLLERS, METRICS, PAPER_METRIC,
                                       floors=floors)
    results_doc = {
        "plant": plant.name, "quick": bool(quick), "horizon_steps": steps, "dt": dt,
        "runs": len(runs), **{f"{n}_fit_rmse": f for n, f in fits.items()},
        "counters": _counters(results, run_names, conditions),
        "ordering_holds": {"rows": n_rows, "holds": n_ok}, "physically_unreachable": floors,
    }
    if plots:
        results_doc["plots"] = report.paper_plots(out, results, run_names, conditions,
                                                  cfg["paper"], plant)
    timing["wall"] = round(time.perf_counter() - t_start, 3)
    summary = execution.summary("paper", cfg, results_doc, timing, traces, study_id=sid,
                                config_file=str(config_file))
    execution.atomic_write_json(out / "summary.json", summary)
    return summary


def unreachable_rows(plant: plants_jax.Plant, pp: Any, dt: float, run_names: Sequence[str],
                     run_refs: Sequence[Mapping[str, str]],
                     periods: float = 2) -> dict[str, dict[str, Any]]:
    """{run: floor} for periodic references (>= 0.5 Hz) the first channel cannot follow:
    their RMSE floor under the plant's acceleration range (gcjax.tracking_floor), over
    `periods` periods, exceeds 5 % of the reference's excursion. Plants of one loop only
    (the range is the first channel's with every actuator at a limit)."""
    if len(plant.channels) != 1:
        return {}
    lo, hi = build.acceleration_range(plant, pp, dt)
    out = {}
    for name, refs in zip(run_names, run_refs):
        p = plant_kinds.reference(refs[plant.channels[0]])
        f = float(p.freq)
        if int(p.kind) not in (references.KIND_SQUARE, references.KIND_SAW,
                               references.KIND_SINE) or f < 0.5:
            continue
        t = dt * np.arange(int(round(periods / f / dt)))
        r = np.asarray(references.reference(jnp.asarray(t), p)[0])
        floor, _ = tracking_floor.rmse_floor(r, dt, lo, hi)
        if floor > 0.05 * max(np.ptp(r), 1e-12):
            out[name] = {"rmse_floor": round(floor, 4), "acc_range": [round(lo, 2), round(hi, 2)],
                         "peak_acc_needed": "unbounded" if int(p.kind) != references.KIND_SINE
                         else round(float(p.amp) * (2 * np.pi * f) ** 2, 1)}
    return out


def _fit(cfg, kind, plant, base_trace, runs, dt):
    """A fitted kind (the TS baseline), fitted per channel on its base kind's batch: the
    no-gust runs of its training references. Returns (controller, params, {channel: fit})."""
    train = set(cfg[kind.name]["train_references"])
    idx = [i for i, (refs, g) in enumerate(runs) if not g and set(refs.values()) & train]
    if not idx:
        idx = [i for i, (_, g) in enumerate(runs) if not g] or list(range(len(runs)))
    sub = jax.tree_util.tree_map(lambda x: x[np.asarray(idx)], base_trace)
    ctrl, params, fits = kind.fit(cfg, sub, dt, len(plant.channels))
    return ctrl, params, dict(zip(plant.channels, fits))


def _rows(results, run_names, run_refs, conditions, plant):
    """{(run, channel, gust): {controller: {metric: value}}} for the channels each run names."""
    rows = {}
    n = len(run_names)
    for ci, g in enumerate(conditions):
        for ri, name in enumerate(run_names):
            i = ci * n + ri
            for c, ch in enumerate(plant.channels):
                if ch not in run_refs[ri]:
                    continue
                key = (name, ch, g)
                rows[key] = {}
                for ctrl in CONTROLLERS:
                    m = results[ctrl][1]
                    rows[key][ctrl] = {k: float(np.asarray(m[k])[i, c]) for k in
                                       (*METRICS, "final_rules", "max_abs_u", "nonfinite")}
    return rows


def _counters(results, run_names, conditions):
    """The learning kinds' rule counters per run; diverged and blown-up runs per kind."""
    names = ("n_grown", "n_pruned", "n_merged", "n_overflow", "n_repairs")
    out = {}
    n = len(run_names)
    for kind in controller_kinds.REGISTRY.values():
        if not kind.learns:
            continue
        st = results[kind.column][0].ctrl_state
        out[kind.column] = {}
        for ci, g in enumerate(conditions):
            for ri, name in enumerate(run_names):
                out[kind.column][f"{name}{' gust' if g else ''}"] = {
                    k: np.asarray(getattr(st, k))[ci * n + ri].tolist() for k in names}
    div = {ctrl: int(np.asarray(results[ctrl][0].diverged).sum()) for ctrl in CONTROLLERS}
    blown = {ctrl: int(np.asarray(results[ctrl][1]["blown_up"]).any(-1).sum())
             for ctrl in CONTROLLERS}
    return {**out, "diverged_runs": div, "blown_up_runs": blown}


__all__ = ["add_arguments", "run", "run_study", "run_batch", "parse_run", "SCHEMA"]
