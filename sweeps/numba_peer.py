"""A Numba port of the list-based NumPy reference controller (gcjax/numpy_reference.py).

The bench's peer: what a user would write instead of gcjax for a CPU batch. Written
from docs/controller.md and the reference, not from the JAX code. Fixed arrays per
trajectory, active rules packed at the front (a pruned or merged rule's slot is
closed up, like `del` in the reference's list), every loop over the active rules
only, so its cost follows the active rules, not the capacity. float64.

Covered: every option and parameter the reference has: `capacity`, `features`, `g_mode`
("global": one G over the active prefix; "local": one n x n block per rule), `prune`,
`merge`, `width_init` ("kfs", "distance"), `consequent_inputs` (with `x_scale`, `rdot`,
`rddot`), `g_law` ("paper", "leak" with `g_leak`), `alpha_law` ("paper", "gradient"), the
hold on a non-finite sample, and the parameters in `PORTED`. A reference parameter
missing from `PORTED` is accepted only at its reference default. To port a new one: add
it to `_SCALARS` (or `_VECTORS`), read `p[_IX[name]]` in `step`, pass a new flag through
`_call_opts`, and give the agreement test (tests/test_numba_peer.py) a scenario using it.

`NumbaController(...).step(e, edot, y, r, saturated) -> (u, info)` mirrors
`RefController.step`; `NumbaController(..., batch=B).run(e, edot, saturated, scale,
parallel=...)` steps B trajectories (inputs scaled per trajectory) in one compiled loop,
`prange` over the batch when `parallel`.
"""
import math

import numpy as np

try:
    import numba
    from numba import njit, prange
except ImportError:  # the optional extra: pip install -e ".[bench]"
    numba = None

from gcjax import numpy_reference as _ref

FEATURES = _ref.FEATURES

# ---------------------------------------------------------------- parameter layout
_SCALARS = ("rho_a", "rho_b", "g", "k_fs", "volume_power", "prune_min_count", "k_win", "eps",
            "sigma_min", "k_e", "merge_threshold", "g0", "u_arc_max", "dt", "g_leak")
_VECTORS = (("alpha_init", 3), ("gamma", 3), ("nu", 3), ("alpha_min", 3), ("alpha_max", 3),
            ("z_scale", len(FEATURES)), ("x_scale", len(_ref.CONSEQUENT_INPUTS)))
_IX = {name: i for i, name in enumerate(_SCALARS)}
_off = len(_SCALARS)
for _name, _size in _VECTORS:
    _IX[_name] = _off
    _off += _size
N_P = _off
PORTED = frozenset(_SCALARS) | {name for name, _ in _VECTORS}

RHO_A, RHO_B, G_DS, K_FS = _IX["rho_a"], _IX["rho_b"], _IX["g"], _IX["k_fs"]
VOL_P, PRUNE_MIN, K_WIN, EPS = _IX["volume_power"], _IX["prune_min_count"], _IX["k_win"], _IX["eps"]
SIGMA_MIN, K_E, MERGE_T, G0 = _IX["sigma_min"], _IX["k_e"], _IX["merge_threshold"], _IX["g0"]
U_MAX, DT, G_LEAK = _IX["u_arc_max"], _IX["dt"], _IX["g_leak"]
ALPHA_INIT, GAMMA, NU = _IX["alpha_init"], _IX["gamma"], _IX["nu"]
ALPHA_MIN, ALPHA_MAX, Z_SCALE = _IX["alpha_min"], _IX["alpha_max"], _IX["z_scale"]
X_SCALE = _IX["x_scale"]

# counters K[...]: the active-rule count first, then the reference's counters
ACTIVE, GROWN, PRUNED, MERGED, OVERFLOW, REPAIRS, PRUNE_KEPT, INTO_PARTNER, BAD_OBS = range(9)
COUNTERS = ("n_grown", "n_pruned", "n_merged", "n_overflow", "n_repairs")
# scalars S[...]
INT_E, MU, M2, N_ERR, U_LAST = range(5)
INFO = ("u_arc", "u_g", "n_rules", "case", "grew", "pruned", "merged")


