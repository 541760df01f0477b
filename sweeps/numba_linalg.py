"""The Numba peer's small kernels: dense k x k linear algebra and the rule slots.

Module level so numba can cache them; imported only through `sweeps.numba_peer.kernels()`
(numba is an optional extra). Loops over the active prefix only, no allocation.
"""

import math

import numpy as np
from numba import njit

from sweeps.numba_layout import ACTIVE, G0

jit = njit(cache=True, fastmath=False, nogil=True)


@jit
def chol_logdet(P, L):
    """log det P through Cholesky of its lower triangle; NaN if not PD or not finite."""
    k = P.shape[0]
    s = 0.0
    for j in range(k):
        d = P[j, j]
        for l in range(j):
            d -= L[j, l] * L[j, l]
        if not (d > 0.0) or not np.isfinite(d):
            return np.nan
        ljj = math.sqrt(d)
        L[j, j] = ljj
        s += math.log(ljj)
        for i in range(j + 1, k):
            v = P[i, j]
            for l in range(j):
                v -= L[i, l] * L[j, l]
            v /= ljj
            if not np.isfinite(v):
                return np.nan
            L[i, j] = v
    return 2.0 * s


@jit
def inverse(A, out, tmp):
    """out = A⁻¹ by Gauss-Jordan with partial pivoting (k x k)."""
    k = A.shape[0]
    for i in range(k):
        for j in range(k):
            tmp[i, j] = A[i, j]
            out[i, j] = 1.0 if i == j else 0.0
    for c in range(k):
        piv = c
        for i in range(c + 1, k):
            if abs(tmp[i, c]) > abs(tmp[piv, c]):
                piv = i
        if piv != c:
            for j in range(k):
                tmp[c, j], tmp[piv, j] = tmp[piv, j], tmp[c, j]
                out[c, j], out[piv, j] = out[piv, j], out[c, j]
        d = tmp[c, c]
        for j in range(k):
            tmp[c, j] /= d
            out[c, j] /= d
        for i in range(k):
            if i != c:
                f = tmp[i, c]
                if f != 0.0:
                    for j in range(k):
                        tmp[i, j] -= f * tmp[c, j]
                        out[i, j] -= f * out[c, j]


@jit
def symmetrise(A):
    """A = (A + Aᵀ)/2 in place (the rounding-drift guard after each Σ⁻¹ update)."""
    k = A.shape[0]
    for i in range(k):
        for j in range(i + 1, k):
            v = 0.5 * (A[i, j] + A[j, i])
            A[i, j] = v
            A[j, i] = v


@jit
def logsumexp(a, n):
    """log Σ exp(a[:n]), shifted by the maximum."""
    top = -np.inf
    for i in range(n):
        if a[i] > top:
            top = a[i]
    s = 0.0
    for i in range(n):
        s += math.exp(a[i] - top)
    return top + math.log(s)


@jit
def logvols(P, na, out, L):
    """out[i] = log volume of rule i = -log det Σ⁻¹_i, i < na (L: Cholesky scratch)."""
    for i in range(na):
        out[i] = -chol_logdet(P[i], L)


@jit
def new_rule(C, P, N, W, G, GL, K, local, p, z, prec, omega_from):
    """Append a rule at index na (the first free slot); its G block g0·I."""
    na = K[ACTIVE]
    k = C.shape[1]
    n = W.shape[1]
    g0 = p[G0]
    for a in range(k):
        C[na, a] = z[a]
        for b in range(k):
            P[na, a, b] = prec[a, b]
    N[na] = 1.0
    for a in range(n):
        W[na, a] = 0.0 if omega_from < 0 else W[omega_from, a]
    if local:
        for a in range(n):
            for b in range(n):
                GL[na, a, b] = g0 if a == b else 0.0
    else:
        lo, hi = na * n, (na + 1) * n
        for I in range(hi):
            for J in range(lo, hi):
                G[I, J] = 0.0
                G[J, I] = 0.0
        for I in range(lo, hi):
            G[I, I] = g0
    K[ACTIVE] = na + 1


@jit
def delete(C, P, N, W, G, GL, K, local, drop):
    """Remove the rules with drop[i] True (i < na), closing up the packed arrays."""
    na = K[ACTIVE]
    n = W.shape[1]
    if not local:
        new_i = 0
        for i in range(na):
            if drop[i]:
                continue
            for a in range(n):
                new_j = 0
                for j in range(na):
                    if drop[j]:
                        continue
                    for b in range(n):
                        G[new_i * n + a, new_j * n + b] = G[i * n + a, j * n + b]
                    new_j += 1
            new_i += 1
    w = 0
    for i in range(na):
        if drop[i]:
            continue
        if w != i:
            C[w] = C[i]
            P[w] = P[i]
            N[w] = N[i]
            W[w] = W[i]
            if local:
                GL[w] = GL[i]
        w += 1
    K[ACTIVE] = w
