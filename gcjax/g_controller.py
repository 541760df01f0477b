"""The G-controller as an optax-style (init, update) pair over padded, masked state.

`g_controller(spec)` fixes the static structure; `update` runs one step in the
normative order of docs/controller.md ("One step, in order"), branch-free, so it
jits, vmaps over state and params, and differentiates.
"""

import jax
import jax.numpy as jnp

from gcjax._adapt import (
    alpha_step,
    consequents,
    error_trend,
    forget_omega,
    g_times,
    leak_G,
    regressor,
)
from gcjax._params import GParams
from gcjax._rules import features, infer, log_volumes, repair, repair_G
from gcjax._spec import GSpec
from gcjax._state import GState, init_state, reset_G_slots
from gcjax._structure import merge, prune, vigilance
from gcjax._types import Controller, Obs


def g_controller(spec: GSpec) -> Controller:
    """Build the controller for `spec`: `init(params)`, `update(state, obs, params)`."""
    if not isinstance(spec, GSpec):
        raise ValueError(f"spec = {spec!r}: must be a GSpec")

    def init(params: GParams) -> GState:
        return init_state(spec, params)

    def update(state: GState, obs: Obs, params: GParams):
        """One step; a non-finite observation is held (see `_hold`)."""
        dtype = state.center.dtype
        read = tuple(
            jnp.zeros((), dtype) if x is None else jnp.asarray(x, dtype)
            for x in (obs.e, obs.edot, obs.y, obs.r, obs.rdot, obs.rddot)
        )
        ok = jnp.all(jnp.isfinite(jnp.stack(read)))
        clean = tuple(jnp.where(ok, x, 0.0) for x in read)
        new, u, info = _step(spec, state, clean, jnp.asarray(obs.saturated, bool), params)
        return _hold(state, new, u, info, ok)

    return Controller(init, update)


def _step(spec: GSpec, state: GState, signals, sat, params: GParams):
    """One step on finite signals (e, ė, y, r, ṙ, r̈): learn (0-7), then evolve (8-11)."""
    state, u, u_arc, u_g, n_rep, ev = _learn(spec, state, signals, sat, params)
    state, s8, freed, merged = _evolve(spec, state, ev, params)
    i32 = jnp.int32
    state = state._replace(
        n_grown=state.n_grown + s8.grew.astype(i32),
        n_pruned=state.n_pruned + jnp.sum(freed, dtype=i32),
        n_merged=state.n_merged + merged.astype(i32),
        n_overflow=state.n_overflow + s8.overflow.astype(i32),
        n_repairs=state.n_repairs + n_rep,
        step=state.step + 1,
        u_last=u,
    )
    info = dict(
        u_arc=u_arc,
        u_g=u_g,
        n_rules=jnp.sum(state.active, dtype=i32),
        case=s8.case,
        grew=s8.grew,
        pruned=jnp.any(freed),
        merged=merged,
        rising=ev[-1],
    )
    return state, u, info


