"""`python -m sweeps grad`: gradients of a tracking cost through the whole closed loop.

The cost (∫e² dt, RMSE, or ∫e² dt + w ∫u² dt; `grad.cost`) is averaged over the
study's runs (references x wind keys) and differentiated with respect to the float
parameters named by dotted paths (`g.alpha_init`, `g.gamma`, `g.nu`, any other), in
forward mode for a few parameters and reverse mode for more (`grad.mode`,
gcjax.autodiff). Memory under reverse mode: the loop is built with `checkpoint=True`
and blocks of `≈ sqrt(T)` steps, so it stores one carry per block and recomputes each
block's steps (a nested `lax.scan` under `jax.checkpoint`), memory growing like
sqrt(T) instead of T. A central finite-difference check (float64) is printed beside
the gradient; optionally the parameters are tuned with an optax optimiser for K steps
(resumable step by step), the loss curve plotted and the tuned values written as a
config fragment. Where discrete rule decisions make the cost non-smooth, see
docs/studies.md ("Gradients where the rule structure changes").
"""

import argparse
import math
import os
import time
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from gcjax import autodiff
from sweeps import controller_kinds, execution, grad_check, grad_tune, studies
from sweeps.config import ConfigError, check_choice
from sweeps.grad_eval import Evaluator, make_batch_eval
from sweeps.study import chunked

GRAD_SCHEMA = {
    "controller": "g",  # a kind in controller_kinds.BUILT
    "params": ["g.alpha_init", "g.gamma", "g.nu"],  # dotted paths (a vector = every entry)
    "cost": "ise",  # ise (∫e² dt) | rmse | weighted (+ effort_weight ∫u² dt)
    "effort_weight": 0.0,
    "references": ["sine1"],
    "seeds": 1,  # wind keys
    "mode": "auto",  # forward | reverse | auto (forward up to 4 parameters)
    "checkpoint": True,  # rematerialise blocks under reverse mode
    "block": 0,  # steps per block (= record stride); 0: ≈ sqrt(horizon)
    "fd": True,  # central finite-difference check
    "fd_rel_step": 0.0,  # h_j = fd_rel_step · max(|θ_j|, fd_floor); 0: eps^(1/3)
    "fd_floor": 1e-2,
    "fd_tol": 1e-4,  # relative error accepted by the check
    "timing": True,  # time one forward and one gradient evaluation
    "tune_steps": 0,  # K optimiser steps (0: gradient and check only)
    "optimizer": "adam",  # adam | sgd | adamw | rmsprop
    "learning_rate": 1e-2,  # in units of each parameter's scale (see docs/studies.md)
    "line_search": "backtracking",  # backtracking: accept a step only if the cost drops | none
    "max_backtracks": 4,  # halvings of the optimiser's step tried per tuning step
}
SCHEMA = studies.base_schema(("grad", GRAD_SCHEMA))
SCHEMA["execution"] = {**studies.EXECUTION_SCHEMA, "x64": True}
COSTS = ("ise", "rmse", "weighted")
OPTIMIZERS = ("adam", "sgd", "adamw", "rmsprop")
LINE_SEARCHES = ("backtracking", "none")


