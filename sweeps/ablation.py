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
from sweeps import (ablation_report, build, controller_kinds, execution, files, lawtune,
                    plant_kinds, resume, setups)
from sweeps.ablation_setup import (BASELINES, CONDITIONS, LEARN, SEEDED, VARIANTS, prepare,
                                   scenarios)
from sweeps.config import FREE, ConfigError

SCHEMA = {
    "experiment": {**build.EXPERIMENT_SCHEMA, "quick_horizon": 20.0},
    "plant": FREE,
    "gust": build.GUST_SCHEMA,
    "ablation": {"train": list(altitude_references.TRAIN_REFERENCES),
                 "heldout": list(altitude_references.HELDOUT_REFERENCES),
                 "conditions": list(CONDITIONS), "turbulence": "moderate",
                 "window": 10.0, "late_after": 20.0,
                 "variants": []},   # [] = every variant of VARIANTS
    "tune": {"points": 5, "rounds": 3, "shrink": 4.0, "horizon": 50.0, "quick_points": 3,
             "quick_rounds": 2, "starts": 3, "quick_starts": 1,
             "conditions": list(CONDITIONS),
             "pid_range": [1e-3, 30.0], "alpha_range": [1e-3, 30.0], "ff_range": [1e-3, 3.0],
             "gamma_range": [1e-2, 100.0], "nu_range": [1e-4, 1.0], "x_scale": [2.0, 4.0],
             "learner": "gamma"},   # the learner's field the tuning searches: gamma or nu
    # the built controller kinds' sections: the learner (variant "g_full") and the baselines
    **{n: controller_kinds.REGISTRY[n].schema for n in controller_kinds.BUILT},
}
#: what a resumed study keeps: each variant's batch, and every tuned law's values
BATCHES, TUNED = "batches", "tuned.json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plant", choices=plant_kinds.with_config("ablation"), default=None,
                   help="the plant (default: fwmav; with --resume, the study's)")
    p.add_argument("--config", default=None,
                   help="TOML config (default: configs/ablation_PLANT.toml)")
    p.add_argument("--out", default=None, help="output folder (default: runs/ablation_PLANT)")
    p.add_argument("--quick", action="store_true",
                   help="short horizon and a small tuning grid (a smoke run)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    resume.add_argument(p, "ablation")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true")


class Kept:
    """The tuned laws of this study in `OUT/tuned.json`, written as each law finishes: a
    resumed study takes a kept law's values instead of tuning it again."""

    def __init__(self, out: Path, study_id: str, resume: bool):
        self.path, self.study_id = out / TUNED, study_id
        old = {}
        if resume and self.path.exists():
            try:
                old = files.read_json_checked(self.path, TUNED)
            except ConfigError:
                execution.note(f"{TUNED} in {out}: damaged (not a JSON object); tuning every "
                               f"law again")
        laws = old.get("laws") if old.get("study_id") == study_id else None
        self.laws = {k: v for k, v in laws.items() if _intact(v)} if isinstance(laws, dict) else {}
        if self.laws:
            execution.progress.note(str(out), len(self.laws), None, "tuned laws")

    def get(self, name: str) -> dict[str, Any] | None:
        return self.laws.get(name)

    def put(self, name: str, entry: dict[str, Any]) -> None:
        self.laws[name] = entry
        files.atomic_write_json(self.path, {"study_id": self.study_id, "laws": self.laws})
        execution.progress.note(str(self.path.parent), len(self.laws), None, "tuned laws")


def _intact(entry):
    """A kept law's entry has its values, its evaluations and its time."""
    return (isinstance(entry, dict) and isinstance(entry.get("best"), list)
            and isinstance(entry.get("evaluations"), int)
            and isinstance(entry.get("wall_s"), (int, float)))


def _subset(sc, idx):
    return jax.tree_util.tree_map(lambda x: x[np.asarray(idx)], sc)


