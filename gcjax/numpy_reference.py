"""A plain NumPy (float64) G-controller, written from docs/controller.md alone.

It keeps the rules in a Python list (append on grow, delete on prune/merge) and
the global G as a matrix that gains and loses blocks with them, so that it shares
no structure with the padded JAX controller in `gcjax`; the agreement tests
compare the two step by step. It is also the speed baseline of `python -m sweeps
bench`. It lives in the package (not in tests/) so the bench runs from an installed
wheel.

Step numbers in the comments refer to "One step, in order" in docs/controller.md.
"""

import math
from collections.abc import Sequence

import numpy as np

FEATURES = ("e", "edot", "int_e", "y", "r")
CONSEQUENT_INPUTS = FEATURES + ("rdot", "rddot")

#: Defaults of this reference only (the tests pass every value explicitly).
DEFAULTS = dict(
    rho_a=0.9,
    rho_b=0.01,
    g=0.5,
    k_fs=10.0,
    volume_power=0.5,
    prune_min_count=50.0,
    prune_utility=1.0,
    k_win=1.1,
    eps=0.5,
    sigma_min=1e-2,
    k_e=1e-3,
    merge_threshold=0.8,
    g0=10.0,
    alpha_init=(1e-2, 1e-3, 0.0),
    gamma=(1.0, 0.1, 0.0),
    nu=(0.0, 0.0, 0.0),
    alpha_min=(1e-3, 0.0, 0.0),
    alpha_max=(10.0, 1.0, 1.0),
    u_arc_max=10.0,
    z_scale=1.0,
    dt=1e-3,
    x_scale=1.0,
    g_leak=0.0,
    omega_sat_leak=0.0,
    omega_leak=0.0,
)
_VECTOR3 = ("alpha_init", "gamma", "nu", "alpha_min", "alpha_max")


class Rule:
    """One fuzzy rule: centre Θ, precision Σ⁻¹, population N, consequents ω, the step
    it was created at (`born`).

    `G` is the rule's own n×n block in local mode (None in global mode).
    """

    __slots__ = ("center", "prec", "count", "omega", "G", "born")

    def __init__(self, center, prec, count, omega, G=None, born=0):
        self.born = int(born)
        self.center = np.array(center, dtype=float)
        self.prec = np.array(prec, dtype=float)
        self.count = float(count)
        self.omega = np.array(omega, dtype=float)
        self.G = None if G is None else np.array(G, dtype=float)

    def __repr__(self):
        return (
            f"Rule(center={self.center}, count={self.count}, "
            f"prec={self.prec.tolist()}, omega={self.omega})"
        )


def _sym(a):
    return 0.5 * (a + a.T)


def _logdet_prec(prec):
    """log det Σ⁻¹ through Cholesky; None when the factor is not finite."""
    try:
        L = np.linalg.cholesky(prec)
    except np.linalg.LinAlgError:
        return None
    diag = np.diag(L)
    if not np.all(np.isfinite(L)) or not np.all(diag > 0):
        return None
    return 2.0 * float(np.sum(np.log(diag)))


def _logsumexp(a):
    a = np.asarray(a, dtype=float)
    top = np.max(a)
    return float(top + np.log(np.sum(np.exp(a - top))))