def pack_params(k, nx, **params):
    """The float64 parameter vector of the kernel; reference defaults for what is not given."""
    unknown = set(params) - set(_ref.DEFAULTS)
    if unknown:
        raise ValueError(f"params {sorted(unknown)!r}: unknown, allowed {sorted(_ref.DEFAULTS)}")
    for name in set(params) - PORTED:
        if not np.all(np.asarray(params[name], float) == np.asarray(_ref.DEFAULTS[name], float)):
            raise ValueError(f"param {name}={params[name]!r}: not ported to the Numba peer "
                             f"(only its default {_ref.DEFAULTS[name]!r})")
    p = {**_ref.DEFAULTS, **params}
    out = np.zeros(N_P)
    for name in _SCALARS:
        out[_IX[name]] = float(np.asarray(p[name]))
    for name, size in _VECTORS:
        n = k if name == "z_scale" else nx if name == "x_scale" else size
        out[_IX[name]:_IX[name] + n] = np.broadcast_to(np.asarray(p[name], float), (n,))
    return out


# ---------------------------------------------------------------------- kernels
def _kernels():
    """Compile-on-first-call kernels (cached on disk)."""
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
        k = A.shape[0]
        for i in range(k):
            for j in range(i + 1, k):
                v = 0.5 * (A[i, j] + A[j, i])
                A[i, j] = v
                A[j, i] = v

    @jit
    def logsumexp(a, n):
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

    @jit
    def step(C, P, N, W, G, GL, A, S, K, X, p, fidx, cidx, local, prune, merge, distance,
             leak, agrad, e, edot, y, r, sat, rdot, rddot, info):
        """One step of the reference (docs/controller.md order); returns u, fills info."""
        R, k = C.shape[0], C.shape[1]
        n = W.shape[1]
        dt = p[DT]
        if not (np.isfinite(e) and np.isfinite(edot) and np.isfinite(y) and np.isfinite(r)
                and np.isfinite(rdot) and np.isfinite(rddot)):
            K[BAD_OBS] += 1                     # a non-finite sample is held
            info[0] = 0.0
            info[1] = -S[U_LAST]
            info[2] = K[ACTIVE]
            info[3] = -1
            info[4] = info[5] = info[6] = 0.0
            return S[U_LAST]
        # scratch (views of X, no allocation)
        m = X[0:R]
        lam = X[R:2 * R]
        logv = X[2 * R:3 * R + 1]
        o = 3 * R + 1
        psi = X[o:o + R * n]
        gpsi = X[o + R * n:o + 2 * R * n]
        o += 2 * R * n
        z = X[o:o + k]
        xe = X[o + k:o + k + n]
        pd = X[o + k + n:o + 2 * k + n]
        o += 2 * k + n
        L = X[o:o + k * k].reshape((k, k))
        T1 = X[o + k * k:o + 2 * k * k].reshape((k, k))
        T2 = X[o + 2 * k * k:o + 3 * k * k].reshape((k, k))
        T3 = X[o + 3 * k * k:o + 4 * k * k].reshape((k, k))
        sa = X[o + 4 * k * k:o + 4 * k * k + k]
        sb = X[o + 4 * k * k + k:o + 4 * k * k + 2 * k]
        drop = X[o + 4 * k * k + 2 * k:o + 4 * k * k + 2 * k + R]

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
        else:                                   # consequent inputs: named signals, scaled
            for a in range(cidx.shape[0]):
                f = cidx[a]
                raw = (e if f == 0 else edot if f == 1 else S[INT_E] if f == 2 else y if f == 3
                       else r if f == 4 else rdot if f == 5 else rddot)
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
                                if leak:        # g_law "leak": towards g0·I by g_leak·dt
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
                if agrad:   # alpha_law "gradient": s = u_ARC / α1 times the gain's signal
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
                            T1[a, b] = 1.0 / sg ** 2 if a == b else 0.0
                else:
                    for a in range(k):
                        for b in range(k):
                            T1[a, b] = p[K_FS] if a == b else 0.0
                vp = p[VOL_P]
                for i in range(na):
                    logv[i] *= vp
                logv[na] = vp * -chol_logdet(T1, L)
                ds = math.exp(logv[na] - logsumexp(logv, na + 1))   # logv is not read again
                if ds >= p[G_DS] and rising:
                    if na < R:
                        new_rule(C, P, N, W, G, GL, K, local, p, z, T1, win)
                        K[GROWN] += 1
                        grew = True
                        adapt = False
                    else:
                        K[OVERFLOW] += 1
            if adapt:                   # the winner adapts: running mean, exact Σ⁻¹ update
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
                        P[win, a, b] = (P[win, a, b] / (1.0 - a_)
                                        - (a_ / (1.0 - a_)) * (pd[a] * pd[b]) / den)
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
                        T1[a, b] = ((n_a * T1[a, b] + n_b * T2[a, b]) / tot
                                    + (n_a * n_b / tot ** 2) * (pd[a] * pd[b]))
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

    @jit
    def run_one(b, C, P, N, W, G, GL, A, S, K, X, p, fidx, cidx, local, prune, merge,
                distance, leak, agrad, e, edot, sat, scale, acc):
        """Trajectory b over the whole signal (e, edot scaled by scale[b])."""
        info = np.empty(7)
        s = scale[b]
        tot = 0.0
        for t in range(e.shape[0]):
            tot += step(C[b], P[b], N[b], W[b], G[b], GL[b], A[b], S[b], K[b], X[b], p,
                        fidx, cidx, local, prune, merge, distance, leak, agrad, e[t] * s,
                        edot[t] * s, 0.0, 0.0, sat[t], 0.0, 0.0, info)
        acc[b] = tot

    @jit
    def serial(C, P, N, W, G, GL, A, S, K, X, p, fidx, cidx, local, prune, merge,
               distance, leak, agrad, e, edot, sat, scale, acc):
        for b in range(C.shape[0]):
            run_one(b, C, P, N, W, G, GL, A, S, K, X, p, fidx, cidx, local, prune, merge,
                    distance, leak, agrad, e, edot, sat, scale, acc)

    @njit(cache=True, nogil=True, parallel=True)
    def parallel(C, P, N, W, G, GL, A, S, K, X, p, fidx, cidx, local, prune, merge,
                 distance, leak, agrad, e, edot, sat, scale, acc):
        for b in prange(C.shape[0]):
            run_one(b, C, P, N, W, G, GL, A, S, K, X, p, fidx, cidx, local, prune, merge,
                    distance, leak, agrad, e, edot, sat, scale, acc)

    return step, serial, parallel