def _tune_law(p, cost_fn, base, axes, scenarios, name, info, say, kept):
    """One law through `lawtune.tune` (or its values from `kept`); its tuned params, its
    record in `info`."""
    if kept.get(name) is None:
        t0 = time.perf_counter()
        best, cost, n = lawtune.tune(cost_fn, base, axes, scenarios, points=p["points"],
                                     rounds=p["rounds"], shrink=p["shrink"], say=say, name=name,
                                     starts=p["starts"])
        kept.put(name, {"axes": [f"{a.field}[{a.index}]" if a.index is not None else a.field
                                 for a in axes],
                        "best": np.asarray(best).tolist(),
                        "train_cost": np.asarray(cost).tolist(), "evaluations": n,
                        "wall_s": round(time.perf_counter() - t0, 2)})
    info[name] = kept.get(name)
    return lawtune.set_values(base, axes, jnp.asarray(np.asarray(info[name]["best"])))


def tune_all(p: dict[str, Any], say: Callable[..., Any],
             kept: Kept) -> tuple[dict[str, Any], dict[str, Any]]:
    """Tuned params of the chosen variants' laws, on the training runs under the tuning's
    conditions (the oracle: per held-out reference), each law kept in `kept` as it is done. Returns
    ({variant: params}, {variant: record})."""
    plant, pp, dt, steps = p["plant"], p["pp"], p["dt"], p["tune_steps"]
    want, rng, train = set(p["variants"]), p["ranges"], p["train_sc"]
    out, info = {}, {}
    for name in (n for n in BASELINES if n in want):
        ctrl, base = p["baselines"][name]
        axes = [lawtune.Axis(f, None, *rng["pid_range"])
                for f in controller_kinds.REGISTRY[name].gains]
        out[name] = _tune_law(p, lawtune.make_cost(plant, ctrl, pp, steps, dt)(axes), base,
                              axes, train, name, info, say, kept)
    sl_cost = lawtune.make_cost(plant, sliding_law.sliding_controller(), pp, steps, dt)
    axes_a = [lawtune.Axis("alpha", j, *rng["alpha_range"]) for j in range(3)]
    fixed_cost = (sl_cost(axes_a) if want & {"fixed_law", "fixed_ff_fb", "oracle", *SEEDED}
                  else None)
    if want & {"fixed_law", "fixed_ff_fb", *SEEDED}:
        out["fixed_law"] = _tune_law(p, fixed_cost, p["sliding"], axes_a, train, "fixed_law",
                                     info, say, kept)
    if "fixed_ff_fb" in want:   # feedback centred on the fixed law's optimum
        alpha = np.asarray(out["fixed_law"].alpha)            # [n_ch, 3]
        axes = [lawtune.Axis("alpha", j, tuple(alpha[:, j]), rng["alpha_range"][1] / 2)
                for j in range(3)] + [lawtune.Axis("k_ff", j, *rng["ff_range"]) for j in range(2)]
        out["fixed_ff_fb"] = _tune_law(p, sl_cost(axes), p["sliding"], axes, train,
                                       "fixed_ff_fb", info, say, kept)
    for name in ("g_full", "g_paper_laws"):   # the print's laws have no ν: γ alone
        if name in want or (name == "g_full" and want & set(LEARN)):
            field = p["learner_field"] if name == "g_full" else "gamma"
            axes_g = [lawtune.Axis(field, j, *rng[f"{field}_range"]) for j in range(3)]
            ctrl, base = p["variants_g"][name]
            out[name] = _tune_law(p, lawtune.make_cost(plant, ctrl, pp, steps, dt)(axes_g),
                                  base, axes_g, train, name, info, say, kept)
    for name in (n for n in SEEDED if n in want):
        ctrl, base = p["variants_g"][name]
        axes_g = [lawtune.Axis("gamma", j, *rng["gamma_range"]) for j in range(3)]
        out[name] = _tune_law(p, lawtune.make_cost(plant, ctrl, pp, steps, dt)(axes_g),
                              seeded(base, out["fixed_law"].alpha, SEEDED[name]), axes_g,
                              train, name, info, say, kept)
    for name in want & set(LEARN):
        out[name] = out["g_full"]
    if "oracle" in want:
        out["oracle"], info["oracle"] = _tune_oracle(p, fixed_cost, axes_a, kept)
        say(f"  tune oracle: {len(out['oracle'])} held-out references in "
            f"{info['oracle']['wall_s']} s")
    return out, info


