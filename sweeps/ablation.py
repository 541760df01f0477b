"""`python -m sweeps ablation`: what each learning part of the G-controller is worth.

Every variant flies the training references and the held-out references (fixed
before any tuning, never tuned on) under each condition (no wind, the paper's gust,
Dryden turbulence) as one vmapped batch, one compile per variant kind. Every tuned
law gets the same procedure and budget (`sweeps/lawtune.py`) on the training
references under the tuning's conditions (`tune.conditions`): the PID, the fixed
sliding-gain law, the fixed feedforward + feedback law, the learner's rates γ or its
leak ν (`tune.learner`; with the paper's laws γ). The hindsight oracle is the fixed
law tuned on each held-out reference itself: reported, never used for a choice. Each
tuned law and each variant's batch is kept as it finishes, so `--resume OUT` after a
kill goes on from there. Writes ablation.csv, ablation.md, diagnostics.npz,
summary.json and plots (docs/learning.md).
"""

import argparse
import shutil
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import Controller, loop, references, sliding_law, tracking_floor
from plants_jax import altitude_references
from sweeps import (
    ablation_plots,
    ablation_report,
    build,
    controller_kinds,
    execution,
    files,
    plant_kinds,
    resume,
    setups,
)
from sweeps.ablation_setup import CONDITIONS, VARIANTS, prepare
from sweeps.ablation_tuning import TUNED, Kept, tune_all
from sweeps.config import FREE