_KERNELS = None


def kernels():
    """(step, run serial, run with prange); compiled on first use."""
    global _KERNELS
    if numba is None:
        raise ImportError("numba is not installed: pip install -e '.[bench]'")
    if _KERNELS is None:
        _KERNELS = _kernels()
    return _KERNELS


def scratch_size(R, k, n):
    return 3 * R + 1 + 2 * R * n + 2 * k + n + 4 * k * k + 2 * k + R


class NumbaController:
    """The reference controller in fixed arrays; `batch` independent trajectories."""

    def __init__(self, capacity, features=("e", "edot"), g_mode="global", prune=False,
                 merge=False, width_init="kfs", consequent_inputs=None, g_law="paper",
                 alpha_law="paper", batch=1, **params):
        features = tuple(features)
        if int(capacity) < 1:
            raise ValueError(f"capacity={capacity!r}: must be an int >= 1")
        if not features or any(f not in FEATURES for f in features) \
                or len(set(features)) != len(features):
            raise ValueError(f"features={features!r}: distinct names from {FEATURES}")
        if g_mode not in ("global", "local"):
            raise ValueError(f"g_mode={g_mode!r}: must be 'global' or 'local'")
        if width_init not in ("kfs", "distance"):
            raise ValueError(f"width_init={width_init!r}: must be 'kfs' or 'distance'")
        if consequent_inputs is not None:
            consequent_inputs = tuple(consequent_inputs)
            if any(c not in _ref.CONSEQUENT_INPUTS for c in consequent_inputs):
                raise ValueError(f"consequent_inputs={consequent_inputs!r}: names from "
                                 f"{_ref.CONSEQUENT_INPUTS}")
        if g_law not in ("paper", "leak"):
            raise ValueError(f"g_law={g_law!r}: must be 'paper' or 'leak'")
        if alpha_law not in ("paper", "gradient"):
            raise ValueError(f"alpha_law={alpha_law!r}: must be 'paper' or 'gradient'")
        R, k, B = int(capacity), len(features), int(batch)
        ci = () if consequent_inputs is None else consequent_inputs
        n = 1 + (len(ci) if consequent_inputs is not None else k)
        self.capacity, self.features, self.g_mode, self.batch = R, features, g_mode, B
        self.p = pack_params(k, n - 1, **params)
        self.fidx = np.array([FEATURES.index(f) for f in features], np.int64)
        self.cidx = np.array([_ref.CONSEQUENT_INPUTS.index(c) for c in ci], np.int64)
        self.opts = (g_mode == "local", bool(prune), bool(merge), width_init == "distance",
                     g_law == "leak", alpha_law == "gradient")
        local = self.opts[0]
        self.C = np.zeros((B, R, k))
        self.P = np.zeros((B, R, k, k))
        self.N = np.zeros((B, R))
        self.W = np.zeros((B, R, n))
        self.G = np.zeros((B, 1, 1) if local else (B, R * n, R * n))
        self.GL = np.zeros((B, R, n, n) if local else (B, 1, 1, 1))
        self.A = np.tile(self.p[ALPHA_INIT:ALPHA_INIT + 3], (B, 1))
        self.S = np.zeros((B, 5))
        self.K = np.zeros((B, 9), np.int64)
        self.X = np.zeros((B, scratch_size(R, k, n)))
        self._info = np.zeros(7)

    def _arrays(self):
        return (self.C, self.P, self.N, self.W, self.G, self.GL, self.A, self.S, self.K, self.X)

    def copy(self):
        new = object.__new__(NumbaController)
        new.__dict__.update(self.__dict__)
        for name in ("C", "P", "N", "W", "G", "GL", "A", "S", "K", "X", "_info"):
            setattr(new, name, getattr(self, name).copy())
        return new

    def _call_opts(self):
        return (self.p, self.fidx, self.cidx, *self.opts)

    def step(self, e, edot, y=0.0, r=0.0, saturated=False, rdot=0.0, rddot=0.0, b=0):
        """One step of trajectory b; (u, info) as `RefController.step`."""
        st = kernels()[0]
        arrays = tuple(a[b] for a in self._arrays())
        u = st(*arrays, *self._call_opts(), float(e), float(edot), float(y), float(r),
               bool(saturated), float(rdot), float(rddot), self._info)
        i = self._info
        return u, dict(u_arc=i[0], u_g=i[1], n_rules=int(i[2]), case=int(i[3]),
                       grew=bool(i[4]), pruned=bool(i[5]), merged=bool(i[6]))

    def run(self, e, edot, saturated, scale=None, parallel=False):
        """Step every trajectory over the signal in one compiled call; returns Σ_t u per
        trajectory. `parallel`: prange over the batch (numba.set_num_threads sets threads)."""
        _, serial, par = kernels()
        scale = np.ones(self.batch) if scale is None else np.asarray(scale, float)
        acc = np.zeros(self.batch)
        (par if parallel else serial)(*self._arrays(), *self._call_opts(),
                                      np.asarray(e, float), np.asarray(edot, float),
                                      np.asarray(saturated, np.bool_), scale, acc)
        return acc

    # ------------------------------------------------------------ read-out
    def n_rules(self, b=0):
        return int(self.K[b, ACTIVE])

    def counters(self, b=0):
        return {name: int(self.K[b, i]) for name, i in
                zip(COUNTERS, (GROWN, PRUNED, MERGED, OVERFLOW, REPAIRS))}

    def diagnostics(self, b=0):
        return dict(n_prune_kept=int(self.K[b, PRUNE_KEPT]), n_bad_obs=int(self.K[b, BAD_OBS]),
                    n_merge_into_partner=int(self.K[b, INTO_PARTNER]))

    def rules(self, b=0):
        """(centres, precisions, counts, ω) of the active rules, in list order."""
        na = self.n_rules(b)
        return self.C[b, :na], self.P[b, :na], self.N[b, :na], self.W[b, :na]

    def global_G(self, b=0):
        na, n = self.n_rules(b), self.W.shape[2]
        return self.G[b, :na * n, :na * n]

    def local_G(self, b=0):
        return self.GL[b, :self.n_rules(b)]

    def alpha(self, b=0):
        return self.A[b]

    def int_e(self, b=0):
        return float(self.S[b, INT_E])


__all__ = ["NumbaController", "PORTED", "pack_params", "kernels", "numba"]