def check_options(
    capacity: int,
    features: Sequence[str],
    g_mode: str,
    width_init: str,
    consequent_inputs: Sequence[str] | None,
    g_law: str,
    alpha_law: str,
    alpha_leak: str = "sigma",
    learn: Sequence[str] = ("consequents", "alpha", "structure"),
) -> tuple[tuple[str, ...], tuple[str, ...] | None, tuple[str, ...]]:
    """One line per bad option (the Numba peer checks its options here too); returns
    (features, consequent_inputs, learn) as tuples."""
    if int(capacity) < 1:
        raise ValueError(f"capacity={capacity!r}: must be an int >= 1")
    features = tuple(features)
    if (
        not features
        or any(f not in FEATURES for f in features)
        or len(set(features)) != len(features)
    ):
        raise ValueError(f"features={features!r}: distinct names from {FEATURES}")
    if g_mode not in ("global", "local"):
        raise ValueError(f"g_mode={g_mode!r}: must be 'global' or 'local'")
    if width_init not in ("kfs", "distance"):
        raise ValueError(f"width_init={width_init!r}: must be 'kfs' or 'distance'")
    if consequent_inputs is not None:
        consequent_inputs = tuple(consequent_inputs)
        if any(c not in CONSEQUENT_INPUTS for c in consequent_inputs):
            raise ValueError(
                f"consequent_inputs={consequent_inputs!r}: names from {CONSEQUENT_INPUTS}"
            )
    if g_law not in ("paper", "leak"):
        raise ValueError(f"g_law={g_law!r}: must be 'paper' or 'leak'")
    if alpha_law not in ("paper", "gradient"):
        raise ValueError(f"alpha_law={alpha_law!r}: must be 'paper' or 'gradient'")
    if alpha_leak not in ("sigma", "emod"):
        raise ValueError(f"alpha_leak={alpha_leak!r}: must be 'sigma' or 'emod'")
    learn = tuple(learn)
    if any(part not in ("consequents", "alpha", "structure") for part in learn):
        raise ValueError(f"learn={learn!r}: names from consequents, alpha, structure")
    return features, consequent_inputs, learn


