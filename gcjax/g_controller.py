"""The G-controller as an optax-style (init, update) pair over padded, masked state.

`g_controller(spec)` fixes the static structure; `update` runs one step in the
normative order of docs/controller.md ("One step, in order"), branch-free, so it
jits, vmaps over state and params, and differentiates.
"""
import jax.numpy as jnp

from gcjax._adapt import alpha_step, consequents, error_trend, g_times, regressor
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
        dtype = state.center.dtype
        e, edot, y, r = (jnp.asarray(x, dtype) for x in (obs.e, obs.edot, obs.y, obs.r))
        sat = jnp.asarray(obs.saturated, bool)
        dt = params.dt

        state, L, n_rep = repair(spec, state, params)                       # 0 (G below)
        int_e = jnp.where(sat, state.int_e, state.int_e + dt * e)            # 1
        z = features(spec, e, edot, int_e, y, r, params)                     # 2
        m, _, lam, xe, u_g = infer(spec, state, z, params)                   # 3
        logv = log_volumes(L)
        alpha = state.alpha                                                  # 4
        u_arc = jnp.clip(alpha[0] * e + alpha[1] * edot + alpha[2] * int_e,
                         -params.u_arc_max, params.u_arc_max)
        u = u_arc - u_g
        psi = regressor(spec, lam, xe)                                       # 5
        G_in, Gpsi, bad_G = repair_G(spec, state.G, g_times(spec, state.G, psi), psi, params)
        n_rep = n_rep + bad_G.astype(jnp.int32)
        G_l, omega_l = consequents(spec, G_in, Gpsi, state.omega, psi, u_arc, dt)
        G = jnp.where(sat, G_in, G_l)
        omega = jnp.where(sat, state.omega, omega_l)
        alpha = jnp.where(sat, alpha, alpha_step(alpha, u_arc, params))    # 6
        err_n, err_mean, err_m2, level, rising = error_trend(               # 7
            state.err_n, state.err_mean, state.err_m2, state.err_prev, u_arc)
        state = state._replace(G=G, omega=omega, alpha=alpha, int_e=int_e, err_n=err_n,
                               err_mean=err_mean, err_m2=err_m2, err_prev=level)

        state, s8 = vigilance(spec, state, z, m, logv, L, rising, params)   # 8 (and 11)
        freed = gone = jnp.zeros((spec.capacity,), bool)
        merged = jnp.asarray(False)
        if spec.prune:                                                       # 9
            state, freed = prune(spec, state, s8, params)
        if spec.merge:                                                       # 10
            state, merged, gone = merge(spec, state, s8, params)
        # G rows/columns of created and freed slots become canonical in one pass.
        G = reset_G_slots(spec, state.G, s8.new | freed | gone, params.g0)

        i32 = jnp.int32
        state = state._replace(
            G=G,
            n_grown=state.n_grown + s8.grew.astype(i32),
            n_pruned=state.n_pruned + jnp.sum(freed, dtype=i32),
            n_merged=state.n_merged + merged.astype(i32),
            n_overflow=state.n_overflow + s8.overflow.astype(i32),
            n_repairs=state.n_repairs + n_rep,
            step=state.step + 1,
        )
        info = dict(u_arc=u_arc, u_g=u_g, n_rules=jnp.sum(state.active, dtype=i32),
                    case=s8.case, grew=s8.grew, pruned=jnp.any(freed), merged=merged)
        return state, u, info

    return Controller(init, update)