def block_size(steps: int, block: int) -> tuple[int, int]:
    """(steps, block): `block` steps per checkpointed block, a divisor of `steps`.

    block 0 picks the divisor d of `steps` that minimises d + steps/d (the stored
    carries plus one block's steps): sqrt(steps) where it divides.
    """
    if block:
        m = block
        if isinstance(m, bool) or not isinstance(m, int) or m < 1 or m > steps or steps % m:
            raise ConfigError(
                f"config key grad.block = {block!r}: must be 0 (pick one) or a "
                f"divisor of the horizon's {steps} steps"
            )
        return steps, m
    divisors = [d for d in range(1, steps + 1) if steps % d == 0]
    m = min(divisors, key=lambda d: (d + steps // d, d))
    return steps, m


def plan(
    cfg: dict[str, Any],
) -> tuple[studies.Setup, list[studies.ParamPath], np.ndarray, np.ndarray]:
    """(setup, entries [scalar ParamPaths], theta0 [P], scales [P]) of the grad section."""
    gcfg = cfg["grad"]
    for key, allowed in (
        ("cost", COSTS),
        ("optimizer", OPTIMIZERS),
        ("line_search", LINE_SEARCHES),
        ("mode", autodiff.MODES),
    ):
        check_choice(f"grad.{key}", gcfg[key], allowed)
    for key in ("fd_floor", "fd_tol", "learning_rate"):
        if not gcfg[key] > 0:
            raise ConfigError(f"config key grad.{key} = {gcfg[key]!r}: must be > 0")
    if gcfg["fd_rel_step"] < 0:
        raise ConfigError(f"config key grad.fd_rel_step = {gcfg['fd_rel_step']!r}: must be >= 0")
    if gcfg["effort_weight"] < 0:
        raise ConfigError(
            f"config key grad.effort_weight = {gcfg['effort_weight']!r}: must be >= 0"
        )
    for key in ("seeds", "tune_steps", "block", "max_backtracks"):
        v = gcfg[key]
        lo = 1 if key == "seeds" else 0
        if not isinstance(v, int) or v < lo:
            raise ConfigError(f"config key grad.{key} = {v!r}: must be an integer >= {lo}")
    controller_kinds.built(gcfg["controller"], "grad.controller")
    paths = gcfg["params"]
    if not isinstance(paths, list) or not paths:
        raise ConfigError("config key grad.params: must be a non-empty list of dotted paths")
    setup0 = studies.build_setup(cfg, kind=gcfg["controller"], record_every=1)
    steps, m = block_size(setup0.horizon_steps, gcfg["block"])
    setup = setup0._replace(horizon_steps=steps, record_every=m)
    ents = []
    for i, text in enumerate(paths):
        p = studies.parse_path(text, f"grad.params[{i}]")
        studies.check_path(setup, p, f"grad.params[{i}]")
        for e in studies.entries(setup, p):
            if e in ents:
                raise ConfigError(f"config key grad.params[{i}] = {text!r}: names {e.text} twice")
            ents.append(e)
    theta0 = np.asarray([studies.base_value(setup, e) for e in ents])
    scales = np.maximum(np.abs(theta0), gcfg["fd_floor"])
    return setup, ents, theta0, scales


def _runs(cfg, setup, gcfg):
    refs = studies.check_references(gcfg["references"], "grad.references")
    S = gcfg["seeds"]
    ref_params = [studies.reference_params(setup, r, f"grad.references ({r})") for r in refs]
    keys = studies.keys(cfg["experiment"]["seed"], S)
    i_ref, i_seed = np.unravel_index(np.arange(len(refs) * S), (len(refs), S))
    return refs, {"ref": studies.stack_host([ref_params[i] for i in i_ref]), "key": keys[i_seed]}


def _best_time(fn, repeats=3):
    """(result, fastest of `repeats` timed calls after one warm-up call)."""
    out = fn()
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return out, best


def prepare(cfg: dict[str, Any]) -> dict[str, Any]:
    """The study's entries, base point, runs and wind, checked on the host (no compile)."""
    setup, ents, theta0, scales = plan(cfg)
    studies.validate_point(setup, grad_tune.as_point(ents, theta0), "grad.params (base values)")
    refs, runs = _runs(cfg, setup, cfg["grad"])
    return {
        "setup": setup,
        "ents": ents,
        "theta0": theta0,
        "scales": scales,
        "refs": refs,
        "runs": runs,
        "wind_params": studies.scenario_wind(cfg),
    }


def _gradient_rows(ev, ents, theta0, scales, g, gcfg, dtype, quiet):
    """One row per entry (path, value, gradient; with `grad.fd` its central differences
    and status), the FD base cost and the FD time (None without the check)."""
    if not gcfg["fd"]:
        return (
            [
                {"path": e.text, "value": float(theta0[j]), "grad": float(g[j])}
                for j, e in enumerate(ents)
            ],
            None,
            None,
        )
    g_scale = float(np.max(np.abs(g))) if g.size else 0.0
    t_fd = time.perf_counter()
    h = grad_check.fd_steps(theta0, scales, gcfg["fd_rel_step"])
    fds, base_cost = grad_check.fd_check(ev, theta0.astype(dtype), h, quiet)
    rows = []
    for j, e in enumerate(ents):
        rel, status = grad_check.classify(
            g[j], fds[j]["fd"], fds[j]["fd_half"], fds[j]["structure_same"], gcfg["fd_tol"], g_scale
        )
        rows.append(
            {
                "path": e.text,
                "value": float(theta0[j]),
                "grad": float(g[j]),
                **fds[j],
                "rel_err": float(rel),
                "status": status,
            }
        )
    return rows, base_cost, time.perf_counter() - t_fd


def _tuned(gcfg, ents, thetas, losses, t_tune):
    """The tuning's summary entry; the reported point is the best iterate (the cost is
    rough where rule decisions move; under the backtracking line search, whose losses
    never rise, the last one)."""
    best = int(np.argmin(losses))
    return {
        "steps": int(gcfg["tune_steps"]),
        "optimizer": gcfg["optimizer"],
        "learning_rate": gcfg["learning_rate"],
        "line_search": gcfg["line_search"],
        "losses": losses.tolist(),
        "best_step": best,
        "best_loss": float(losses[best]),
        "theta": {e.text: float(v) for e, v in zip(ents, thetas[best])},
        "theta_last": {e.text: float(v) for e, v in zip(ents, thetas[-1])},
        "tune_s": t_tune,
    }


def _write_tables(study, setup, ents, rows, tuned, thetas):
    """gradient.csv; with a tuning, loss.csv, tuned.toml and the loss plot."""
    out, gcfg = study.out_dir, study.cfg["grad"]
    cols = {k: np.asarray([r.get(k, "") for r in rows], object) for k in rows[0]}
    studies.write_csv(os.path.join(out, "gradient.csv"), cols)
    if tuned is None:
        return
    studies.write_csv(
        os.path.join(out, "loss.csv"),
        {
            "step": np.arange(len(tuned["losses"])),
            "loss": np.asarray(tuned["losses"]),
            **{e.text: thetas[:, j] for j, e in enumerate(ents)},
        },
    )
    best = tuned["best_step"]
    header = [
        f"tuned by `python -m sweeps grad` ({tuned['steps']} {tuned['optimizer']} "
        f"steps, learning rate {tuned['learning_rate']}, line search "
        f"{tuned['line_search']}, cost {gcfg['cost']})",
        f"the best iterate (step {best}): loss {tuned['losses'][0]:.6g} -> "
        f"{tuned['best_loss']:.6g} (last step {tuned['losses'][-1]:.6g})",
        "paste into a config (values apply to every channel)",
    ]
    execution.atomic_write_text(
        os.path.join(out, "tuned.toml"), grad_tune.fragment(setup, ents, thetas[best], header)
    )
    if studies.plots_enabled(study):
        plot_loss(out, tuned["losses"], gcfg["cost"])


def _evaluator(study, pl):
    """The compiled gradient (and, where a check, timing or tuning needs it, forward)."""
    cfg, gcfg, setup = study.cfg, study.cfg["grad"], pl["setup"]
    dtype = np.asarray(jnp.asarray(0.0)).dtype
    shared = (setup.plant_params, setup.ctrl_params, np.zeros((len(setup.channels),), dtype))
    mode = autodiff.pick(gcfg["mode"], len(pl["ents"]))
    sim = studies.simulator(setup, checkpoint=gcfg["checkpoint"] and mode == "reverse")
    batch_eval = make_batch_eval(
        setup, pl["ents"], sim, gcfg["cost"], gcfg["effort_weight"], pl["wind_params"]
    )
    need_fwd = gcfg["fd"] or gcfg["timing"] or gcfg["tune_steps"] > 0
    return Evaluator(
        batch_eval,
        pl["runs"],
        shared,
        cfg["execution"]["chunk_size"],
        dtype,
        len(pl["ents"]),
        forward=need_fwd,
        mode=mode,
    ), dtype


def _timed_gradient(ev, theta0, timing):
    """(cost, gradient, forward cost, forward time, gradient time) at θ0; without `timing`
    one gradient call, timed, and no forward."""
    value_f = t_forward = None
    if timing:  # best of 3 after a warm-up: other jobs share the machine
        value_f, t_forward = _best_time(lambda: ev.forward(theta0)[0])
        (value, g), t_grad = _best_time(lambda: ev.value_and_grad(theta0))
    else:
        tg = time.perf_counter()
        value, g = ev.value_and_grad(theta0)
        t_grad = time.perf_counter() - tg
    return value, g, value_f, t_forward, t_grad


def run_study(
    study: studies.Opened, quiet: bool = False, chunk_delay: float = 0.0
) -> dict[str, Any] | None:
    t0 = time.perf_counter()
    gcfg = study.cfg["grad"]
    pl = study.plan if study.plan is not None else prepare(study.cfg)
    setup, ents, theta0, scales = pl["setup"], pl["ents"], pl["theta0"], pl["scales"]
    ev, dtype = _evaluator(study, pl)
    mem = ev.vg.memory_analysis()
    mem_fwd = ev.fwd.memory_analysis() if ev.fwd is not None else None
    value, g, value_f, t_forward, t_grad = _timed_gradient(ev, theta0, gcfg["timing"])
    rows, base_cost, t_fd = _gradient_rows(ev, ents, theta0, scales, g, gcfg, dtype, quiet)
    tuned = thetas = None
    if gcfg["tune_steps"] > 0:
        thetas, losses, t_tune = grad_tune.tune(
            study, setup, ents, theta0, scales, ev, quiet, step_delay=chunk_delay
        )
        tuned = _tuned(gcfg, ents, thetas, losses, t_tune)
    if not execution.is_writer():
        return None
    _write_tables(study, setup, ents, rows, tuned, thetas)
    results = {
        "cost": gcfg["cost"],
        "value": value,
        "value_forward": value_f,
        "value_fd_base": base_cost,
        "gradient": rows,
        "horizon_steps": setup.horizon_steps,
        "block": setup.record_every,
        "checkpoint": gcfg["checkpoint"],
        "mode": ev.mode,
        "references": pl["refs"],
        "seeds": gcfg["seeds"],
        "memory_bytes": {
            "grad_temp": int(mem.temp_size_in_bytes),
            "grad_argument": int(mem.argument_size_in_bytes),
            "forward_temp": int(mem_fwd.temp_size_in_bytes) if mem_fwd else None,
        },
        "grad_over_forward": t_grad / t_forward if t_forward else None,
        "tuned": tuned,
        "fd_all_ok": (all(r["status"] == "ok" for r in rows) if gcfg["fd"] else None),
    }
    timings = {
        "compile_grad": ev.t_compile_grad,
        "compile_forward": ev.t_compile_fwd,
        "forward": t_forward,
        "grad": t_grad,
        "fd": t_fd,
        "wall": time.perf_counter() - t0,
    }
    studies.write_summary(
        study, "grad", results, timings, {"grad": ev.vg_count.count, "forward": ev.fwd_count.count}
    )
    results["timings"] = timings
    return results


def plot_loss(out_dir: Path | str, losses: list[float], cost: str) -> None:
    plt = studies.pyplot()
    os.makedirs(os.path.join(out_dir, "plots"), exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(np.arange(len(losses)), losses, marker="o", ms=3)
    ax.set_xlabel("optimiser step")
    ax.set_ylabel(f"cost ({cost})")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "plots", "loss.png"), dpi=120)
    plt.close(fig)


def format_table(rows: list[dict[str, Any]]) -> str:
    """The gradient beside its finite difference, one line per entry."""
    lines = [
        f"{'parameter':18s} {'value':>12s} {'gradient':>14s} {'central FD':>14s} "
        f"{'rel. err':>9s}  status"
    ]
    for r in rows:
        fd, rel = r.get("fd"), r.get("rel_err")
        fd_s = f"{fd:14.7g}" if fd is not None else " " * 14
        rel_s = f"{rel:9.2e}" if rel is not None else " " * 9
        lines.append(
            f"{r['path']:18s} {r['value']:12.6g} {r['grad']:14.7g} {fd_s} {rel_s}  "
            f"{r.get('status', '')}"
        )
    return "\n".join(lines)


def _report(study: studies.Opened, results: dict[str, Any], args: argparse.Namespace) -> None:
    print(
        f"grad: cost {results['cost']} = {results['value']:.8g} over "
        f"{results['horizon_steps']} steps (blocks of {results['block']}, "
        f"{results['mode']} mode) -> {study.out_dir}"
    )
    print(format_table(results["gradient"]))
    ratio = results["grad_over_forward"]
    print(
        f"gradient / forward time: {'-' if ratio is None else f'{ratio:.2f}'}; "
        f"gradient temp memory {results['memory_bytes']['grad_temp'] / 2**20:.3f} MiB"
    )
    if results["tuned"]:
        t = results["tuned"]
        print(
            f"tuned {t['steps']} steps: loss {t['losses'][0]:.6g} -> best "
            f"{t['best_loss']:.6g} at step {t['best_step']}, last {t['losses'][-1]:.6g} "
            f"(tuned.toml: the best)"
        )


STUDY = chunked("grad", SCHEMA, prepare, run_study, _report, segments=False)
