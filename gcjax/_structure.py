"""Structure learning (GENEFIS / GART+): vigilance, grow, adapt, shrink, prune, merge.

Steps 8-11 of docs/controller.md, branch-free: every candidate is computed from
safe values of the selected slots and written with one-hot masks.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gcjax._linalg import (
    cholesky,
    logdet_chol,
    masked_logsumexp,
    spd_inverse_diag_from_chol,
    spd_inverse_from_chol,
    sym,
)
from gcjax._rules import LOG_2PI, safe_rules
from gcjax._state import GState, reset_rules


class Step8(NamedTuple):
    """What step 8 did, for the later steps and for `info`."""

    case: jax.Array  # int32: 0 first rule, 1..4 vigilance case
    win: jax.Array  # int32 winner slot (0 with no rule)
    grew: jax.Array  # bool: a rule was created (the first rule included)
    new: jax.Array  # bool[R]: the created slot (its G rows/columns are to be reset)
    overflow: jax.Array  # bool: growth wanted, no slot free
    logv: jax.Array  # [R] log V after step 8 (winner updated)
    L: jax.Array  # [R, k, k] Cholesky factors of Σ⁻¹ after step 8


def pick(x, onehot):
    """x[i] for the one slot where `onehot` (bool[R]) is set, as a masked sum.

    Exact (one term plus zeros) and, unlike a gather, cheap under vmap.
    """
    mask = onehot.reshape(onehot.shape + (1,) * (x.ndim - 1))
    return jnp.sum(jnp.where(mask, x, 0), axis=0)


def _new_width(spec, z, center_win, params):
    """Σ⁻¹ of a grown rule and its log volume."""
    k = spec.n_features
    dtype = z.dtype
    eye = jnp.eye(k, dtype=dtype)
    if spec.width_init == "kfs":
        return params.k_fs * eye, -k * jnp.log(params.k_fs)
    sigma = jnp.abs(z - center_win) / jnp.sqrt(jnp.log(1.0 / params.eps))
    sigma = jnp.maximum(sigma, params.sigma_min)
    return eye * (1.0 / sigma**2)[None, :], 2.0 * jnp.sum(jnp.log(sigma))


def _winner_case(state: GState, m, logv, count, params):
    """(winner, its one-hot, case 0..4, its log volume, log V_max): the argmax of the
    log posterior over active rules (ties: lowest slot) and its vigilance case (0: no
    rule yet)."""
    act = state.active
    any_act = jnp.any(act)
    total_n = jnp.sum(jnp.where(act, state.count, 0.0))
    total_n = jnp.where(any_act, total_n, 1.0)
    log_post = -0.5 * (LOG_2PI + logv) - m + jnp.log(count / total_n)
    win = jnp.argmax(jnp.where(act, log_post, -jnp.inf)).astype(jnp.int32)
    oh_win = jnp.arange(act.shape[0]) == win
    r_win = jnp.exp(-pick(m, oh_win))
    logv_win = pick(logv, oh_win)
    log_vmax = jnp.log(params.rho_b) + masked_logsumexp(logv, act)
    fires = r_win >= params.rho_a
    small = logv_win <= log_vmax
    case = jnp.where(fires, jnp.where(small, 1, 3), jnp.where(small, 4, 2))
    case = jnp.where(any_act, case, 0).astype(jnp.int32)
    return win, oh_win, case, logv_win, log_vmax


def _adapted(th, P, N, z):
    """The winner adapted to z: centre and the exact inverse of Σ' = (1-a)Σ + a d dᵀ."""
    a = 1.0 / (N + 1.0)
    th_a = th + a * (z - th)
    d = z - th_a
    Pd = P @ d
    P_a = sym(
        P / (1.0 - a) - (a / (1.0 - a)) * jnp.outer(Pd, Pd) / ((1.0 - a) + a * jnp.dot(d, Pd))
    )
    return th_a, P_a


