"""Tuning for `python -m sweeps grad`: optax steps on the scaled parameters, projected
into each field's bounds, with an optional backtracking line search, resumable step by
step; the tuned values as a config fragment.
"""

import math
import os
import time
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from sweeps import controller_kinds, execution, studies

if TYPE_CHECKING:  # sweeps.grad imports this module
    from sweeps.grad_eval import Evaluator

ARMIJO_C = 1e-4  # sufficient decrease: c(θ') <= c(θ) + ARMIJO_C · ∇c·(θ' - θ)


def project(
    setup: studies.Setup, ents: list[studies.ParamPath], theta: np.ndarray, where: str
) -> np.ndarray:
    """Clip θ into each field's box (open ends nudged inside), α_init into
    [alpha_min, alpha_max]; then check the point with the components' validators."""
    out = theta.copy()
    for j, e in enumerate(ents):
        kind = controller_kinds.REGISTRY.get(e.section)
        if kind is not None and e.field in kind.coupled_bounds:
            lo_f, hi_f = kind.coupled_bounds[e.field]
            lo_v = np.asarray(getattr(setup.ctrl_params, lo_f))[..., e.index].max()
            hi_v = np.asarray(getattr(setup.ctrl_params, hi_f))[..., e.index].min()
            out[j] = np.clip(out[j], lo_v, hi_v)
            continue
        b = None if kind is None else kind.bounds.get(e.field)
        if b is None:
            continue
        lo, hi, lo_open, hi_open = b
        tiny = 1e-9
        lo_v = lo + tiny * max(1.0, abs(lo)) if lo_open else lo
        hi_v = hi - tiny * max(1.0, abs(hi)) if hi_open and math.isfinite(hi) else hi
        out[j] = np.clip(out[j], lo_v, hi_v)
    studies.validate_point(setup, as_point(ents, out), where)
    return out


def as_point(ents: list[studies.ParamPath], theta: np.ndarray) -> dict[studies.ParamPath, float]:
    """{ParamPath: value} for validation; entries of one vector field stay separate paths."""
    return {e: float(v) for e, v in zip(ents, theta)}


def _backtrack(setup, ents, theta0, scales, ev, theta, loss, g_phi, update, n_max, where):
    """(θ', c(θ')) of the first of φ + s·update, s = 1, 1/2, ... (n_max halvings),
    projected, whose cost shows a sufficient decrease; (θ, c(θ)) if none does."""
    phi = (theta - theta0) / scales
    s = 1.0
    for _ in range(n_max + 1):
        cand = project(setup, ents, theta0 + (phi + s * update) * scales, where)
        slope = float(np.dot(g_phi, (cand - theta) / scales))
        if slope < 0:
            c, _ = ev.forward(cand)
            if c <= loss + ARMIJO_C * slope:
                return cand, c
        s = s / 2
    return theta, loss


def _fresh(opt, theta0):
    """(step, φ, optimiser state, losses, iterates) of a tuning that has not started."""
    phi = jnp.zeros_like(jnp.asarray(theta0))
    return 0, phi, opt.init(phi), [], [theta0.copy()]


def _restore(path, opt, theta0, K):
    """The saved tuning state at `path`, or a fresh one (with a note) if it is damaged."""
    fresh = _fresh(opt, theta0)
    if not os.path.exists(path):
        return fresh
    leaves, treedef = jax.tree_util.tree_flatten(fresh[2])
    try:
        z = execution.load_npz(path)
        step = int(z["step"])
        phi = jnp.asarray(z["phi"])
        state = jax.tree_util.tree_unflatten(
            treedef, [jnp.asarray(z[f"leaf{i}"]) for i in range(len(leaves))]
        )
        losses, thetas = list(z["losses"]), [t for t in z["thetas"]]
        if phi.shape != np.shape(theta0) or not 0 <= step <= K or len(thetas) != step + 1:
            raise ValueError("tuning state of another shape")
    except Exception:  # noqa: BLE001 - BadZipFile, a missing leaf, a wrong shape
        execution.note(f"{path}: damaged (unreadable); the tuning starts again")
        return fresh
    return step, phi, state, losses, thetas


def _save(path, step, phi, state, losses, thetas):
    """Write the tuning state after a step (atomic; the writer process only)."""
    if execution.is_writer():
        leaves = jax.tree_util.tree_leaves(state)
        execution.atomic_savez(
            path,
            {
                "step": np.asarray(step),
                "phi": np.asarray(phi),
                "losses": np.asarray(losses),
                "thetas": np.asarray(thetas),
                **{f"leaf{i}": np.asarray(x) for i, x in enumerate(leaves)},
            },
        )


