"""Repair, features, inference and volumes of the rule base (steps 0, 2, 3).

Inactive slots never enter a computation: they are replaced by safe values
(Θ = 0, Σ⁻¹ = k_fs·I, ω = 0) before use and their firing is 0, so whatever they
hold changes neither outputs nor gradients.
"""

import math

import jax
import jax.numpy as jnp

from gcjax._linalg import chol_ok, cholesky, logdet_chol
from gcjax._state import GState, canonical_G


def safe_rules(spec, state: GState, params):
    """(Θ, Σ⁻¹, ω) with inactive slots replaced by the canonical empty values."""
    k = spec.n_features
    act = state.active
    eye = jnp.eye(k, dtype=state.prec.dtype)
    center = jnp.where(act[:, None], state.center, 0.0)
    prec = jnp.where(act[:, None, None], state.prec, params.k_fs * eye[None])
    omega = jnp.where(act[:, None], state.omega, 0.0)
    return center, prec, omega


def repair(spec, state: GState, params):
    """Step 0 for the rules: reset non-finite Σ⁻¹ factors and ω; count each.

    Returns (state, L, n_repairs): L[R, k, k] are the Cholesky factors of the
    (repaired) Σ⁻¹, sqrt(k_fs)·I for inactive slots. G is checked by `repair_G`,
    once G ψ is known (it saves a pass over G).
    """
    k = spec.n_features
    act = state.active
    dtype = state.prec.dtype
    eye = jnp.eye(k, dtype=dtype)
    _, prec_in, _ = safe_rules(spec, state, params)
    L = cholesky(prec_in)
    bad_prec = act & ~chol_ok(L)
    prec = jnp.where(bad_prec[:, None, None], params.k_fs * eye[None], state.prec)
    L = jnp.where(bad_prec[:, None, None], jnp.sqrt(params.k_fs) * eye[None], L)
    bad_omega = act & ~jnp.all(jnp.isfinite(state.omega), axis=-1)
    omega = jnp.where(bad_omega[:, None], 0.0, state.omega)
    n_rep = jnp.sum(bad_prec, dtype=jnp.int32) + jnp.sum(bad_omega, dtype=jnp.int32)
    return state._replace(prec=prec, omega=omega), L, n_rep


def repair_G(spec, G, Gpsi, psi, params):
    """Step 0 for G, checked through G ψ: (G, G ψ, bad_G), G reset to canonical if bad.

    A non-finite entry of G makes its row of G ψ non-finite (∞·0 and NaN·x are NaN),
    and |G ψ| ≤ g0 |ψ| for the SPD G ≤ g0·I cannot overflow, so for a finite ψ this
    is the test of G itself, without a pass over G of its own. A non-finite ψ (a
    non-finite observation, which is not repaired) leaves G unchecked for that step.
    """
    bad = ~jnp.isfinite(jnp.sum(Gpsi)) & jnp.all(jnp.isfinite(psi))
    G = jnp.where(bad, canonical_G(spec, params.g0, G.dtype), G)
    return G, jnp.where(bad, params.g0 * psi, Gpsi), bad


def features(spec, signals, params):
    """Step 2: (z, x): z = clip(z_raw / z_scale, -1, 1) over the static feature list,
    and the consequent inputs x (z itself unless `consequent_inputs` names others,
    then clip(x_raw / x_scale, -1, 1)). `signals` follows CONSEQUENT_INPUTS."""
    raw = jnp.stack([signals[i] for i in spec.feature_index])
    z = jnp.clip(raw / params.z_scale, -1.0, 1.0)
    if spec.consequent_inputs is None:
        return z, z
    raw_x = jnp.stack([signals[i] for i in spec.consequent_index])
    return z, jnp.clip(raw_x / params.x_scale, -1.0, 1.0)


def infer(spec, state: GState, z, x, params):
    """Step 3: m_i, firing R_i, normalised λ, x_e = [1, x] and u_g = ψᵀω.

    λ = R / ΣR, and 0 everywhere when the sum is 0. Its value is that quotient;
    its derivative is taken from `_normalised_firing` (shifted by the smallest m),
    since the quotient rule's ΣR² underflows (float32: ΣR < 1e-19, m > ~44) and
    turns the backward pass into inf · 0 = NaN.
    """
    act = state.active
    center, prec, omega = safe_rules(spec, state, params)
    d = z[None, :] - center
    m = jnp.einsum("ri,rij,rj->r", d, prec, d)
    m = jnp.where(act, m, 0.0)
    fire = jnp.where(act, jnp.exp(-m), 0.0)
    total = jnp.sum(fire)
    pos = total > 0
    lam_value = jnp.where(pos, fire / jnp.where(pos, total, 1.0), 0.0)
    lam_stable = _normalised_firing(m, act)
    # Value of the quotient (bit for bit: the two agree to a few ulps, so their
    # difference is exact), derivative of the shifted form.
    lam = jnp.where(pos, lam_stable + jax.lax.stop_gradient(lam_value - lam_stable), 0.0)
    xe = jnp.concatenate([jnp.ones((1,), x.dtype), x])
    u_g = jnp.sum(lam * (omega @ xe))
    return m, fire, lam, xe, u_g


def _normalised_firing(m, act):
    """exp(-(m - m_min)) / Σ over the active slots (0 elsewhere): λ with a bounded
    denominator (>= 1), so its derivative stays finite however far z is from every rule."""
    any_ = jnp.any(act)
    m_min = jnp.min(jnp.where(act, m, jnp.inf))
    m_min = jax.lax.stop_gradient(jnp.where(any_, m_min, 0.0))
    w = jnp.where(act, jnp.exp(-jnp.where(act, m - m_min, 0.0)), 0.0)
    return w / jnp.where(any_, jnp.sum(w), 1.0)


def log_volumes(L):
    """log V_i = log det Σ_i = -log det Σ_i⁻¹ from the Cholesky factors of Σ⁻¹."""
    return -logdet_chol(L)


LOG_2PI = math.log(2.0 * math.pi)