def seeded(params: Any, alpha: Any, floor: float = 1.0) -> Any:
    """The learner's params started from a fixed law's gains `alpha` [n_ch, 3] and
    floored at `floor` times them (`alpha_max` raised where that α lies above it)."""
    alpha = jnp.asarray(alpha, params.alpha_init.dtype)
    return params._replace(alpha_init=alpha, alpha_min=floor * alpha,
                           alpha_max=jnp.maximum(params.alpha_max, alpha))


def _tune_oracle(p, fixed_cost, axes, kept):
    """The fixed law tuned on each held-out reference itself (under the tuning's
    conditions): hindsight. Each reference's values are kept in `kept` as "oracle REF"."""
    oracle, n_total, wall = {}, 0, 0.0
    for ref in p["sets"]["heldout"]:
        name = f"oracle {ref}"
        if kept.get(name) is None:
            t0 = time.perf_counter()
            one = scenarios(p["plant"], [("heldout", ref, c) for c in p["tune_conds"]],
                            p["gust"], p["turb"], p["seed"])
            best, _, n = lawtune.tune(fixed_cost, p["sliding"], axes, one, points=p["points"],
                                      rounds=p["rounds"], shrink=p["shrink"],
                                      starts=p["starts"])
            kept.put(name, {"best": np.asarray(best).tolist(), "evaluations": n,
                            "wall_s": time.perf_counter() - t0})
        entry = kept.get(name)
        oracle[ref] = lawtune.set_values(p["sliding"], axes,
                                         jnp.asarray(np.asarray(entry["best"])))
        n_total, wall = n_total + entry["evaluations"], wall + entry["wall_s"]
    return oracle, {"per_reference": {r: np.asarray(v.alpha).tolist() for r, v in oracle.items()},
                    "evaluations": n_total, "wall_s": round(wall, 2)}


def with_sums(ctrl: Controller) -> Controller:
    """`ctrl` whose state also sums u_ARC², u_g², u² (per-window RMS diagnostics)."""
    def init(params):
        return ctrl.init(params), jnp.zeros((3,), jnp.asarray(0.0).dtype)

    def update(state, obs, params):
        inner, acc = state
        inner, u, info = ctrl.update(inner, obs, params)
        acc = acc + jnp.stack([info["u_arc"] ** 2, info["u_g"] ** 2, u ** 2]).astype(acc.dtype)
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
        if G.ndim == active.ndim + 1:   # global [.., R·n, R·n]; local is [.., R, n, n]
            n = G.shape[-1] // active.shape[-1]
            diag = jnp.diagonal(G, axis1=-2, axis2=-1)
            mask = jnp.repeat(active, n, axis=-1)
            out["G_trace"] = jnp.sum(jnp.where(mask, diag, 0.0), axis=-1)
            out["G_min_eig"] = jnp.linalg.eigvalsh(G)[..., 0]
        else:                         # local [.., R, n, n]
            diag = jnp.diagonal(G, axis1=-2, axis2=-1)
            out["G_trace"] = jnp.sum(jnp.where(active[..., None], diag, 0.0), axis=(-2, -1))
            eig = jnp.linalg.eigvalsh(G)[..., 0]
            out["G_min_eig"] = jnp.min(jnp.where(active, eig, jnp.inf), axis=-1)
        for k in ("n_grown", "n_pruned", "n_merged"):
            out[k] = getattr(inner, k)
        out["n_rules"] = jnp.sum(active, axis=-1)
    else:
        out.update(alpha=jnp.full(acc.shape[:-1] + (3,), jnp.nan, acc.dtype),
                   G_trace=nan, G_min_eig=nan)
        for k in ("n_grown", "n_pruned", "n_merged", "n_rules"):
            out[k] = jnp.zeros(acc.shape[:-1], jnp.int32)
    return out


