"""The padded JAX G-controller agrees step by step with the list-based NumPy one.

Each scripted scenario (tests/scripted_inputs.py) runs through the JAX controller
in one jitted `lax.scan` and through `RefController` step by step, in both G
modes. Every step must give the same u (1e-9) and the same discrete info; at a few
checkpoints and at the end the active rules (matched by centre), their G blocks,
α, ∫e and the counters must agree too.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gcjax.numpy_reference import RefController, _logdet_prec
from scripted_inputs import T, coverage, scenarios

SCENARIOS = {s.name: s for s in scenarios()}
MODES = ("global", "local")
CHECKPOINTS = (150, 600, 1200, 1800, T - 1)
TOL = dict(rtol=1e-9, atol=1e-9)
DISCRETE = ("case", "n_rules", "grew", "pruned", "merged", "rising")
# step 7's error statistics: JAX state field -> reference attribute
TREND = {"err_n": "n_err", "err_mean": "mu", "err_m2": "m2", "err_prev": "level"}
COUNTERS = ("n_grown", "n_pruned", "n_merged", "n_overflow", "n_repairs")


# --------------------------------------------------------------- reference only
@pytest.fixture(scope="module")
def reference_runs():
    """Reference runs with snapshots at the checkpoints, per (scenario, mode)."""
    cache = {}

    def get(name, mode):
        if (name, mode) not in cache:
            cache[name, mode] = _run_reference_with_snapshots(SCENARIOS[name], mode)
        return cache[name, mode]

    return get


def _snapshot(ctrl):
    return dict(
        rules=[
            (
                r.center.copy(),
                r.prec.copy(),
                r.count,
                r.omega.copy(),
                None if r.G is None else r.G.copy(),
            )
            for r in ctrl.rules
        ],
        G=None if ctrl.G is None else ctrl.G.copy(),
        alpha=ctrl.alpha.copy(),
        int_e=ctrl.int_e,
        counters=ctrl.counters(),
    )


def _run_reference_with_snapshots(scn, mode, steps=None, ctrl=None):
    spec = {**scn.spec, "g_mode": mode}
    ctrl = RefController(**spec, **scn.params) if ctrl is None else ctrl
    inp = scn.inputs
    steps = range(T) if steps is None else steps
    us, infos, snaps = [], [], {}
    for t in steps:
        u, info = ctrl.step(
            inp["e"][t], inp["edot"][t], inp["y"][t], inp["r"][t], inp["saturated"][t]
        )
        us.append(u)
        infos.append({**info, **{f: getattr(ctrl, a) for f, a in TREND.items()}})
        if t in CHECKPOINTS:
            snaps[t] = _snapshot(ctrl)
    info = {k: np.array([i[k] for i in infos]) for k in infos[0]}
    return ctrl, np.array(us), info, snaps


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_scenario_coverage(name, reference_runs):
    """Each scenario still triggers what it was built for (in both G modes)."""
    scn = SCENARIOS[name]
    assert all(len(v) == T for v in scn.inputs.values()) and T >= 2000
    assert scn.inputs["saturated"].any()
    for mode in MODES:
        ctrl, _, info, _ = reference_runs(name, mode)
        cov = coverage(ctrl, info)
        missing = [key for key in scn.expect if cov[key] == 0]
        assert not missing, f"{name}/{mode}: no {missing} in {cov}"


def test_scenarios_cover_everything(reference_runs):
    """Together the scenarios hit all four cases, growth, overflow at capacity 3,
    pruning and merging."""
    total = {}
    for name in SCENARIOS:
        ctrl, _, info, _ = reference_runs(name, "global")
        for key, val in coverage(ctrl, info).items():
            total[key] = total.get(key, 0) + val
    for key in ("case1", "case2", "case3", "case4", "grown", "overflow", "pruned", "merged"):
        assert total[key] > 0, (key, total)
    small = [s.name for s in SCENARIOS.values() if s.spec["capacity"] <= 3]
    assert small
    ctrl, _, info, _ = reference_runs(small[0], "global")
    assert coverage(ctrl, info)["overflow"] > 0


def test_reference_adapt_is_exact_inverse():
    """The rank-one precision update is the inverse of (1-a)Σ + a d dᵀ."""
    ctrl = RefController(4, rho_a=0.0, rho_b=1.0)  # every later sample adapts
    ctrl.step(0.1, 0.2)
    rule = ctrl.rules[0]
    prec0, c0 = rule.prec.copy(), rule.center.copy()
    ctrl.step(0.3, -0.1)
    z = np.array([0.3, -0.1])
    a = 0.5
    c1 = c0 + a * (z - c0)
    d = z - c1
    cov = (1 - a) * np.linalg.inv(prec0) + a * np.outer(d, d)
    np.testing.assert_allclose(rule.center, c1, rtol=1e-12)
    np.testing.assert_allclose(rule.prec, np.linalg.inv(cov), rtol=1e-10)
    assert rule.count == 2.0


def test_reference_shrink_meets_vmax():
    """Case III shrinks the winner to V <= V_max with the fewest k_win steps."""
    ctrl = RefController(4, rho_a=0.5, rho_b=0.01, k_win=1.1)
    ctrl.step(0.0, 0.0)
    logv0 = -_logdet_prec(ctrl.rules[0].prec)
    _, info = ctrl.step(0.0, 0.0)
    assert info["case"] == 3
    logv1 = -_logdet_prec(ctrl.rules[0].prec)
    log_vmax = math.log(0.01) + logv0
    assert logv1 <= log_vmax + 1e-12
    assert logv1 + 2 * math.log(1.1) > log_vmax


def test_reference_g_stays_spd(reference_runs):
    ctrl, _, _, _ = reference_runs("levels", "global")
    G = ctrl.G
    np.testing.assert_array_equal(G, G.T)
    assert np.linalg.eigvalsh(G).min() > 0


# ------------------------------------------------------------------ JAX side
@pytest.fixture(scope="module")
def gcjax():
    import gcjax as mod

    return mod


@pytest.fixture(scope="module")
def jax_runner(gcjax):
    """Build (once per spec) a jitted scan over a whole sequence."""
    built = {}

    def get(spec_kwargs):
        key = tuple(sorted((k, v) for k, v in spec_kwargs.items()))
        if key not in built:
            spec = gcjax.GSpec(**spec_kwargs)
            ctrl = gcjax.g_controller(spec)

            @jax.jit
            def run(state, params, xs):
                def body(state, x):
                    obs = gcjax.make_obs(x["e"], x["edot"], x["y"], x["r"], x["saturated"])
                    state, u, info = ctrl.update(state, obs, params)
                    return state, (u, info, state)

                return jax.lax.scan(body, state, xs)

            built[key] = (spec, ctrl, run)
        return built[key]

    return get


def _xs(inputs, sl=slice(None)):
    return {k: jnp.asarray(np.asarray(v)[sl]) for k, v in inputs.items()}


def _params(gcjax, spec, scn):
    params = gcjax.make_params(spec, **scn.params)
    for name, want in scn.params.items():
        got = np.asarray(getattr(params, name))
        np.testing.assert_allclose(
            got, np.broadcast_to(want, got.shape), rtol=0, err_msg=f"make_params changed {name}"
        )
    return params


def _state_at(states, t):
    return jax.tree_util.tree_map(lambda a: np.asarray(a[t]), states)


def _first_bad(a, b, tol):
    bad = ~np.isclose(a, b, rtol=tol["rtol"], atol=tol["atol"]) if tol else a != b
    return int(np.flatnonzero(bad)[0]) if bad.any() else None


def _compare_steps(u_j, info_j, u_r, info_r, label, offset=0):
    t = _first_bad(np.asarray(u_j), u_r, TOL)
    for key in DISCRETE:
        tk = _first_bad(np.asarray(info_j[key]).astype(info_r[key].dtype), info_r[key], None)
        if tk is not None and (t is None or tk < t):
            t = tk
    if t is None:
        np.testing.assert_allclose(np.asarray(info_j["u_arc"]), info_r["u_arc"], **TOL)
        np.testing.assert_allclose(np.asarray(info_j["u_g"]), info_r["u_g"], **TOL)
        return
    lo = max(t - 2, 0)
    rows = {
        k: (np.asarray(info_j[k])[lo : t + 1].tolist(), info_r[k][lo : t + 1].tolist())
        for k in ("u_arc", "u_g") + DISCRETE
    }
    pytest.fail(
        f"{label}: first disagreement at step {t + offset}: u jax "
        f"{float(u_j[t])!r} ref {u_r[t]!r}; (jax, ref) from step {lo + offset}: {rows}"
    )


def _compare_state(st, snap, params, spec, label):
    """Active slots of JAX state `st` vs a reference snapshot."""
    active = np.flatnonzero(st.active)
    rules = snap["rules"]
    assert len(active) == len(rules), f"{label}: {len(active)} vs {len(rules)} rules"
    order = []
    for center, prec, count, omega, G in rules:
        dist = np.linalg.norm(st.center[active] - center, axis=1)
        slot = int(active[np.argmin(dist)])
        assert slot not in order, f"{label}: two rules match slot {slot}"
        order.append(slot)
        np.testing.assert_allclose(st.center[slot], center, **TOL, err_msg=f"{label} center")
        np.testing.assert_allclose(
            st.prec[slot], prec, rtol=1e-8, atol=1e-9, err_msg=f"{label} prec"
        )
        np.testing.assert_allclose(st.count[slot], count, rtol=0, err_msg=f"{label} count")
        np.testing.assert_allclose(st.omega[slot], omega, **TOL, err_msg=f"{label} omega")
        if G is not None:
            np.testing.assert_allclose(st.G[slot], G, **TOL, err_msg=f"{label} G block")
    n = st.omega.shape[1]
    if snap["G"] is not None:
        idx = (
            np.concatenate([np.arange(s * n, (s + 1) * n) for s in order])
            if order
            else np.zeros(0, int)
        )
        np.testing.assert_allclose(st.G[np.ix_(idx, idx)], snap["G"], **TOL, err_msg=f"{label} G")
    np.testing.assert_allclose(st.alpha, snap["alpha"], **TOL, err_msg=f"{label} alpha")
    np.testing.assert_allclose(st.int_e, snap["int_e"], **TOL, err_msg=f"{label} int_e")
    got = {c: int(getattr(st, c)) for c in COUNTERS}
    assert got == snap["counters"], f"{label}: counters {got} vs {snap['counters']}"
    _check_free_slots(st, params, spec, label)


def _check_free_slots(st, params, spec, label):
    """Free slots are the canonical empty slot of docs/controller.md."""
    free = np.flatnonzero(~st.active)
    k, n = st.center.shape[1], st.omega.shape[1]
    g0, k_fs = float(params.g0), float(params.k_fs)
    for s in free:
        assert st.count[s] == 0 and not st.center[s].any() and not st.omega[s].any(), label
        np.testing.assert_array_equal(st.prec[s], k_fs * np.eye(k), err_msg=f"{label} free prec")
        if spec.g_mode == "global":
            rows = st.G[s * n : (s + 1) * n]
            want = np.zeros_like(rows)
            want[:, s * n : (s + 1) * n] = g0 * np.eye(n)
            np.testing.assert_array_equal(rows, want, err_msg=f"{label} free G rows")
        else:
            np.testing.assert_array_equal(st.G[s], g0 * np.eye(n), err_msg=f"{label} free G")


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_agreement(name, mode, gcjax, jax_runner, reference_runs):
    scn = SCENARIOS[name]
    spec, ctrl, run = jax_runner({**scn.spec, "g_mode": mode})
    params = _params(gcjax, spec, scn)
    _, (u_j, info_j, states) = run(ctrl.init(params), params, _xs(scn.inputs))
    _, u_r, info_r, snaps = reference_runs(name, mode)
    label = f"{name}/{mode}"
    assert set(gcjax.INFO_KEYS) <= set(info_j), sorted(info_j)
    _compare_steps(u_j, info_j, u_r, info_r, label)
    _compare_trend(states, info_r, label)
    for t in CHECKPOINTS:
        _compare_state(_state_at(states, t), snaps[t], params, spec, f"{label}@{t}")


def _compare_trend(states, info_r, label):
    """Step 7's Welford statistics and level μ + σ² agree at every step (the `rising`
    flag is compared with the discrete info)."""
    for field in TREND:
        t = _first_bad(np.asarray(getattr(states, field)), info_r[field], TOL)
        assert t is None, (
            f"{label}: {field} first differs at step {t}: jax "
            f"{float(getattr(states, field)[t])!r} ref {info_r[field][t]!r}"
        )


@pytest.mark.parametrize("mode", MODES)
def test_agreement_after_planted_nan(mode, gcjax, jax_runner):
    """NaNs planted in Σ⁻¹, ω and G half-way are repaired alike (3 repairs) and
    the two controllers still agree afterwards (the rest of the run, then the
    first half again, so the compiled scan is reused)."""
    scn = SCENARIOS["overflow"]
    half = T // 2
    spec, ctrl, run = jax_runner({**scn.spec, "g_mode": mode})
    params = _params(gcjax, spec, scn)
    _, (_, _, states) = run(ctrl.init(params), params, _xs(scn.inputs))
    st = jax.tree_util.tree_map(lambda a: a[half - 1], states)
    ref = _run_reference_with_snapshots(scn, mode, steps=range(half))[0]
    assert len(ref.rules) >= 2
    active = np.flatnonzero(np.asarray(st.active))
    centers = np.asarray(st.center)[active]
    slots = [int(active[np.argmin(np.linalg.norm(centers - r.center, axis=1))]) for r in ref.rules]
    nan = jnp.nan
    st = st._replace(prec=st.prec.at[slots[0]].set(nan), omega=st.omega.at[slots[1], 0].set(nan))
    ref.rules[0].prec = np.full_like(ref.rules[0].prec, np.nan)
    ref.rules[1].omega[0] = np.nan
    if mode == "global":
        st = st._replace(G=st.G.at[0, 1].set(nan))
        ref.G[0, 1] = np.nan
    else:
        st = st._replace(G=st.G.at[slots[1], 0, 1].set(nan))
        ref.rules[1].G[0, 1] = np.nan
    repairs0 = ref.n_repairs
    rolled = scn._replace(inputs={k: np.roll(v, -half) for k, v in scn.inputs.items()})
    _, (u_j, info_j, states) = run(st, params, _xs(rolled.inputs))
    _, u_r, info_r, snaps = _run_reference_with_snapshots(rolled, mode, range(T), ref)
    assert ref.n_repairs == repairs0 + 3
    assert int(states.n_repairs[0]) == repairs0 + 3
    _compare_steps(u_j, info_j, u_r, info_r, f"nan/{mode}", offset=half)
    _compare_state(_state_at(states, T - 1), snaps[T - 1], params, spec, f"nan/{mode}@end")