def vigilance(spec, state: GState, z, m, logv, L, rising, params):
    """Step 8: first rule, or winner + vigilance case I..IV with grow/adapt/shrink.

    `m`, `logv`, `L` describe the rules before this step's change (step 3).
    """
    R, k = spec.capacity, spec.n_features
    idx = jnp.arange(R)
    act = state.active
    any_act = jnp.any(act)
    center, prec, omega = safe_rules(spec, state, params)
    count = jnp.where(act, state.count, 1.0)
    eye = jnp.eye(k, dtype=z.dtype)

    win, oh_win, case, logv_win, log_vmax = _winner_case(state, m, logv, count, params)
    th, P, N = pick(center, oh_win), pick(prec, oh_win), pick(count, oh_win)
    th_a, P_a = _adapted(th, P, N, z)

    # Candidate: replace and shrink, Σ⁻¹ · k_win^m in closed form.
    n_shrink = jnp.clip(jnp.ceil((logv_win - log_vmax) / (k * jnp.log(params.k_win))), 1, 64)
    P_s = sym(P * params.k_win**n_shrink)

    # Candidate: grow (DS test in log domain over W = V^p).
    P_new, logv_new = _new_width(spec, z, th, params)
    p = params.volume_power
    wlog = jnp.concatenate([p * logv, (p * logv_new)[None]])
    wmask = jnp.concatenate([act, jnp.ones((1,), bool)])
    ds = jnp.exp(p * logv_new - masked_logsumexp(wlog, wmask))
    want = (case == 2) & (ds >= params.g) & rising
    free = ~act
    has_free = jnp.any(free)
    new_slot = jnp.argmax(free)
    first = ~any_act
    grew = (want & has_free) | first
    overflow = want & ~has_free

    shrink = case == 3
    oh_w = oh_win & any_act & ~grew
    oh_new = (idx == new_slot) & grew
    th_w = jnp.where(shrink, z, th_a)
    P_w = jnp.where(shrink, P_s, P_a)
    P_new = jnp.where(first, params.k_fs * eye, P_new)
    logv_new = jnp.where(first, -k * jnp.log(params.k_fs), logv_new)
    om_new = jnp.where(first, 0.0, pick(omega, oh_win))

    c1, c2 = oh_w[:, None], oh_w[:, None, None]
    n1, n2 = oh_new[:, None], oh_new[:, None, None]
    new_state = state._replace(
        active=act | oh_new,
        center=jnp.where(c1, th_w[None], jnp.where(n1, z[None], state.center)),
        prec=jnp.where(c2, P_w[None], jnp.where(n2, P_new[None], state.prec)),
        count=jnp.where(oh_w, N + 1.0, jnp.where(oh_new, 1.0, state.count)),
        born=jnp.where(oh_new, state.step.astype(state.born.dtype), state.born),
        omega=jnp.where(n1, om_new[None], state.omega),
    )
    L_w = cholesky(P_w)
    L_new = cholesky(P_new)
    L8 = jnp.where(c2, L_w[None], jnp.where(n2, L_new[None], L))
    logv8 = jnp.where(oh_w, -logdet_chol(L_w), jnp.where(oh_new, logv_new, logv))
    return new_state, Step8(case, win, grew, oh_new, overflow, logv8, L8)


def prune(spec, state: GState, s8: Step8, params):
    """Step 9: free rules with E_i = Σ|ω_i|·W_i/ΣW ≤ k_e that have won ≥ prune_min_count
    samples and whose utility, the share of the steps since their creation that they won
    (N_i / (step - born_i + 1)), is ≤ prune_utility (1: every rule, the paper's ERS).

    If every active rule is a candidate the one with the largest E is kept. Not in
    a step that grew. Returns (state, freed bool[R]); G of the freed slots is the
    caller's to reset.
    """
    act = state.active
    wlog = params.volume_power * s8.logv
    share = jnp.exp(jnp.where(act, wlog, 0.0) - masked_logsumexp(wlog, act))
    size = jnp.sum(jnp.abs(jnp.where(act[:, None], state.omega, 0.0)), axis=-1)
    E = jnp.where(act, size * share, -jnp.inf)
    age = state.step.astype(state.count.dtype) - state.born + 1.0
    utility = state.count / jnp.maximum(age, 1.0)
    cand = (
        act
        & (E <= params.k_e)
        & (state.count >= params.prune_min_count)
        & (utility <= params.prune_utility)
    )
    all_cand = jnp.all(cand | ~act)
    keep = jnp.arange(spec.capacity) == jnp.argmax(E)
    freed = cand & ~(all_cand & keep) & ~s8.grew
    return reset_rules(spec, state, freed, params), freed


