"""`python -m sweeps paper`: PID, TS fuzzy and the G-controller on the paper's references.

Every reference x {no gust, gust} runs as one vmapped batch per controller kind
(one compile each, asserted), each one chunk of the chunk engine, kept in
OUT/batches/KIND/ as it finishes, so `--resume OUT` after a kill keeps the finished
kinds. The TS baseline is trained on the PID batch's no-gust data before it runs.
Writes config.json, study.json, table.csv, table.md, summary.json and plots.
"""

import argparse
import shutil
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from gcjax import loop, metrics
from sweeps import (
    build,
    controller_kinds,
    execution,
    files,
    plant_kinds,
    report,
    resume,
    setups,
    unreachable,
)
from sweeps.config import FREE, ConfigError, packaged

#: the kinds' result columns, in the order they run (a fitted kind after its base)
CONTROLLERS = tuple(k.column for k in controller_kinds.REGISTRY.values())
METRICS = ("rmse", "rmse_late", "rise_time", "settling_time")
PAPER_METRIC = {"rmse": "rmse", "rise_time": "rise_time_s", "settling_time": "settling_time_s"}
#: each kind's batch is kept in OUT/batches/KIND/ (the chunk engine's files)
BATCHES = "batches"

SCHEMA = {
    "experiment": {**build.EXPERIMENT_SCHEMA, "quick_horizon": 20.0},
    "paper": {
        # a run is a reference id for the plant's first channel, or "ch=id;ch=id"
        "runs": ["const10"],
        "gust": [False, True],
        "tracking_plots": [""],  # run names to plot (with and without gust)
        "gust_plot": "",  # run name whose gust case is plotted
        "rule_plots": [""],  # run names whose rule count is plotted
    },
    "plant": FREE,
    "gust": build.GUST_SCHEMA,
    **{n: k.schema for n, k in controller_kinds.REGISTRY.items()},
    # the PID tuning procedure of `python -m sweeps tune-pid` (sweeps/tune.py)
    "tune": {
        "references": ["step_0_10", "sq01_a4", "sine1"],
        "horizon": 50.0,
        "points": 6,
        "rounds": 3,
        "span": [1e-3, 3.0],
        "shrink": 4.0,
        "starts": 1,
        "conditions": ["none"],
        "turbulence": "moderate",
    },
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plant",
        choices=plant_kinds.with_config("paper"),
        default=None,
        help="the plant (default: fwmav; with --resume, the study's)",
    )
    p.add_argument("--config", default=None, help="TOML config (default: configs/paper_PLANT.toml)")
    p.add_argument("--out", default=None, help="output folder (default: runs/paper_PLANT)")
    p.add_argument("--quick", action="store_true", help="short horizon (experiment.quick_horizon)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set g.params.g0=5",
    )
    resume.add_argument(p, "paper")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true")


def default_config(plant: str) -> Path:
    return packaged(f"paper_{plant}.toml")


def run_kind(
    sim: loop.Simulator, pp: Any, cp: Any, sc: loop.Scenario, out_dir: Path | str, study_id: str
) -> tuple[loop.Trace, dict[str, np.ndarray], float, float, int]:
    """One kind's batch, vmapped over the scenario axis, as one chunk of the chunk engine
    (`execution.run_whole_batch`): its traces and metrics are kept in `out_dir`, so a
    resumed study keeps a finished kind. Returns (traces, metrics, compile_s, run_s,
    traces counted); a kept kind compiles and traces nothing."""

    def batch(rows, cp):
        return jax.vmap(lambda s: _with_metrics(sim, pp, cp, s))(rows)

    (trace, mets), info = execution.run_whole_batch(
        batch,
        sc,
        shared=cp,
        out_dir=str(out_dir),
        study_id=study_id,
        desc=f"paper.{Path(out_dir).name}",
    )
    return trace, mets, info["compile_s"], info["run_s"], info["traces"]