def _learn(spec: GSpec, state: GState, signals, sat, params: GParams):
    """Steps 0-7: repair, integrate, infer, the output, consequents, α, error trend.
    Returns (state, u, u_ARC, u_g, repairs, (z, m, log volumes, L, rising)) for `_evolve`."""
    e, edot, y, r, rdot, rddot = signals
    dt = params.dt

    state, L, n_rep = repair(spec, state, params)  # 0 (G below)
    int_e = jnp.where(sat, state.int_e, state.int_e + dt * e)  # 1
    z, x = features(spec, (e, edot, int_e, y, r, rdot, rddot), params)  # 2
    m, _, lam, xe, u_g = infer(spec, state, z, x, params)  # 3
    logv = log_volumes(L)
    alpha = state.alpha  # 4
    u_arc = jnp.clip(
        alpha[0] * e + alpha[1] * edot + alpha[2] * int_e, -params.u_arc_max, params.u_arc_max
    )
    u = u_arc - u_g
    psi = regressor(spec, lam, xe)  # 5
    G_in, Gpsi, bad_G = repair_G(spec, state.G, g_times(spec, state.G, psi), psi, params)
    n_rep = n_rep + bad_G.astype(jnp.int32)
    G, omega = G_in, state.omega
    if "consequents" in spec.learn:
        G_l, omega_l = consequents(spec, G_in, Gpsi, state.omega, psi, u_arc, dt)
        if spec.g_law == "leak":
            G_l = leak_G(spec, G_l, params)
        omega_l = forget_omega(state.active, lam, omega_l, params)
        G = jnp.where(sat, G_in, G_l)
        # saturated: ω frozen (anti-windup), or decaying so a learned u_g that holds
        # the actuator at its limit cannot lock the loop there
        omega = jnp.where(sat, state.omega * (1.0 - params.omega_sat_leak * dt), omega_l)
    x_arc = jnp.stack([e, edot, int_e])  # 6
    if "alpha" in spec.learn:
        alpha = jnp.where(sat, alpha, alpha_step(spec, alpha, u_arc, x_arc, params))
    err_n, err_mean, err_m2, level, rising = error_trend(  # 7
        state.err_n, state.err_mean, state.err_m2, state.err_prev, u_arc
    )
    state = state._replace(
        G=G,
        omega=omega,
        alpha=alpha,
        int_e=int_e,
        err_n=err_n,
        err_mean=err_mean,
        err_m2=err_m2,
        err_prev=level,
    )
    return state, u, u_arc, u_g, n_rep, (z, m, logv, L, rising)


def _evolve(spec: GSpec, state: GState, ev, params: GParams):
    """Steps 8-11: grow or update a rule, prune, merge; G's rows of created and freed
    slots made canonical. Returns (state, step-8 result, freed slots, merged)."""
    z, m, logv, L, rising = ev
    before = state
    state, s8 = vigilance(spec, state, z, m, logv, L, rising, params)  # 8 (and 11)
    freed = gone = jnp.zeros((spec.capacity,), bool)
    merged = jnp.asarray(False)
    evolve = "structure" in spec.learn
    if spec.prune and evolve:  # 9
        state, freed = prune(spec, state, s8, params)
    if spec.merge and evolve:  # 10
        state, merged, gone = merge(spec, state, s8, params)
    if not evolve:  # only the first rule is created; the rules then stay as they are
        first = ~jnp.any(before.active)
        state = jax.tree_util.tree_map(lambda a, b: jnp.where(first, a, b), state, before)
        s8 = s8._replace(
            case=jnp.where(first, s8.case, -2),
            grew=s8.grew & first,
            new=s8.new & first,
            overflow=s8.overflow & first,
        )
    # G rows/columns of created and freed slots become canonical in one pass.
    G = reset_G_slots(spec, state.G, s8.new | freed | gone, params.g0)
    return state._replace(G=G), s8, freed, merged


def _hold(old: GState, new: GState, u, info, ok):
    """A step whose observation had a non-finite field is a hold: no integration,
    learning or structure change (the old state, bit for bit), the last output again,
    `n_bad_obs` + 1. The next finite sample continues as if the bad one never came."""
    keep = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, b, a), old, new)
    keep = keep._replace(n_bad_obs=old.n_bad_obs + (~ok).astype(jnp.int32))
    u = jnp.where(ok, u, old.u_last)
    held = dict(
        u_arc=jnp.zeros_like(info["u_arc"]),
        u_g=-old.u_last,
        grew=jnp.asarray(False),
        pruned=jnp.asarray(False),
        merged=jnp.asarray(False),
        rising=jnp.asarray(False),
        n_rules=jnp.sum(old.active, dtype=jnp.int32),
        case=jnp.asarray(-1, jnp.int32),
    )
    info = {k: jnp.where(ok, v, held[k]) for k, v in info.items()}
    return keep, u, info
