"""The Numba peer's step: one step of the list-based reference (docs/controller.md
order 0-10) on fixed arrays, active rules packed at the front.

One function on purpose: split into stages (numba `inline="always"`) it ran 5-25 %
slower on the bench's signals (the stage calls' array views cost reference counting),
and a slower peer would flatter gcjax's ratio against it. Imported only through
`sweeps.numba_peer.kernels()` (numba is an optional extra).
"""

import math

import numpy as np
from numba import njit

from sweeps.numba_layout import (
    ACTIVE,
    ALPHA_MAX,
    ALPHA_MIN,
    BAD_OBS,
    DT,
    EPS,
    G0,
    G_DS,
    G_LEAK,
    GAMMA,
    GROWN,
    INT_E,
    INTO_PARTNER,
    K_E,
    K_FS,
    K_WIN,
    M2,
    MERGE_T,
    MERGED,
    MU,
    N_ERR,
    NU,
    OVERFLOW,
    PRUNE_KEPT,
    PRUNE_MIN,
    PRUNED,
    REPAIRS,
    RHO_A,
    RHO_B,
    SIGMA_MIN,
    U_LAST,
    U_MAX,
    VOL_P,
    X_SCALE,
    Z_SCALE,
)
from sweeps.numba_linalg import (
    chol_logdet,
    delete,
    inverse,
    logsumexp,
    logvols,
    new_rule,
    symmetrise,
)

jit = njit(cache=True, fastmath=False, nogil=True)