def _with_metrics(sim, pp, cp, sc):
    trace = sim(pp, cp, sc)
    return trace, metrics.summarize_trace(trace, sc.ref)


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
    run_refs = [build.parse_run(n, plant.channels) for n in run_names]
    for i, refs in enumerate(run_refs):
        for ref in refs.values():
            build.check_reference_id(ref, f"paper.runs[{i}]")
    conditions = list(pc["gust"])
    if not conditions or len(set(conditions)) != len(conditions):
        raise ConfigError(
            f"config key paper.gust = {conditions!r}: must be [false], [true] or [false, true]"
        )
    for key in ("tracking_plots", "rule_plots"):
        for i, name in enumerate(pc[key]):
            if name and name not in run_names:
                raise ConfigError(
                    f"config key paper.{key}[{i}] = {name!r}: must be one of "
                    f'paper.runs ({", ".join(run_names)}) or ""'
                )
    if pc["gust_plot"] and pc["gust_plot"] not in run_names:
        raise ConfigError(
            f"config key paper.gust_plot = {pc['gust_plot']!r}: must be one of "
            f'paper.runs ({", ".join(run_names)}) or ""'
        )
    runs = [(refs, g) for g in conditions for refs in run_refs]
    sc = build.scenarios(plant, runs, cfg["gust"], exp["seed"])
    built = {
        n: k.build(cfg, plant, dt)
        for n, k in controller_kinds.REGISTRY.items()
        if k.build is not None
    }
    return dict(
        plant=plant,
        pp=pp,
        dt=dt,
        steps=steps,
        run_names=run_names,
        run_refs=run_refs,
        conditions=conditions,
        runs=runs,
        sc=sc,
        built=built,
    )


