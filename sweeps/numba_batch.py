"""The Numba peer's batch runners: B independent trajectories over one scripted
signal, one after the other or `prange` over the batch. Imported only through
`sweeps.numba_peer.kernels()`.
"""

import numpy as np
from numba import njit, prange

from sweeps.numba_step import step

jit = njit(cache=True, fastmath=False, nogil=True)


@jit
def run_one(b, C, P, N, W, G, GL, A, S, K, X, p, fidx, cidx, opts, e, edot, sat, scale, acc):
    """Trajectory b over the whole signal (e, edot scaled by scale[b]); `opts`: the option
    flags of `step` (local, prune, merge, distance, leak, agrad), one tuple."""
    local, prune, merge, distance, leak, agrad = opts
    info = np.empty(7)
    s = scale[b]
    tot = 0.0
    for t in range(e.shape[0]):
        tot += step(
            C[b],
            P[b],
            N[b],
            W[b],
            G[b],
            GL[b],
            A[b],
            S[b],
            K[b],
            X[b],
            p,
            fidx,
            cidx,
            local,
            prune,
            merge,
            distance,
            leak,
            agrad,
            e[t] * s,
            edot[t] * s,
            0.0,
            0.0,
            sat[t],
            0.0,
            0.0,
            info,
        )
    acc[b] = tot


@jit
def serial(
    C,
    P,
    N,
    W,
    G,
    GL,
    A,
    S,
    K,
    X,
    p,
    fidx,
    cidx,
    local,
    prune,
    merge,
    distance,
    leak,
    agrad,
    e,
    edot,
    sat,
    scale,
    acc,
):
    for b in range(C.shape[0]):
        run_one(
            b,
            C,
            P,
            N,
            W,
            G,
            GL,
            A,
            S,
            K,
            X,
            p,
            fidx,
            cidx,
            (local, prune, merge, distance, leak, agrad),
            e,
            edot,
            sat,
            scale,
            acc,
        )


@njit(cache=True, nogil=True, parallel=True)
def parallel(
    C,
    P,
    N,
    W,
    G,
    GL,
    A,
    S,
    K,
    X,
    p,
    fidx,
    cidx,
    local,
    prune,
    merge,
    distance,
    leak,
    agrad,
    e,
    edot,
    sat,
    scale,
    acc,
):
    for b in prange(C.shape[0]):
        run_one(
            b,
            C,
            P,
            N,
            W,
            G,
            GL,
            A,
            S,
            K,
            X,
            p,
            fidx,
            cidx,
            (local, prune, merge, distance, leak, agrad),
            e,
            edot,
            sat,
            scale,
            acc,
        )