SCHEMA = {
    "experiment": {**build.EXPERIMENT_SCHEMA, "quick_horizon": 20.0},
    "plant": FREE,
    "gust": build.GUST_SCHEMA,
    "ablation": {
        "train": list(altitude_references.TRAIN_REFERENCES),
        "heldout": list(altitude_references.HELDOUT_REFERENCES),
        "conditions": list(CONDITIONS),
        "turbulence": "moderate",
        "window": 10.0,
        "late_after": 20.0,
        "variants": [],
    },  # [] = every variant of VARIANTS
    "tune": {
        "points": 5,
        "rounds": 3,
        "shrink": 4.0,
        "horizon": 50.0,
        "quick_points": 3,
        "quick_rounds": 2,
        "starts": 3,
        "quick_starts": 1,
        "conditions": list(CONDITIONS),
        "pid_range": [1e-3, 30.0],
        "alpha_range": [1e-3, 30.0],
        "ff_range": [1e-3, 3.0],
        "gamma_range": [1e-2, 100.0],
        "nu_range": [1e-4, 1.0],
        "x_scale": [2.0, 4.0],
        "learner": "gamma",
    },  # the learner's field the tuning searches: gamma or nu
    # the built controller kinds' sections: the learner (variant "g_full") and the baselines
    **{n: controller_kinds.REGISTRY[n].schema for n in controller_kinds.BUILT},
}
#: what a resumed study keeps: each variant's batch (and every tuned law's values, TUNED)
BATCHES = "batches"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plant",
        choices=plant_kinds.with_config("ablation"),
        default=None,
        help="the plant (default: fwmav; with --resume, the study's)",
    )
    p.add_argument(
        "--config", default=None, help="TOML config (default: configs/ablation_PLANT.toml)"
    )
    p.add_argument("--out", default=None, help="output folder (default: runs/ablation_PLANT)")
    p.add_argument(
        "--quick", action="store_true", help="short horizon and a small tuning grid (a smoke run)"
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    resume.add_argument(p, "ablation")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true")


def _subset(sc, idx):
    return jax.tree_util.tree_map(lambda x: x[np.asarray(idx)], sc)


def with_sums(ctrl: Controller) -> Controller:
    """`ctrl` whose state also sums u_ARC², u_g², u² (per-window RMS diagnostics)."""

    def init(params):
        return ctrl.init(params), jnp.zeros((3,), jnp.asarray(0.0).dtype)

    def update(state, obs, params):
        inner, acc = state
        inner, u, info = ctrl.update(inner, obs, params)
        acc = acc + jnp.stack([info["u_arc"] ** 2, info["u_g"] ** 2, u**2]).astype(acc.dtype)
        return (inner, acc), u, info

    return Controller(init, update)


def _diag(state):
    """Per-window snapshot of a controller state [n_ch ...] (NaN where it has no such part)."""
    inner, acc = state
    nan = jnp.full(acc.shape[:-1], jnp.nan, acc.dtype)
    out = {"sum_u_arc2": acc[..., 0], "sum_u_g2": acc[..., 1], "sum_u2": acc[..., 2]}
    if hasattr(inner, "alpha"):
        out["alpha"] = inner.alpha
        active = inner.active
        G = inner.G
        if G.ndim == active.ndim + 1:  # global [.., R·n, R·n]; local is [.., R, n, n]
            n = G.shape[-1] // active.shape[-1]
            diag = jnp.diagonal(G, axis1=-2, axis2=-1)
            mask = jnp.repeat(active, n, axis=-1)
            out["G_trace"] = jnp.sum(jnp.where(mask, diag, 0.0), axis=-1)
            out["G_min_eig"] = jnp.linalg.eigvalsh(G)[..., 0]
        else:  # local [.., R, n, n]
            diag = jnp.diagonal(G, axis1=-2, axis2=-1)
            out["G_trace"] = jnp.sum(jnp.where(active[..., None], diag, 0.0), axis=(-2, -1))
            eig = jnp.linalg.eigvalsh(G)[..., 0]
            out["G_min_eig"] = jnp.min(jnp.where(active, eig, jnp.inf), axis=-1)
        for k in ("n_grown", "n_pruned", "n_merged"):
            out[k] = getattr(inner, k)
        out["n_rules"] = jnp.sum(active, axis=-1)
    else:
        out.update(
            alpha=jnp.full(acc.shape[:-1] + (3,), jnp.nan, acc.dtype), G_trace=nan, G_min_eig=nan
        )
        for k in ("n_grown", "n_pruned", "n_merged", "n_rules"):
            out[k] = jnp.zeros(acc.shape[:-1], jnp.int32)
    return out


def evaluate(
    p: dict[str, Any],
    ctrl: Controller,
    params: Any,
    sc: loop.Scenario,
    out_dir: Path | str,
    study_id: str,
    per_run: bool = False,
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]], dict[str, Any]]:
    """One vmapped batch (`params` shared, or one per run with `per_run`) as one chunk of
    the chunk engine, kept in `out_dir` (`execution.run_whole_batch`): per-run RMSE,
    divergence, the error trace and per-window diagnostics, and the engine's info (its
    trace count: one, or none for a kept batch)."""
    plant, pp, dt, steps, window = p["plant"], p["pp"], p["dt"], p["steps"], p["window"]
    sim = setups.flight(plant, with_sums(ctrl), horizon_steps=steps, dt=dt)
    n_win = steps // window

    def one(cp, s):
        c = sim.start(pp, cp, s)

        def body(c, _):
            c, rec = sim.advance(c, pp, cp, s, window)
            return c, (rec, _diag(c.ctrl))

        c, (rec, diag) = jax.lax.scan(body, c, None, length=n_win)
        rec = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), rec)
        tr = sim.finish(c, loop.Records(*rec))
        return loop.rmse(tr), tr.diverged, tr.e, diag

    if per_run:

        def batch(rows, _):
            return jax.vmap(one)(*rows)

        rows, shared = (params, sc), None
    else:

        def batch(rows, cp):
            return jax.vmap(one, in_axes=(None, 0))(cp, rows)

        rows, shared = sc, params
    return execution.run_whole_batch(
        batch,
        rows,
        shared=shared,
        out_dir=str(out_dir),
        study_id=study_id,
        desc=f"ablation.{Path(out_dir).name}",
    )


def _floors(p):
    """{held-out run naming the first channel: the lowest whole-run RMSE on that channel
    the plant's acceleration range allows}; plants of one loop only, as the paper job's
    (the range is one step from rest with every actuator at a limit, which a plant with
    rotor lag or coupled loops does not reach in one step)."""
    if len(p["plant"].channels) != 1:
        return {}
    lo, hi = build.acceleration_range(p["plant"], p["pp"], p["dt"])
    t = jnp.asarray(p["dt"] * np.arange(p["steps"]))
    first = p["plant"].channels[0]
    out = {}
    for run in p["sets"]["heldout"]:
        ref = build.parse_run(run, p["plant"].channels).get(first)
        if ref is not None:
            r = np.asarray(references.reference(t, plant_kinds.reference(ref))[0])
            out[run] = tracking_floor.rmse_floor_windows(
                r, p["dt"], lo, hi, window_steps=250, iters=3000
            )
    return out