def evaluate(p: dict[str, Any], ctrl: Controller, params: Any, sc: loop.Scenario,
             out_dir: Path | str, study_id: str, per_run: bool = False
             ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]],
                        dict[str, Any]]:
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
    return execution.run_whole_batch(batch, rows, shared=shared, out_dir=str(out_dir),
                                     study_id=study_id, desc=f"ablation.{Path(out_dir).name}")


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
            out[run] = tracking_floor.rmse_floor_windows(r, p["dt"], lo, hi, window_steps=250,
                                                         iters=3000)
    return out


def _kind_ctrl(p, name):
    family = VARIANTS[name][0]
    return {"learner": lambda: p["variants_g"][name][0],
            "baseline": lambda: p["baselines"][name][0],
            "sliding": sliding_law.sliding_controller}[family]()


def run_study(cfg: dict[str, Any], out: Path | str, quick: bool = False, plots: bool = True,
              say: Callable[..., Any] = print, config_file: Path | str = "",
              prepared: dict[str, Any] | None = None, resume: bool = False) -> dict[str, Any]:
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
    say(f"ablation: {p['plant'].name}, {len(p['runs'])} runs x {len(p['variants'])} variants, "
        f"{p['steps']} steps of {p['dt']:g} s")
    tuned, tuning = tune_all(p, say, Kept(out, sid, resume))
    results, timing = _evaluate_all(p, tuned, out, sid, say)
    rows = ablation_report.rows(results, p["runs"], p["window"] * p["dt"], p["late_after"],
                                channels=p["plant"].channels, run_channels=p["run_channels"])
    floors = _floors(p)
    tables = ablation_report.write(out, rows, results, p, p["variants"], floors)
    results_doc = {"plant": p["plant"].name, "quick": bool(quick), "horizon_steps": p["steps"],
                   "dt": p["dt"], "runs": len(p["runs"]),
                   "variants": {k: VARIANTS[k][1] for k in p["variants"]},
                   "tuning": tuning, "tables": tables}
    if plots:
        results_doc["plots"] = ablation_report.plots(out, results, p)
    timings = {**{k: t["wall_s"] for k, t in timing.items()},
               "wall": round(time.perf_counter() - t_start, 2)}
    summary = execution.summary("ablation", cfg, results_doc, timings,
                                {k: t["traces"] for k, t in timing.items()}, study_id=sid,
                                config_file=str(config_file), resumed=bool(resume))
    execution.atomic_write_json(out / "summary.json", summary)
    return summary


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
                res, info = evaluate(p, ctrl, params, _subset(p["sc"], idx),
                                     out / BATCHES / name, sid, per_run=True)
            else:
                idx = list(range(len(p["runs"])))
                res, info = evaluate(p, ctrl, tuned[name], p["sc"], out / BATCHES / name, sid)
        finally:
            # the Ctrl-C line names the ablation's folder and counts variants, not chunks
            execution.progress.note(str(out), len(results), len(p["variants"]),
                                    "variant batches (and every tuned law)")
        rmse, diverged, e, diag = res
        results[name] = dict(idx=idx, rmse=np.asarray(rmse), diverged=np.asarray(diverged),
                             late=np.sqrt(np.mean(np.asarray(e)[:, late:] ** 2, axis=1)),
                             diag=jax.tree_util.tree_map(np.asarray, diag))
        timing[name] = {"wall_s": round(time.perf_counter() - t0, 2), "traces": info["traces"]}
        say(f"  {name:22s} {timing[name]['wall_s']:7.2f} s"
            f"{' (kept from the resumed study)' if info['traces'] == 0 else ''}")
        if info["traces"] > 1:
            raise RuntimeError(f"{name}: traced {info['traces']} times, expected one compile")
    return results, timing


def _report(f: resume.Folder, summary: dict[str, Any]) -> None:
    print((f.out / "ablation.md").read_text())
    print(f"wrote {f.out}/ in {summary['run']['timings_s']['wall']:.1f} s")


STUDY = resume.folder_study("ablation", SCHEMA, prepare, run_study, add_arguments, _report)


__all__ = ["add_arguments", "STUDY", "run_study", "prepare", "tune_all", "evaluate", "with_sums",
           "seeded", "VARIANTS", "SCHEMA"]
