"""Small-matrix linear algebra, unrolled over the static size k (k <= 5 features).

Batched over leading axes with plain elementwise ops, so it vmaps, fuses and runs
fast on any backend. `cholesky` returns NaN (or a zero pivot) for a matrix that is
not positive definite, which `chol_ok` detects; nothing raises.
"""

import jax
import jax.numpy as jnp


def sym(a):
    """(A + Aᵀ)/2 over the last two axes."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _stack_matrix(rows, like):
    zero = jnp.zeros_like(like)
    return jnp.stack(
        [jnp.stack([zero if x is None else x for x in row], axis=-1) for row in rows], axis=-2
    )


def cholesky(a):
    """Lower Cholesky factor of the lower triangle of a[..., k, k]."""
    k = a.shape[-1]
    L = [[None] * k for _ in range(k)]
    for j in range(k):
        s = a[..., j, j]
        for m in range(j):
            s = s - L[j][m] * L[j][m]
        d = jnp.sqrt(s)
        L[j][j] = d
        for i in range(j + 1, k):
            t = a[..., i, j]
            for m in range(j):
                t = t - L[i][m] * L[j][m]
            L[i][j] = t / d
    return _stack_matrix(L, a[..., 0, 0])


def chol_ok(L):
    """True where the factor exists: finite with a positive diagonal (A is PD)."""
    diag = jnp.diagonal(L, axis1=-2, axis2=-1)
    return jnp.all(jnp.isfinite(L), axis=(-2, -1)) & jnp.all(diag > 0, axis=-1)


def logdet_chol(L):
    """log det A = 2 Σ log diag L."""
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)


def tril_inverse(L):
    """L⁻¹ of a lower-triangular L[..., k, k] by forward substitution."""
    k = L.shape[-1]
    X = [[None] * k for _ in range(k)]
    for j in range(k):
        X[j][j] = 1.0 / L[..., j, j]
        for i in range(j + 1, k):
            t = L[..., i, j] * X[j][j]
            for m in range(j + 1, i):
                t = t + L[..., i, m] * X[m][j]
            X[i][j] = -t / L[..., i, i]
    return _stack_matrix(X, L[..., 0, 0])


def spd_inverse_from_chol(L):
    """A⁻¹ = L⁻ᵀ L⁻¹ for A = L Lᵀ."""
    X = tril_inverse(L)
    return jnp.einsum("...mi,...mj->...ij", X, X)


def spd_inverse_diag_from_chol(L):
    """diag(A⁻¹)_l = Σ_m (L⁻¹)_{ml}², without forming A⁻¹."""
    X = tril_inverse(L)
    return jnp.sum(X * X, axis=-2)


def masked_logsumexp(a, mask):
    """log Σ_{mask} exp(a) over the last axis; -inf where the mask is empty.

    Masked-out entries may hold anything (also inf/NaN): they are replaced before
    use, so neither values nor gradients see them.
    """
    any_ = jnp.any(mask, axis=-1)
    a_safe = jnp.where(mask, a, 0.0)
    top = jnp.max(jnp.where(mask, a_safe, -jnp.inf), axis=-1)
    top = jnp.where(any_, top, 0.0)
    top = jax.lax.stop_gradient(top)
    s = jnp.sum(jnp.where(mask, jnp.exp(a_safe - top[..., None]), 0.0), axis=-1)
    s_safe = jnp.where(any_, s, 1.0)
    return jnp.where(any_, top + jnp.log(s_safe), -jnp.inf)