@jit
def step(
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
    y,
    r,
    sat,
    rdot,
    rddot,
    info,
):
    """One step of the reference (docs/controller.md order); returns u, fills info."""
    R, k = C.shape[0], C.shape[1]
    n = W.shape[1]
    dt = p[DT]
    if not (
        np.isfinite(e)
        and np.isfinite(edot)
        and np.isfinite(y)
        and np.isfinite(r)
        and np.isfinite(rdot)
        and np.isfinite(rddot)
    ):
        K[BAD_OBS] += 1  # a non-finite sample is held
        info[0] = 0.0
        info[1] = -S[U_LAST]
        info[2] = K[ACTIVE]
        info[3] = -1
        info[4] = info[5] = info[6] = 0.0
        return S[U_LAST]
    # scratch (views of X, no allocation)
    m = X[0:R]
    lam = X[R : 2 * R]
    logv = X[2 * R : 3 * R + 1]
    o = 3 * R + 1
    psi = X[o : o + R * n]
    gpsi = X[o + R * n : o + 2 * R * n]
    o += 2 * R * n
    z = X[o : o + k]
    xe = X[o + k : o + k + n]
    pd = X[o + k + n : o + 2 * k + n]
    o += 2 * k + n
    L = X[o : o + k * k].reshape((k, k))
    T1 = X[o + k * k : o + 2 * k * k].reshape((k, k))
    T2 = X[o + 2 * k * k : o + 3 * k * k].reshape((k, k))
    T3 = X[o + 3 * k * k : o + 4 * k * k].reshape((k, k))
    sa = X[o + 4 * k * k : o + 4 * k * k + k]
    sb = X[o + 4 * k * k + k : o + 4 * k * k + 2 * k]
    drop = X[o + 4 * k * k + 2 * k : o + 4 * k * k + 2 * k + R]

    # 0. repair
    na = K[ACTIVE]
    for i in range(na):
        lv = -chol_logdet(P[i], L)
        if not np.isfinite(lv):
            for a in range(k):
                for b in range(k):
                    P[i, a, b] = p[K_FS] if a == b else 0.0
            lv = -chol_logdet(P[i], L)
            K[REPAIRS] += 1
        logv[i] = lv
        bad = False
        for a in range(n):
            if not np.isfinite(W[i, a]):
                bad = True
        if bad:
            for a in range(n):
                W[i, a] = 0.0
            K[REPAIRS] += 1
    g0 = p[G0]
    if local:
        bad = False
        for i in range(na):
            for a in range(n):
                for b in range(n):
                    if not np.isfinite(GL[i, a, b]):
                        bad = True
        if bad:
            for i in range(na):
                for a in range(n):
                    for b in range(n):
                        GL[i, a, b] = g0 if a == b else 0.0
            K[REPAIRS] += 1
    else:
        size = na * n
        bad = False
        for I in range(size):
            for J in range(size):
                if not np.isfinite(G[I, J]):
                    bad = True
        if bad:
            for I in range(size):
                for J in range(size):
                    G[I, J] = g0 if I == J else 0.0
            K[REPAIRS] += 1
    # 1. integrator
    if not sat:
        S[INT_E] += dt * e
    # 2. features
    for a in range(k):
        f = fidx[a]
        raw = e if f == 0 else edot if f == 1 else S[INT_E] if f == 2 else y if f == 3 else r
        v = raw / p[Z_SCALE + a]
        z[a] = -1.0 if v < -1.0 else 1.0 if v > 1.0 else v
    xe[0] = 1.0
    if cidx.shape[0] == 0:
        for a in range(k):
            xe[a + 1] = z[a]
    else:  # consequent inputs: named signals, scaled
        for a in range(cidx.shape[0]):
            f = cidx[a]
            raw = (
                e
                if f == 0
                else edot
                if f == 1
                else S[INT_E]
                if f == 2
                else y
                if f == 3
                else r
                if f == 4
                else rdot
                if f == 5
                else rddot
            )
            v = raw / p[X_SCALE + a]
            xe[a + 1] = -1.0 if v < -1.0 else 1.0 if v > 1.0 else v
    # 3. inference
    u_g = 0.0
    if na > 0:
        total = 0.0
        for i in range(na):
            mi = 0.0
            for a in range(k):
                da = z[a] - C[i, a]
                row = 0.0
                for b in range(k):
                    row += P[i, a, b] * (z[b] - C[i, b])
                mi += da * row
            m[i] = mi
            lam[i] = math.exp(-mi)
            total += lam[i]
        for i in range(na):
            lam[i] = lam[i] / total if total > 0.0 else 0.0
            dot = 0.0
            for a in range(n):
                dot += xe[a] * W[i, a]
            u_g += lam[i] * dot
    # 4. control
    u_arc = A[0] * e + A[1] * edot + A[2] * S[INT_E]
    um = p[U_MAX]
    u_arc = -um if u_arc < -um else um if u_arc > um else u_arc
    u = u_arc - u_g
    if not sat:
        # 5. consequents: Sherman-Morrison G step, ω -= dt (G_new ψ) u_arc
        if na > 0:
            if local:
                for i in range(na):
                    Gi = GL[i]
                    q = 0.0
                    for a in range(n):
                        acc = 0.0
                        for b in range(n):
                            acc += Gi[a, b] * (lam[i] * xe[b])
                        gpsi[a] = acc
                        q += lam[i] * xe[a] * acc
                    denom = 1.0 + dt * q
                    c = dt / denom
                    cl = p[G_LEAK] * dt
                    for a in range(n):
                        for b in range(n):
                            v = Gi[a, b] - c * (gpsi[a] * gpsi[b])
                            if leak:  # g_law "leak": towards g0·I by g_leak·dt
                                v = (1.0 - cl) * v + (cl * g0 if a == b else 0.0)
                            Gi[a, b] = v
                        W[i, a] -= dt * (gpsi[a] / denom) * u_arc
            else:
                size = na * n
                for I in range(size):
                    psi[I] = lam[I // n] * xe[I % n]
                q = 0.0
                for I in range(size):
                    acc = 0.0
                    for J in range(size):
                        acc += G[I, J] * psi[J]
                    gpsi[I] = acc
                    q += psi[I] * acc
                denom = 1.0 + dt * q
                c = dt / denom
                cl = p[G_LEAK] * dt
                for I in range(size):
                    gi = c * gpsi[I]
                    for J in range(I, size):
                        v = G[I, J] - gi * gpsi[J]
                        if leak:
                            v = (1.0 - cl) * v + (cl * g0 if I == J else 0.0)
                        G[I, J] = v
                        G[J, I] = v
                for I in range(size):
                    W[I // n, I % n] -= dt * (gpsi[I] / denom) * u_arc
        # 6. alpha
        a1 = A[0]
        for a in range(3):
            if agrad:  # alpha_law "gradient": s = u_ARC / α1 times the gain's signal
                sig = e if a == 0 else edot if a == 1 else S[INT_E]
                drive = (u_arc / a1) * sig
            else:
                drive = abs(u_arc)
            v = A[a] + dt * p[GAMMA + a] * (drive - p[NU + a] * A[a])
            lo, hi = p[ALPHA_MIN + a], p[ALPHA_MAX + a]
            A[a] = lo if v < lo else hi if v > hi else v
    # 7. error statistics (Welford of |u_arc|)
    before = S[MU] + (S[M2] / S[N_ERR] if S[N_ERR] > 0 else 0.0)
    eps_n = abs(u_arc)
    S[N_ERR] += 1.0
    delta = eps_n - S[MU]
    S[MU] += delta / S[N_ERR]
    S[M2] += delta * (eps_n - S[MU])
    rising = (S[MU] + S[M2] / S[N_ERR]) - before > 0.0
    # 8. structure
    grew = False
    win = -1
    case = 0
    if na == 0:
        for a in range(k):
            for b in range(k):
                T1[a, b] = p[K_FS] if a == b else 0.0
        new_rule(C, P, N, W, G, GL, K, local, p, z, T1, -1)
        K[GROWN] += 1
        grew = True
    else:
        csum = 0.0
        for i in range(na):
            csum += N[i]
        best = -np.inf
        for i in range(na):
            lp = -0.5 * (math.log(2 * math.pi) + logv[i]) - m[i] + math.log(N[i] / csum)
            if lp > best or win < 0:
                best, win = lp, i
        r_win = math.exp(-m[win])
        log_vmax = math.log(p[RHO_B]) + logsumexp(logv, na)
        fires = r_win >= p[RHO_A]
        small = logv[win] <= log_vmax
        case = (1 if small else 3) if fires else (4 if small else 2)
        adapt = True
        if case == 3:
            st = math.ceil((logv[win] - log_vmax) / (k * math.log(p[K_WIN])))
            st = min(max(st, 1), 64)
            f = p[K_WIN] ** st
            for a in range(k):
                C[win, a] = z[a]
                for b in range(k):
                    P[win, a, b] *= f
            symmetrise(P[win])
            N[win] += 1.0
            adapt = False
        elif case == 2:
            if distance:
                den = math.sqrt(math.log(1.0 / p[EPS]))
                for a in range(k):
                    sg = max(abs(z[a] - C[win, a]) / den, p[SIGMA_MIN])
                    for b in range(k):
                        T1[a, b] = 1.0 / sg**2 if a == b else 0.0
            else:
                for a in range(k):
                    for b in range(k):
                        T1[a, b] = p[K_FS] if a == b else 0.0
            vp = p[VOL_P]
            for i in range(na):
                logv[i] *= vp
            logv[na] = vp * -chol_logdet(T1, L)
            ds = math.exp(logv[na] - logsumexp(logv, na + 1))  # logv is not read again
            if ds >= p[G_DS] and rising:
                if na < R:
                    new_rule(C, P, N, W, G, GL, K, local, p, z, T1, win)
                    K[GROWN] += 1
                    grew = True
                    adapt = False
                else:
                    K[OVERFLOW] += 1
        if adapt:  # the winner adapts: running mean, exact Σ⁻¹ update
            a_ = 1.0 / (N[win] + 1.0)
            for a in range(k):
                C[win, a] = C[win, a] + a_ * (z[a] - C[win, a])
            for a in range(k):
                sa[a] = z[a] - C[win, a]
            dpd = 0.0
            for a in range(k):
                acc = 0.0
                for b in range(k):
                    acc += P[win, a, b] * sa[b]
                pd[a] = acc
                dpd += sa[a] * acc
            den = (1.0 - a_) + a_ * dpd
            for a in range(k):
                for b in range(k):
                    P[win, a, b] = (
                        P[win, a, b] / (1.0 - a_) - (a_ / (1.0 - a_)) * (pd[a] * pd[b]) / den
                    )
            symmetrise(P[win])
            N[win] += 1.0
    # 9. prune
    pruned = False
    na = K[ACTIVE]
    if prune and not grew and na >= 2:
        logvols(P, na, logv, L)
        vp = p[VOL_P]
        for i in range(na):
            logv[i] *= vp
        lse = logsumexp(logv, na)
        n_cand = 0
        e_best, i_best = -np.inf, -1
        for i in range(na):
            s = 0.0
            for a in range(n):
                s += abs(W[i, a])
            Ei = s * math.exp(logv[i] - lse)
            if Ei > e_best or i_best < 0:
                e_best, i_best = Ei, i
            cand = Ei <= p[K_E] and N[i] >= p[PRUNE_MIN]
            drop[i] = 1.0 if cand else 0.0
            if cand:
                n_cand += 1
        if n_cand == na:
            drop[i_best] = 0.0
            K[PRUNE_KEPT] += 1
            n_cand -= 1
        if n_cand > 0:
            shift = 0
            for i in range(win if win >= 0 else 0):
                if drop[i] > 0.5:
                    shift += 1
            if win >= 0:
                win = -1 if drop[win] > 0.5 else win - shift
            delete(C, P, N, W, G, GL, K, local, drop > 0.5)
            K[PRUNED] += n_cand
            pruned = True
    # 10. merge
    merged = False
    na = K[ACTIVE]
    if merge and not grew and win >= 0 and na >= 2:
        inverse(P[win], T1, T3)
        for a in range(k):
            sa[a] = math.sqrt(T1[a, a])
        best_b, best_s = -1, -np.inf
        for b_ in range(na):
            if b_ == win:
                continue
            inverse(P[b_], T2, T3)
            s = np.inf
            for a in range(k):
                sb[a] = math.sqrt(T2[a, a])
                v = math.exp(-abs(C[win, a] - C[b_, a]) - abs(sa[a] - sb[a]))
                if v < s:
                    s = v
            if s > best_s:
                best_b, best_s = b_, s
        if best_s >= p[MERGE_T]:
            ia, ib = win, best_b
            keep, free = (ia, ib) if N[ia] >= N[ib] else (ib, ia)
            if keep != ia:
                K[INTO_PARTNER] += 1
            n_a, n_b = N[ia], N[ib]
            tot = n_a + n_b
            inverse(P[ia], T1, T3)
            inverse(P[ib], T2, T3)
            for a in range(k):
                pd[a] = C[ia, a] - C[ib, a]
            for a in range(k):
                for b in range(k):
                    T1[a, b] = (n_a * T1[a, b] + n_b * T2[a, b]) / tot + (n_a * n_b / tot**2) * (
                        pd[a] * pd[b]
                    )
            for a in range(k):
                C[keep, a] = (n_a * C[ia, a] + n_b * C[ib, a]) / tot
            for a in range(n):
                W[keep, a] = (n_a * W[ia, a] + n_b * W[ib, a]) / tot
            inverse(T1, P[keep], T3)
            symmetrise(P[keep])
            N[keep] = tot
            for i in range(na):
                drop[i] = 0.0
            drop[free] = 1.0
            delete(C, P, N, W, G, GL, K, local, drop[:na] > 0.5)
            K[MERGED] += 1
            merged = True
    S[U_LAST] = u
    info[0] = u_arc
    info[1] = u_g
    info[2] = K[ACTIVE]
    info[3] = case
    info[4] = 1.0 if grew else 0.0
    info[5] = 1.0 if pruned else 0.0
    info[6] = 1.0 if merged else 0.0
    return u