class RefController:
    """List-based G-controller. `step(e, edot, y, r, saturated) -> (u, info)`.

    Attributes: `rules` (list of Rule), `G` (global mode, (len(rules)·n)²),
    `alpha` (3,), `int_e`, the counters `n_grown, n_pruned, n_merged,
    n_overflow, n_repairs`, the Welford error statistics `n_err, mu, m2`, and
    the diagnostics `n_prune_kept` (prunes where every rule was a candidate) and
    `n_merge_into_partner` (merges whose partner outnumbered the winner).
    """

    def __init__(
        self,
        capacity,
        features=("e", "edot"),
        g_mode="global",
        prune=False,
        merge=False,
        width_init="kfs",
        consequent_inputs=None,
        g_law="paper",
        alpha_law="paper",
        alpha_leak="sigma",
        learn=("consequents", "alpha", "structure"),
        **params,
    ):
        features, consequent_inputs, learn = check_options(
            capacity,
            features,
            g_mode,
            width_init,
            consequent_inputs,
            g_law,
            alpha_law,
            alpha_leak,
            learn,
        )
        unknown = set(params) - set(DEFAULTS)
        if unknown:
            raise ValueError(f"params {sorted(unknown)!r}: unknown, allowed {sorted(DEFAULTS)}")
        self.capacity = int(capacity)
        self.features = features
        self.g_mode = g_mode
        self.prune = bool(prune)
        self.merge = bool(merge)
        self.width_init = width_init
        self.consequent_inputs = consequent_inputs
        self.g_law = g_law
        self.alpha_law = alpha_law
        self.alpha_leak = alpha_leak
        self.learn = set(learn)
        self.k = len(features)
        self.n = 1 + (self.k if consequent_inputs is None else len(consequent_inputs))
        self.p = p = self._params(params)
        self._feature_index = [FEATURES.index(f) for f in features]
        self._reset_state(p)

    def _params(self, params):
        """DEFAULTS updated by `params`: the 3-vectors and the two scales as arrays,
        every other entry a float."""
        p = {**DEFAULTS, **params}
        for name in _VECTOR3:
            p[name] = np.broadcast_to(np.asarray(p[name], dtype=float), (3,)).copy()
        p["z_scale"] = np.broadcast_to(np.asarray(p["z_scale"], dtype=float), (self.k,)).copy()
        p["x_scale"] = np.broadcast_to(np.asarray(p["x_scale"], dtype=float), (self.n - 1,)).copy()
        for name, v in p.items():
            if name not in _VECTOR3 and name not in ("z_scale", "x_scale"):
                p[name] = float(np.asarray(v))
        return p

    def _reset_state(self, p):
        """The empty controller: no rule, α at α_init, zero integral, counters and
        error statistics."""
        self.rules = []
        self.G = np.zeros((0, 0)) if self.g_mode == "global" else None
        self.alpha = p["alpha_init"].copy()
        self.int_e = 0.0
        self.n_err = 0
        self.mu = 0.0
        self.m2 = 0.0
        self.level = 0.0  # μ_n + σ²_n of the last step
        self.n_grown = self.n_pruned = self.n_merged = 0
        self.n_overflow = self.n_repairs = 0
        self.n_bad_obs = 0
        self.n_steps = 0  # steps taken (held steps do not count)
        self.u_last = 0.0
        self.n_prune_kept = 0  # diagnostic: prunes that had to keep the best rule
        self.n_merge_into_partner = 0  # diagnostic: merges kept in the partner's slot

    # ----------------------------------------------------------------- helpers
    def counters(self) -> dict[str, int]:
        return dict(
            n_grown=self.n_grown,
            n_pruned=self.n_pruned,
            n_merged=self.n_merged,
            n_overflow=self.n_overflow,
            n_repairs=self.n_repairs,
        )

    def _new_rule(self, center, prec, omega):
        """Append a rule; its G rows/columns are zero with diagonal block g0·I."""
        n, g0 = self.n, self.p["g0"]
        if self.g_mode == "global":
            size = self.G.shape[0]
            G = np.zeros((size + n, size + n))
            G[:size, :size] = self.G
            G[size:, size:] = g0 * np.eye(n)
            self.G = G
            block = None
        else:
            block = g0 * np.eye(n)
        self.rules.append(Rule(center, prec, 1.0, omega, block, born=self.n_steps))

    def _delete(self, indices):
        """Remove rules (and their G rows/columns) by list index."""
        indices = sorted(set(indices))
        if self.g_mode == "global" and indices:
            n = self.n
            drop = np.concatenate([np.arange(i * n, (i + 1) * n) for i in indices])
            self.G = np.delete(np.delete(self.G, drop, axis=0), drop, axis=1)
        for i in reversed(indices):
            del self.rules[i]

    def _logvols(self):
        """log V_i = -log det Σ_i⁻¹ of every rule (NaN where Cholesky fails)."""
        if not self.rules:
            return np.zeros(0)
        try:
            L = np.linalg.cholesky(np.array([r.prec for r in self.rules]))
            diag = np.diagonal(L, axis1=1, axis2=2)
            if np.all(np.isfinite(L)) and np.all(diag > 0):
                return -2.0 * np.sum(np.log(diag), axis=1)
        except np.linalg.LinAlgError:
            pass
        logdets = [_logdet_prec(r.prec) for r in self.rules]
        return np.array([np.nan if ld is None else -ld for ld in logdets])

    # ------------------------------------------------------------------ steps
    def _repair(self):
        """Step 0; returns the (repaired) rules' log volumes."""
        k, n = self.k, self.n
        logv = self._logvols()
        for i, rule in enumerate(self.rules):
            if not np.isfinite(logv[i]):
                rule.prec = self.p["k_fs"] * np.eye(k)
                logv[i] = -_logdet_prec(rule.prec)
                self.n_repairs += 1
            if not np.all(np.isfinite(rule.omega)):
                rule.omega = np.zeros(n)
                self.n_repairs += 1
        g0 = self.p["g0"]
        if self.g_mode == "global":
            if not np.all(np.isfinite(self.G)):
                self.G = g0 * np.eye(self.G.shape[0])
                self.n_repairs += 1
        elif any(not np.all(np.isfinite(r.G)) for r in self.rules):
            for rule in self.rules:
                rule.G = g0 * np.eye(n)
            self.n_repairs += 1
        return logv

    def _features(self, e, edot, y, r):
        raw = np.array([e, edot, self.int_e, y, r])[self._feature_index]
        return np.clip(raw / self.p["z_scale"], -1.0, 1.0)

    def _consequent_input(self, z, e, edot, y, r, rdot, rddot):
        """x of x_e = [1, x]: z itself, or the named signals scaled and clipped."""
        if self.consequent_inputs is None:
            return z
        named = dict(e=e, edot=edot, int_e=self.int_e, y=y, r=r, rdot=rdot, rddot=rddot)
        raw = np.array([named[c] for c in self.consequent_inputs])
        return np.clip(raw / self.p["x_scale"], -1.0, 1.0)

    def _leak(self, G):
        """g_law = "leak": G pulled towards g0·I by the fraction g_leak·dt."""
        if self.g_law != "leak":
            return G
        c = self.p["g_leak"] * self.p["dt"]
        return (1.0 - c) * G + c * self.p["g0"] * np.eye(G.shape[0])

    def _adapt_consequents(self, lam, xe, u_arc):
        dt = self.p["dt"]
        if self.g_mode == "global":
            psi = np.outer(lam, xe).ravel()
            Gpsi = self.G @ psi
            G = self.G - dt * np.outer(Gpsi, Gpsi) / (1.0 + dt * (psi @ Gpsi))
            step = dt * (G @ psi) * u_arc
            self.G = self._leak(_sym(G))
            for i, rule in enumerate(self.rules):
                rule.omega = rule.omega - step[i * self.n : (i + 1) * self.n]
        else:
            for li, rule in zip(lam, self.rules):
                psi = li * xe
                Gpsi = rule.G @ psi
                G = rule.G - dt * np.outer(Gpsi, Gpsi) / (1.0 + dt * (psi @ Gpsi))
                rule.omega = rule.omega - dt * (G @ psi) * u_arc
                rule.G = self._leak(_sym(G))

    def _error_trend(self, u_arc):
        """Welford over ε = |u_ARC|; True when μ + σ² rose this step."""
        before = self.mu + (self.m2 / self.n_err if self.n_err else 0.0)
        eps_n = abs(u_arc)
        self.n_err += 1
        delta = eps_n - self.mu
        self.mu += delta / self.n_err
        self.m2 += delta * (eps_n - self.mu)
        self.level = self.mu + self.m2 / self.n_err
        return self.level - before > 0.0

    def _new_width(self, z, center_win):
        k, p = self.k, self.p
        if self.width_init == "kfs":
            return p["k_fs"] * np.eye(k)
        sigma = np.abs(z - center_win) / math.sqrt(math.log(1.0 / p["eps"]))
        sigma = np.maximum(sigma, p["sigma_min"])
        return np.diag(1.0 / sigma**2)

    def _structure(self, z, m, logv, rising):
        """Step 8: first rule, or winner + vigilance. Returns (case, grew, win)."""
        p, k = self.p, self.k
        if not self.rules:
            self._new_rule(z, p["k_fs"] * np.eye(k), np.zeros(self.n))
            self.n_grown += 1
            return 0, True, None
        counts = np.array([r.count for r in self.rules])
        log_post = -0.5 * (math.log(2 * math.pi) + logv) - m + np.log(counts / counts.sum())
        w = int(np.argmax(log_post))
        win = self.rules[w]
        r_win = math.exp(-m[w])
        log_vmax = math.log(p["rho_b"]) + _logsumexp(logv)
        fires = r_win >= p["rho_a"]
        small = logv[w] <= log_vmax
        case = (1 if small else 3) if fires else (4 if small else 2)
        if case == 3:
            steps = math.ceil((logv[w] - log_vmax) / (k * math.log(p["k_win"])))
            steps = min(max(steps, 1), 64)
            win.center = z.copy()
            win.prec = _sym(win.prec * p["k_win"] ** steps)
            win.count += 1.0
            return case, False, win
        if case == 2:
            prec_new = self._new_width(z, win.center)
            w_log = p["volume_power"] * np.append(logv, -_logdet_prec(prec_new))
            ds = math.exp(w_log[-1] - _logsumexp(w_log))
            if ds >= p["g"] and rising:
                if len(self.rules) < self.capacity:
                    self._new_rule(z, prec_new, win.omega.copy())
                    self.n_grown += 1
                    return case, True, win
                self.n_overflow += 1
        self._adapt_winner(win, z)
        return case, False, win

    @staticmethod
    def _adapt_winner(rule, z):
        a = 1.0 / (rule.count + 1.0)
        center = rule.center + a * (z - rule.center)
        d = z - center
        Pd = rule.prec @ d
        rule.prec = _sym(
            rule.prec / (1.0 - a) - (a / (1.0 - a)) * np.outer(Pd, Pd) / ((1.0 - a) + a * (d @ Pd))
        )
        rule.center = center
        rule.count += 1.0

    def _prune(self):
        if len(self.rules) < 2:
            return 0
        p = self.p
        w_log = p["volume_power"] * self._logvols()
        share = np.exp(w_log - _logsumexp(w_log))
        E = np.array([np.sum(np.abs(r.omega)) for r in self.rules]) * share
        counts = np.array([r.count for r in self.rules])
        # utility: the share of the steps since its creation that the rule won
        utility = np.array([r.count / (self.n_steps - r.born + 1) for r in self.rules])
        cand = (E <= p["k_e"]) & (counts >= p["prune_min_count"]) & (utility <= p["prune_utility"])
        if cand.all():
            cand[int(np.argmax(E))] = False
            self.n_prune_kept += 1
        drop = np.flatnonzero(cand).tolist()
        self._delete(drop)
        self.n_pruned += len(drop)
        return len(drop)

    def _merge(self, win):
        if win is None or len(self.rules) < 2 or not any(r is win for r in self.rules):
            return False
        a = next(i for i, r in enumerate(self.rules) if r is win)
        ra = self.rules[a]
        sig_a = np.sqrt(np.diag(np.linalg.inv(ra.prec)))
        best, best_s = None, -np.inf
        for b, rb in enumerate(self.rules):
            if b == a:
                continue
            sig_b = np.sqrt(np.diag(np.linalg.inv(rb.prec)))
            s = float(np.min(np.exp(-np.abs(ra.center - rb.center) - np.abs(sig_a - sig_b))))
            if s > best_s:
                best, best_s = b, s
        if best_s < self.p["merge_threshold"]:
            return False
        rb = self.rules[best]
        keep, free = (a, best) if ra.count >= rb.count else (best, a)
        self.n_merge_into_partner += keep != a
        na, nb = ra.count, rb.count
        tot = na + nb
        diff = ra.center - rb.center
        cov = (na * np.linalg.inv(ra.prec) + nb * np.linalg.inv(rb.prec)) / tot + (
            na * nb / tot**2
        ) * np.outer(diff, diff)
        merged = self.rules[keep]
        merged.center = (na * ra.center + nb * rb.center) / tot
        merged.omega = (na * ra.omega + nb * rb.omega) / tot
        merged.prec = _sym(np.linalg.inv(cov))
        merged.count = tot
        merged.born = min(ra.born, rb.born)
        self._delete([free])
        self.n_merged += 1
        return True

    def _infer(self, z, xe):
        """Step 3: (u_g, m, λ); (0, None, None) without rules."""
        if not self.rules:
            return 0.0, None, None
        centers = np.array([rule.center for rule in self.rules])
        precs = np.array([rule.prec for rule in self.rules])
        d = z - centers
        m = np.einsum("ri,rij,rj->r", d, precs, d)
        fire = np.exp(-m)
        total = fire.sum()
        lam = fire / total if total > 0 else np.zeros_like(fire)
        u_g = float(sum(li * (xe @ rule.omega) for li, rule in zip(lam, self.rules)))
        return u_g, m, lam

    def _adapt_alpha(self, e, edot, u_arc):
        """Step 6: the sliding gains' law, clipped to [alpha_min, alpha_max]."""
        p = self.p
        if self.alpha_law == "paper":
            drive = abs(u_arc)
        else:  # sliding variable s = u_ARC / α1 times each gain's own signal
            drive = (u_arc / self.alpha[0]) * np.array([e, edot, self.int_e])
        leak = p["nu"] * self.alpha  # sigma-modification
        if self.alpha_leak == "emod":  # e-modification: scaled by |u_ARC|
            leak = leak * abs(u_arc)
        self.alpha = np.clip(
            self.alpha + p["dt"] * p["gamma"] * (drive - leak), p["alpha_min"], p["alpha_max"]
        )

    def step(
        self,
        e: float,
        edot: float,
        y: float = 0.0,
        r: float = 0.0,
        saturated: bool = False,
        rdot: float = 0.0,
        rddot: float = 0.0,
    ) -> tuple[float, dict[str, float | int | bool]]:
        """One controller step (docs/controller.md order). Returns (u, info).

        A sample with a non-finite field is held: nothing changes but n_bad_obs,
        and the last output is returned again.
        """
        p = self.p
        e, edot, y, r = float(e), float(edot), float(y), float(r)
        rdot, rddot = float(rdot), float(rddot)
        if not all(math.isfinite(v) for v in (e, edot, y, r, rdot, rddot)):
            self.n_bad_obs += 1
            return self.u_last, dict(
                u_arc=0.0,
                u_g=-self.u_last,
                n_rules=len(self.rules),
                case=-1,
                grew=False,
                pruned=False,
                merged=False,
                rising=False,
            )
        sat = bool(saturated)
        logv = self._repair()  # 0
        if not sat:  # 1
            self.int_e += p["dt"] * e
        z = self._features(e, edot, y, r)  # 2
        xe = np.concatenate(([1.0], self._consequent_input(z, e, edot, y, r, rdot, rddot)))
        u_g, m, lam = self._infer(z, xe)  # 3
        a1, a2, a3 = self.alpha  # 4
        u_arc = float(
            np.clip(a1 * e + a2 * edot + a3 * self.int_e, -p["u_arc_max"], p["u_arc_max"])
        )
        u = u_arc - u_g
        self._learn(sat, lam, xe, e, edot, u_arc)  # 5, 6
        rising = self._error_trend(u_arc)  # 7
        case, grew, pruned, merged = self._evolve(z, m, logv, rising)  # 8-10
        info = dict(
            u_arc=u_arc,
            u_g=u_g,
            n_rules=len(self.rules),
            case=case,
            grew=grew,
            pruned=pruned,
            merged=merged,
            rising=rising,
        )
        self.u_last = u
        self.n_steps += 1
        return u, info

    def _learn(self, sat, lam, xe, e, edot, u_arc):
        """Steps 5-6: the consequents and α adapt on an unsaturated step; saturated, ω
        decays (omega_sat_leak, 0: frozen)."""
        p = self.p
        if not sat:
            if self.rules and "consequents" in self.learn:  # 5
                self._adapt_consequents(lam, xe, u_arc)
                for li, rule in zip(lam, self.rules):  # 5c: a rule that does not fire forgets
                    rule.omega = rule.omega * (1.0 - p["omega_leak"] * p["dt"] * (1.0 - li))
        elif self.rules and "consequents" in self.learn:
            for rule in self.rules:
                rule.omega = rule.omega * (1.0 - p["omega_sat_leak"] * p["dt"])
        if not sat:
            if "alpha" in self.learn:  # 6
                self._adapt_alpha(e, edot, u_arc)

    def _evolve(self, z, m, logv, rising):
        """Steps 8-10: grow or adapt the winner, prune, merge; (case, grew, pruned,
        merged). With the structure frozen the rules stay as they are (case -2)."""
        pruned = merged = False
        if self.rules and "structure" not in self.learn:
            return -2, False, pruned, merged
        case, grew, win = self._structure(z, m, logv, rising)  # 8
        if self.prune and not grew:  # 9
            pruned = self._prune() > 0
        if self.merge and not grew:  # 10
            merged = self._merge(win)
        return case, grew, pruned, merged

    def run(
        self,
        e: Sequence[float] | np.ndarray,
        edot: Sequence[float] | np.ndarray,
        saturated: Sequence[bool] | np.ndarray | None = None,
        y: Sequence[float] | np.ndarray | None = None,
        r: Sequence[float] | np.ndarray | None = None,
        rdot: Sequence[float] | np.ndarray | None = None,
        rddot: Sequence[float] | np.ndarray | None = None,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Step over whole sequences; returns (u[T], dict of info arrays)."""
        T = len(e)
        zeros = np.zeros(T)
        saturated = np.zeros(T, bool) if saturated is None else saturated
        y, r, rdot, rddot = (zeros if v is None else v for v in (y, r, rdot, rddot))
        us, infos = np.empty(T), []
        for t in range(T):
            us[t], info = self.step(e[t], edot[t], y[t], r[t], saturated[t], rdot[t], rddot[t])
            infos.append(info)
        keys = infos[0].keys() if infos else ()
        return us, {key: np.array([i[key] for i in infos]) for key in keys}
