"""GState: the padded state of a G-controller, and the canonical empty slot.

Rules live in R masked slots. A free slot always holds the canonical empty slot
(`active = False`, Θ = 0, Σ⁻¹ = k_fs·I, N = 0, ω = 0, G rows/columns zero with
diagonal block g0·I): `init` writes it everywhere and every free resets to it, so a
reused slot is indistinguishable from a fresh one.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gcjax._params import GParams
from gcjax._spec import GSpec


class GState(NamedTuple):
    """Padded controller state; the counters are outputs, never hidden."""

    active: jax.Array  # bool[R]
    center: jax.Array  # [R, k] Θ
    prec: jax.Array  # [R, k, k] Σ⁻¹
    count: jax.Array  # [R] N, samples won (float)
    born: jax.Array  # [R] `step` at the rule's creation (float; 0 in a free slot)
    omega: jax.Array  # [R, n] consequents ω
    G: jax.Array  # [R·n, R·n] (global) or [R, n, n] (local)
    alpha: jax.Array  # [3] sliding gains α
    int_e: jax.Array  # ∫e, physical units
    err_n: jax.Array  # Welford count of ε = |u_ARC| (float)
    err_mean: jax.Array  # μ_n
    err_m2: jax.Array  # M2_n (σ²_n = M2_n / n)
    err_prev: jax.Array  # μ_n + σ²_n of the last step
    n_grown: jax.Array  # int32, rules created (the first rule included)
    n_pruned: jax.Array  # int32
    n_merged: jax.Array  # int32, merges (one slot freed each)
    n_overflow: jax.Array  # int32, growths refused for want of a free slot
    n_repairs: jax.Array  # int32, non-finite repairs (step 0)
    step: jax.Array  # int32, steps taken (held steps do not count)
    u_last: jax.Array  # the last output: what a held step returns
    n_bad_obs: jax.Array  # int32, observations held for a non-finite field


def canonical_G(spec: GSpec, g0, dtype):
    """G of an empty rule base: g0·I (global) or R blocks g0·I (local)."""
    R, n = spec.capacity, spec.n
    if spec.g_mode == "global":
        return g0 * jnp.eye(R * n, dtype=dtype)
    return g0 * jnp.broadcast_to(jnp.eye(n, dtype=dtype), (R, n, n))


def init_state(spec: GSpec, params: GParams) -> GState:
    """The empty controller: every slot canonical, α = α_init, statistics zero."""
    R, k, n = spec.capacity, spec.n_features, spec.n
    dtype = jnp.asarray(params.dt).dtype
    zero = jnp.zeros((), dtype)
    i0 = jnp.zeros((), jnp.int32)
    return GState(
        active=jnp.zeros((R,), bool),
        center=jnp.zeros((R, k), dtype),
        prec=params.k_fs * jnp.broadcast_to(jnp.eye(k, dtype=dtype), (R, k, k)),
        count=jnp.zeros((R,), dtype),
        born=jnp.zeros((R,), dtype),
        omega=jnp.zeros((R, n), dtype),
        G=canonical_G(spec, params.g0, dtype),
        alpha=jnp.asarray(params.alpha_init, dtype),
        int_e=zero,
        err_n=zero,
        err_mean=zero,
        err_m2=zero,
        err_prev=zero,
        n_grown=i0,
        n_pruned=i0,
        n_merged=i0,
        n_overflow=i0,
        n_repairs=i0,
        step=i0,
        u_last=zero,
        n_bad_obs=i0,
    )


def reset_G_slots(spec: GSpec, G, slots, g0):
    """G with the rows/columns of the `slots` (bool[R]) set to the canonical empty value."""
    R, n = spec.capacity, spec.n
    eye = jnp.eye(n, dtype=G.dtype)
    if spec.g_mode == "global":
        # Row mask by a 0/1 mat-vec rather than a broadcast: XLA then materialises it
        # once instead of recomputing the whole mask for every entry of G.
        expand = jnp.repeat(jnp.eye(R, dtype=G.dtype), n, axis=1)  # [R, R·n]
        rows = (slots.astype(G.dtype) @ expand) > 0.5
        mask = rows[:, None] | rows[None, :]
        return jnp.where(mask, g0 * jnp.eye(R * n, dtype=G.dtype), G)
    return jnp.where(slots[:, None, None], g0 * eye[None], G)


def reset_rules(spec: GSpec, state: GState, slots, params: GParams) -> GState:
    """Free the `slots` (bool[R]) in the per-rule arrays; G is left to `reset_G_slots`.

    The step collects every slot to reset and rewrites G once (one pass over it).
    """
    k = spec.n_features
    dtype = state.center.dtype
    s1, s2 = slots[:, None], slots[:, None, None]
    return state._replace(
        active=state.active & ~slots,
        center=jnp.where(s1, 0.0, state.center),
        prec=jnp.where(s2, params.k_fs * jnp.eye(k, dtype=dtype)[None], state.prec),
        count=jnp.where(slots, 0.0, state.count),
        born=jnp.where(slots, 0.0, state.born),
        omega=jnp.where(s1, 0.0, state.omega),
    )


def reset_slots(spec: GSpec, state: GState, slots, params: GParams) -> GState:
    """Free the `slots` (bool[R]): write the canonical empty slot into them, G included."""
    state = reset_rules(spec, state, slots, params)
    return state._replace(G=reset_G_slots(spec, state.G, slots, params.g0))