def _step(setup, ents, theta0, scales, sc, ev, opt, phi, state, step, n_max):
    """Tuning step `step` + 1 from φ: (θ', c(θ') or None, c(θ), optimiser state). With
    `n_max` (not None) the optimiser's update is a direction `_backtrack` searches along,
    which also gives c(θ'); without, θ' is φ + update, projected (c(θ') not computed)."""
    import optax

    theta = theta0 + np.asarray(phi) * scales
    loss, g = ev.value_and_grad(theta)
    g_phi = jnp.asarray(g) * sc
    updates, state = opt.update(g_phi, state, phi)
    where = f"grad tuning step {step + 1}"
    if n_max is not None:
        theta_new, c_new = _backtrack(
            setup,
            ents,
            theta0,
            scales,
            ev,
            theta,
            loss,
            np.asarray(g_phi),
            np.asarray(updates),
            n_max,
            where,
        )
    else:
        phi_new = optax.apply_updates(phi, updates)
        theta_new = project(setup, ents, theta0 + np.asarray(phi_new) * scales, where)
        c_new = None
    return theta_new, c_new, loss, state


def tune(
    study: studies.Opened,
    setup: studies.Setup,
    ents: list[studies.ParamPath],
    theta0: np.ndarray,
    scales: np.ndarray,
    ev: "Evaluator",
    quiet: bool,
    step_delay: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, float]:
    """K optimiser steps on φ = (θ - θ0) / scale, projected after each step, the state
    saved after every step (atomic), so an interrupted tuning resumes where it stopped.

    With `line_search = "backtracking"` the optimiser's update is a direction: the step
    along it is halved until the (forward) cost decreases, so the loss curve never
    rises. Every step starts from the full update: where the cost jumps (rule
    decisions), a step that failed says little about the next one, and a scale carried
    over shrinks until the tuning stalls (docs/studies.md, "Tuning").
    """
    import optax
    from tqdm import tqdm

    gcfg = study.cfg["grad"]
    K = gcfg["tune_steps"]
    search = gcfg.get("line_search", "none") == "backtracking"
    n_max = gcfg.get("max_backtracks", 0)
    opt = getattr(optax, gcfg["optimizer"])(gcfg["learning_rate"])
    path = os.path.join(study.out_dir, "tune_state.npz")
    step, phi, state, losses, thetas = _restore(path, opt, theta0, K)
    pending = None
    execution.progress.note(study.out_dir, step, K, "tuning steps")
    bar = tqdm(
        total=K, initial=step, desc="tune", unit="step", disable=quiet or not execution.is_writer()
    )
    sc = jnp.asarray(scales)
    t0 = time.perf_counter()
    while step < K:
        theta_new, pending, loss, state = _step(
            setup, ents, theta0, scales, sc, ev, opt, phi, state, step, n_max if search else None
        )
        phi = jnp.asarray((theta_new - theta0) / scales)
        losses.append(loss)
        thetas.append(theta_new)
        step += 1
        _save(path, step, phi, state, losses, thetas)
        execution.progress.note(study.out_dir, step, K, "tuning steps")
        bar.set_postfix(loss=f"{losses[-1]:.5g}")
        bar.update(1)
        if step_delay:
            time.sleep(step_delay)
    bar.close()
    final_loss = pending if pending is not None else ev.forward(thetas[-1])[0]
    losses_all = list(losses) + [final_loss]
    return np.asarray(thetas), np.asarray(losses_all), time.perf_counter() - t0


def fragment(
    setup: studies.Setup, ents: list[studies.ParamPath], theta: np.ndarray, header: list[str]
) -> str:
    """A TOML fragment with the tuned values (full vectors for vector fields)."""
    sections = {**{n: f"{n}.params" for n in controller_kinds.BUILT}, "plant": "plant"}
    fields = {}
    for e, v in zip(ents, theta):
        if e.section not in sections:
            continue
        key = (sections[e.section], e.field)
        if key not in fields:
            base = np.asarray(getattr(studies.params_of(setup, e.section), e.field))
            if e.section in controller_kinds.BUILT:
                base = base[0]
            fields[key] = np.array(base, dtype=float)
        if e.index is None:
            fields[key][...] = v
        else:
            fields[key][e.index] = v
    lines = [f"# {line}" for line in header] + [""]
    for sec in dict.fromkeys(k[0] for k in fields):
        lines.append(f"[{sec}]")
        for (s, f), arr in fields.items():
            if s != sec:
                continue
            val = f"[{', '.join(repr(float(x)) for x in arr)}]" if arr.ndim else repr(float(arr))
            lines.append(f"{f} = {val}")
        lines.append("")
    return "\n".join(lines)