def _kind_ctrl(p, name):
    family = VARIANTS[name][0]
    return {
        "learner": lambda: p["variants_g"][name][0],
        "baseline": lambda: p["baselines"][name][0],
        "sliding": sliding_law.sliding_controller,
    }[family]()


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
    """Tune, evaluate every variant, write the outputs; return the summary. Each tuned law
    is kept in `OUT/tuned.json` and each variant's batch in `OUT/batches/VARIANT/` as it
    finishes: `resume` keeps them (else a new study starts over)."""
    t_start = time.perf_counter()
    p = prepared if prepared is not None else prepare(cfg, quick)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        shutil.rmtree(out / BATCHES, ignore_errors=True)
        (out / TUNED).unlink(missing_ok=True)
    sid = files.write_study_record(out, "ablation", cfg, quick=bool(quick))
    say(
        f"ablation: {p['plant'].name}, {len(p['runs'])} runs x {len(p['variants'])} variants, "
        f"{p['steps']} steps of {p['dt']:g} s"
    )
    tuned, tuning = tune_all(p, say, Kept(out, sid, resume))
    results, timing = _evaluate_all(p, tuned, out, sid, say)
    results_doc = _write_results(p, out, results, tuning, quick, plots)
    timings = {
        **{k: t["wall_s"] for k, t in timing.items()},
        "wall": round(time.perf_counter() - t_start, 2),
    }
    summary = execution.summary(
        "ablation",
        cfg,
        results_doc,
        timings,
        {k: t["traces"] for k, t in timing.items()},
        study_id=sid,
        config_file=str(config_file),
        resumed=bool(resume),
    )
    execution.atomic_write_json(out / "summary.json", summary)
    return summary


def _write_results(p, out, results, tuning, quick, plots):
    """The tables (and with `plots` the plots) of every variant's results, written in `out`;
    returns the summary's results."""
    rows = ablation_report.rows(
        results,
        p["runs"],
        p["window"] * p["dt"],
        p["late_after"],
        channels=p["plant"].channels,
        run_channels=p["run_channels"],
    )
    floors = _floors(p)
    tables = ablation_report.write(out, rows, results, p, p["variants"], floors)
    results_doc = {
        "plant": p["plant"].name,
        "quick": bool(quick),
        "horizon_steps": p["steps"],
        "dt": p["dt"],
        "runs": len(p["runs"]),
        "variants": {k: VARIANTS[k][1] for k in p["variants"]},
        "tuning": tuning,
        "tables": tables,
    }
    if plots:
        results_doc["plots"] = ablation_plots.plots(out, results, p)
    return results_doc


def _evaluate_all(p, tuned, out, sid, say):
    """Every variant's batch with its tuned params: ({variant: results}, {variant:
    timing}). A variant that traces more than once is an error."""
    late = int(round(p["late_after"] / p["dt"]))
    results, timing = {}, {}
    for name in p["variants"]:
        t0 = time.perf_counter()
        ctrl = _kind_ctrl(p, name)
        try:
            if name == "oracle":
                idx = [i for i, (s, _, _) in enumerate(p["runs"]) if s == "heldout"]
                params = loop.stack([tuned["oracle"][p["runs"][i][1]] for i in idx])
                res, info = evaluate(
                    p, ctrl, params, _subset(p["sc"], idx), out / BATCHES / name, sid, per_run=True
                )
            else:
                idx = list(range(len(p["runs"])))
                res, info = evaluate(p, ctrl, tuned[name], p["sc"], out / BATCHES / name, sid)
        finally:
            # the Ctrl-C line names the ablation's folder and counts variants, not chunks
            execution.progress.note(
                str(out), len(results), len(p["variants"]), "variant batches (and every tuned law)"
            )
        rmse, diverged, e, diag = res
        results[name] = dict(
            idx=idx,
            rmse=np.asarray(rmse),
            diverged=np.asarray(diverged),
            late=np.sqrt(np.mean(np.asarray(e)[:, late:] ** 2, axis=1)),
            diag=jax.tree_util.tree_map(np.asarray, diag),
        )
        timing[name] = {"wall_s": round(time.perf_counter() - t0, 2), "traces": info["traces"]}
        say(
            f"  {name:22s} {timing[name]['wall_s']:7.2f} s"
            f"{' (kept from the resumed study)' if info['traces'] == 0 else ''}"
        )
        if info["traces"] > 1:
            raise RuntimeError(f"{name}: traced {info['traces']} times, expected one compile")
    return results, timing


def _report(f: resume.Folder, summary: dict[str, Any]) -> None:
    print((f.out / "ablation.md").read_text())
    print(f"wrote {f.out}/ in {summary['run']['timings_s']['wall']:.1f} s")


STUDY = resume.folder_study("ablation", SCHEMA, prepare, run_study, add_arguments, _report)


__all__ = [
    "add_arguments",
    "STUDY",
    "run_study",
    "prepare",
    "evaluate",
    "with_sums",
    "VARIANTS",
    "SCHEMA",
]