def _merged_rule(na, nb, th_a, th_b, L_a, L_b, om_a, om_b):
    """(N, Θ, Σ⁻¹, ω) of rules a and b merged: population-weighted Θ and ω and the
    moment-matched Σ of the two Gaussians."""
    tot = na + nb
    diff = th_a - th_b
    cov = (na * spd_inverse_from_chol(L_a) + nb * spd_inverse_from_chol(L_b)) / tot + (
        na * nb / tot**2
    ) * jnp.outer(diff, diff)
    P_m = sym(spd_inverse_from_chol(cholesky(cov)))
    th_m = (na * th_a + nb * th_b) / tot
    om_m = (na * om_a + nb * om_b) / tot
    return tot, th_m, P_m, om_m


def merge(spec, state: GState, s8: Step8, params):
    """Step 10: merge the winner with its most similar active rule if S ≥ merge_threshold.

    S = min_l exp(-|Θ_a,l - Θ_b,l| - |σ_a,l - σ_b,l|), σ_l = sqrt(Σ_ll). The merged
    rule (population-weighted Θ and ω, moment-matched Σ) stays in the slot of the
    larger N (winner on a tie) with that slot's G; the other slot is freed.
    Returns (state, merged bool, freed bool[R]); G of the freed slot is the caller's
    to reset.
    """
    R, k = spec.capacity, spec.n_features
    dtype = state.center.dtype
    idx = jnp.arange(R)
    act = state.active
    win = s8.win
    oh_win = idx == win
    eye = jnp.eye(k, dtype=dtype)
    L = jnp.where(act[:, None, None], s8.L, jnp.sqrt(params.k_fs) * eye[None])
    center = jnp.where(act[:, None], state.center, 0.0)
    omega = jnp.where(act[:, None], state.omega, 0.0)
    count = jnp.where(act, state.count, 1.0)
    sigma = jnp.sqrt(spd_inverse_diag_from_chol(L))  # [R, k]
    th_a, sig_a, L_a = pick(center, oh_win), pick(sigma, oh_win), pick(L, oh_win)
    S_l = jnp.exp(-jnp.abs(th_a[None] - center) - jnp.abs(sig_a[None] - sigma))
    S = jnp.min(S_l, axis=-1)
    partners = act & ~oh_win
    S = jnp.where(partners, S, -jnp.inf)
    b = jnp.argmax(S).astype(jnp.int32)
    oh_b = idx == b
    do = (
        jnp.any(act & oh_win)
        & ~s8.grew
        & jnp.any(partners)
        & (jnp.max(S) >= params.merge_threshold)
    )

    na, nb = pick(count, oh_win), pick(count, oh_b)
    tot, th_m, P_m, om_m = _merged_rule(
        na, nb, th_a, pick(center, oh_b), L_a, pick(L, oh_b), pick(omega, oh_win), pick(omega, oh_b)
    )
    keep_win = na >= nb
    keep = jnp.where(keep_win, win, b)
    gone = jnp.where(keep_win, b, win)
    oh_keep = (idx == keep) & do
    oh_gone = (idx == gone) & do
    k1, k2 = oh_keep[:, None], oh_keep[:, None, None]
    merged = state._replace(
        center=jnp.where(k1, th_m[None], state.center),
        prec=jnp.where(k2, P_m[None], state.prec),
        count=jnp.where(oh_keep, tot, state.count),
        born=jnp.where(
            oh_keep, jnp.minimum(pick(state.born, oh_win), pick(state.born, oh_b)), state.born
        ),
        omega=jnp.where(k1, om_m[None], state.omega),
    )
    return reset_rules(spec, merged, oh_gone, params), do, oh_gone