def run_study(
    cfg: dict[str, Any],
    out: Path | str,
    quick: bool = False,
    plots: bool = True,
    say: Callable[..., Any] = print,
    config_file: Path | str = "",
    prepared: dict[str, Any] | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Run every run x condition for every controller kind; write the outputs; return the
    summary (`execution.summary`: results, run). Each kind's batch is kept in
    `out/batches/KIND/` as it finishes: `resume` keeps the finished ones (else a new
    study starts over)."""
    t_start = time.perf_counter()
    p = prepared if prepared is not None else prepare(cfg, quick)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        shutil.rmtree(out / BATCHES, ignore_errors=True)
    sid = files.write_study_record(out, "paper", cfg, quick=bool(quick))
    plant, dt, steps, runs = p["plant"], p["dt"], p["steps"], p["runs"]
    say(
        f"paper: {plant.name}, {len(runs)} runs x {len(CONTROLLERS)} controllers, "
        f"{steps} steps of {dt:g} s"
    )
    results, fits = _run_kinds(cfg, p, out, sid)
    timing, traces = _timings(results, say)
    results_doc = _write_outputs(cfg, p, out, results, fits, quick, plots)
    timing["wall"] = round(time.perf_counter() - t_start, 3)
    summary = execution.summary(
        "paper",
        cfg,
        results_doc,
        timing,
        traces,
        study_id=sid,
        config_file=str(config_file),
        resumed=bool(resume),
    )
    execution.atomic_write_json(out / "summary.json", summary)
    return summary


def _timings(results, say):
    """({kind: compile and run seconds}, {kind: traces counted}) of the kinds' batches,
    each kind's line said."""
    timing, traces = {}, {}
    for name, (_, _, c_s, r_s, n_tr) in results.items():
        timing[name] = {"compile_s": round(c_s, 3), "run_s": round(r_s, 3)}
        traces[name] = n_tr
        say(
            f"  {name:13s} compile {c_s:6.2f} s, run {r_s:6.2f} s"
            f"{' (kept from the resumed study)' if n_tr == 0 else ''}"
        )
    return timing, traces


def _write_outputs(cfg, p, out, results, fits, quick, plots):
    """Write table.csv, table.md and (with `plots`) the figures; return the summary's
    results."""
    plant, pp, dt, steps = p["plant"], p["pp"], p["dt"], p["steps"]
    run_names, run_refs, conditions, runs = (
        p["run_names"],
        p["run_refs"],
        p["conditions"],
        p["runs"],
    )
    rows = _rows(results, run_names, run_refs, conditions, plant)
    paper_table = report.paper_table(plant_kinds.of(plant).paper_table)
    floors = unreachable.unreachable_rows(plant, pp, dt, run_names, run_refs)
    n_ok, n_rows = report.write_tables(
        out, rows, paper_table, CONTROLLERS, METRICS, PAPER_METRIC, floors=floors
    )
    results_doc = {
        "plant": plant.name,
        "quick": bool(quick),
        "horizon_steps": steps,
        "dt": dt,
        "runs": len(runs),
        **{f"{n}_fit_rmse": f for n, f in fits.items()},
        "counters": _counters(results, run_names, conditions),
        "ordering_holds": {"rows": n_rows, "holds": n_ok},
        "physically_unreachable": floors,
    }
    if plots:
        results_doc["plots"] = report.paper_plots(
            out, results, run_names, conditions, cfg["paper"], plant
        )
    return results_doc


def _run_kinds(cfg, p, out, sid):
    """{column: run_kind's tuple} of every kind, in the registry's order (a fitted kind
    after its base), and {kind: fit}. A kind that traces more than once is an error."""
    exp, plant, dt = cfg["experiment"], p["plant"], p["dt"]
    results, fits = {}, {}
    for name, kind in controller_kinds.REGISTRY.items():
        if kind.fitted_on:
            base = controller_kinds.REGISTRY[kind.fitted_on].column
            ctrl, params, fits[name] = _fit(cfg, kind, plant, results[base][0], p["runs"], dt)
        else:
            ctrl, params = p["built"][name]
        sim = setups.flight(
            plant,
            ctrl,
            horizon_steps=p["steps"],
            dt=dt,
            n_sub=exp["n_sub"],
            record_every=exp["record_every"],
        )
        try:
            results[kind.column] = run_kind(
                sim, p["pp"], params, p["sc"], out / BATCHES / kind.column, sid
            )
        finally:
            # the Ctrl-C line names the paper's folder and counts kinds, not chunks
            execution.progress.note(
                str(out), len(results), len(controller_kinds.REGISTRY), "controller batches"
            )
        n_tr = results[kind.column][4]
        if n_tr > 1:
            raise RuntimeError(
                f"{kind.column}: the paper batch traced {n_tr} times, expected one compile"
            )
    return results, fits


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
                    rows[key][ctrl] = {
                        k: float(np.asarray(m[k])[i, c])
                        for k in (*METRICS, "final_rules", "max_abs_u", "nonfinite")
                    }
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
                    k: np.asarray(getattr(st, k))[ci * n + ri].tolist() for k in names
                }
    div = {ctrl: int(np.asarray(results[ctrl][0].diverged).sum()) for ctrl in CONTROLLERS}
    blown = {
        ctrl: int(np.asarray(results[ctrl][1]["blown_up"]).any(-1).sum()) for ctrl in CONTROLLERS
    }
    return {**out, "diverged_runs": div, "blown_up_runs": blown}


def _report(f: resume.Folder, summary: dict[str, Any]) -> None:
    print((f.out / "table.md").read_text())
    plotted = bool(summary["results"].get("plots"))
    print(
        f"wrote {f.out}/ (config.json, study.json, batches/, table.csv, table.md, summary.json"
        f"{', plots' if plotted else ''}) in {summary['run']['timings_s']['wall']:.1f} s"
    )


STUDY = resume.folder_study("paper", SCHEMA, prepare, run_study, add_arguments, _report)

__all__ = ["add_arguments", "STUDY", "run_study", "run_kind", "SCHEMA", "BATCHES"]
