"""Step-by-step agreement with the NumPy reference for the learning options.

Each case turns on one option the learning study uses (consequent inputs with the
reference's derivatives, the G leak, the sign-carrying α law with a leak,
the e-modification leak of either α law, every
`learn` subset, non-finite samples held) on scripted inputs whose ṙ and r̈ vary.
Every step must give the same u, u_ARC, u_g, case and rule count; at the end α,
∫e, the rules' ω and G and the counters must agree.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax.numpy_reference import DEFAULTS, RefController
from scripted_inputs import DT, T, chirp, levels

TOL = dict(rtol=1e-9, atol=1e-9)
BASE = dict(
    rho_a=0.9,
    rho_b=0.05,
    g=0.3,
    k_fs=2.0,
    g0=10.0,
    z_scale=(1.0, 0.5),
    gamma=(2.0, 0.5, 0.1),
    alpha_max=(5.0, 1.0, 1.0),
    u_arc_max=2.0,
    dt=DT,
)
FF = dict(consequent_inputs=("rdot", "rddot"))
CASES = {
    "feedforward": (dict(FF), dict(x_scale=(2.0, 4.0))),
    "e_edot_rdot": (dict(consequent_inputs=("e", "edot", "rdot")), dict(x_scale=(1.0, 0.5, 2.0))),
    "g_leak": (dict(FF, g_law="leak"), dict(x_scale=(2.0, 4.0), g_leak=20.0)),
    "omega_sat_leak": (
        dict(FF, g_law="leak"),
        dict(x_scale=(2.0, 4.0), g_leak=20.0, omega_sat_leak=5.0),
    ),
    "omega_leak": (
        dict(FF, g_law="leak"),
        dict(x_scale=(2.0, 4.0), g_leak=20.0, omega_leak=5.0, omega_sat_leak=5.0),
    ),
    "alpha_gradient_leak": (
        dict(alpha_law="gradient"),
        dict(
            nu=(0.5, 0.5, 0.5),
            gamma=(3.0, 1.0, 0.5),
            alpha_min=(0.3, 0.05, 0.0),
            alpha_init=(0.5, 0.1, 0.0),
        ),
    ),
    "alpha_paper_leak_floor": (
        dict(),
        dict(nu=(40.0, 40.0, 40.0), alpha_min=(0.5, 0.1, 0.0), alpha_init=(1.0, 0.3, 0.1)),
    ),
    "alpha_emod": (
        dict(FF, alpha_leak="emod"),
        dict(
            x_scale=(2.0, 4.0),
            nu=(2.0, 2.0, 2.0),
            alpha_min=(0.1, 0.0, 0.0),
            alpha_init=(1.0, 0.3, 0.1),
        ),
    ),
    "alpha_gradient_emod": (
        dict(alpha_law="gradient", alpha_leak="emod"),
        dict(
            nu=(3.0, 3.0, 3.0),
            gamma=(3.0, 1.0, 0.5),
            alpha_min=(0.3, 0.05, 0.0),
            alpha_init=(0.5, 0.1, 0.0),
        ),
    ),
    "frozen_consequents": (dict(FF, learn=("alpha", "structure")), dict(x_scale=(2.0, 4.0))),
    "frozen_alpha": (dict(learn=("consequents", "structure")), dict()),
    "frozen_structure": (dict(learn=("consequents", "alpha"), prune=True), dict()),
    "all_frozen": (dict(learn=()), dict(alpha_init=(0.8, 0.2, 0.3))),
    # consequents frozen at ω = 0: every rule's E is exactly 0 = k_e, a tie ERS prunes on
    "ers_tie_at_k_e": (
        dict(learn=("alpha", "structure"), prune=True),
        dict(k_e=0.0, prune_min_count=5.0, prune_utility=1.0),
    ),
    "prune_utility": (
        dict(FF, prune=True, merge=True),
        dict(
            x_scale=(2.0, 4.0),
            k_e=0.05,
            prune_min_count=20.0,
            prune_utility=0.3,
            merge_threshold=0.5,
        ),
    ),
}


def _inputs(seed=4):
    e, edot = levels(seed=seed)
    _, rdot = chirp(seed=seed + 1, amp=0.7)
    rddot = np.gradient(rdot, DT)
    sat = np.zeros(T, bool)
    sat[700:760] = True
    x = dict(
        e=e, edot=edot, y=np.zeros(T), r=np.cumsum(rdot) * DT, rdot=rdot, rddot=rddot, saturated=sat
    )
    for t, field in ((300, "e"), (301, "edot"), (900, "rdot"), (1400, "rddot"), (1401, "e")):
        x[field] = x[field].copy()
        x[field][t] = np.nan if t % 2 == 0 else np.inf
    return x


def _run_jax(spec, params, x):
    ctrl = gcjax.g_controller(spec)

    def body(state, xs):
        obs = gcjax.make_obs(
            xs["e"], xs["edot"], xs["y"], xs["r"], xs["saturated"], xs["rdot"], xs["rddot"]
        )
        state, u, info = ctrl.update(state, obs, params)
        return state, (u, info)

    xs = {k: jnp.asarray(v) for k, v in x.items()}
    return jax.jit(lambda s: jax.lax.scan(body, s, xs))(ctrl.init(params))


@pytest.mark.parametrize("mode", ("global", "local"))
@pytest.mark.parametrize("name", list(CASES))
def test_learning_option_agrees(name, mode):
    spec_kw, extra = CASES[name]
    _agree(name, mode, spec_kw, {**BASE, **extra}, _inputs())


@pytest.mark.parametrize("mode", ("global", "local"))
def test_vigilance_tie_at_rho_a_agrees(mode):
    """rho_a = 1 and exactly repeated samples: the winner fires with R = 1 = rho_a, a tie
    that `R_win >= rho_a` counts as firing (case III here: replace and shrink)."""
    x = _inputs()
    levels = np.repeat(np.array([0.3, -0.2, 0.3, 0.5, -0.2, 0.3]), T // 6)
    x.update(e=levels, edot=0.5 * levels, saturated=np.zeros(T, bool))
    _agree("rho_a_tie", mode, dict(), {**BASE, "rho_a": 1.0}, x, expect_cases=(3,))


@pytest.mark.parametrize("mode", ("global", "local"))
def test_flat_error_trend_is_not_rising(mode):
    """u_ARC held at its clip for the whole run: ε = |u_ARC| is constant, so the level
    μ + σ² ties with the last one at every step and is never rising; no rule grows.
    (rho_b near 1: the lone rule's case-III shrinks stay far from overflowing Σ⁻¹.)"""
    x = _inputs()
    t = np.arange(T) * DT
    x.update(
        e=6.0 + 3.0 * np.sign(np.sin(0.7 * t)) + np.sin(3.1 * t),
        edot=0.8 * np.cos(1.3 * t),
        saturated=np.zeros(T, bool),
    )
    pkw = {**BASE, "alpha_init": (1.0, 0.5, 0.1), "rho_b": 0.9}
    _agree("flat_trend", mode, dict(), pkw, x, expect_cases=(2, 3))
    ref = RefController(capacity=6, features=("e", "edot"), **{**DEFAULTS, **pkw})
    _, info = ref.run(x["e"], x["edot"], x["saturated"], x["y"], x["r"], x["rdot"], x["rddot"])
    finite = (
        np.isfinite(x["e"])
        & np.isfinite(x["edot"])
        & np.isfinite(x["rdot"])
        & np.isfinite(x["rddot"])
    )
    assert np.all(np.abs(info["u_arc"][finite]) == BASE["u_arc_max"])
    assert info["n_rules"].max() == 1 and info["rising"].sum() == 1  # the first step only


#: two samples far apart: each grows a rule
TWO_RULES = ((0.1, 0.0), (1.5, 1.0))


def _obs(e, edot):
    return gcjax.make_obs(e, edot, 0.0, 0.0, False)


def _fresh_pair(spec_kw, pkw):
    """(spec, params, controller, reference, initial state) of one configuration."""
    spec = gcjax.GSpec(**spec_kw)
    params = gcjax.make_params(spec, **pkw)
    ctrl = gcjax.g_controller(spec)
    return spec, params, ctrl, RefController(**spec_kw, **{**DEFAULTS, **pkw}), ctrl.init(params)


def _two_unit_rules(mode, merge=False, **pkw_extra):
    """(spec, params, controller, reference, state) after TWO_RULES grew a rule each in
    both, every rule then given unit width (Σ⁻¹ = I), rho_b = 1/2."""
    spec_kw = dict(capacity=4, features=("e", "edot"), g_mode=mode, merge=merge)
    pkw = {**BASE, "rho_a": 0.5, "rho_b": 0.5, "g": 1e-3, "z_scale": (1.0, 1.0), **pkw_extra}
    spec, params, ctrl, ref, state = _fresh_pair(spec_kw, pkw)
    for e, de in TWO_RULES:
        state, _, info_j = ctrl.update(state, _obs(e, de), params)
        _, info_r = ref.step(e, de)
        assert int(info_j["case"]) == info_r["case"] and info_r["grew"]
    eye = np.eye(2)
    for rule in ref.rules:
        rule.prec = eye.copy()
    state = state._replace(
        prec=jnp.where(state.active[:, None, None], jnp.asarray(eye), state.prec)
    )
    return spec, params, ctrl, ref, state


@pytest.mark.parametrize("mode", ("global", "local"))
def test_vigilance_tie_at_rho_b_agrees(mode):
    """Two rules of unit volume and rho_b = 1/2: V_win = rho_b · ΣV exactly, a tie that
    `V_win <= V_max` counts as small (case I; with `<` it would be case III)."""
    _, params, ctrl, ref, state = _two_unit_rules(mode)
    _, u_j, info_j = ctrl.update(state, _obs(*TWO_RULES[0]), params)
    u_r, info_r = ref.step(*TWO_RULES[0])
    assert info_r["case"] == int(info_j["case"]) == 1
    np.testing.assert_allclose(float(u_j), u_r, **TOL)


@pytest.mark.parametrize("mode", ("global", "local"))
def test_merge_on_a_tie_of_counts_stays_in_the_winners_slot(mode):
    """Two rules of unit width, the partner's count set so that the winner's, after its
    case-I update, ties with it: the merged rule stays in the winner's slot with the
    winner's G, as the reference keeps it."""
    spec, params, ctrl, ref, state = _two_unit_rules(mode, merge=True, merge_threshold=0.1)
    for rule, count in zip(ref.rules, (1.0, 2.0)):
        rule.count = count
    act = state.active
    first_slot = np.asarray(state.born) == np.asarray(state.born)[np.asarray(act)].min()
    state = state._replace(
        count=jnp.where(act, jnp.where(jnp.asarray(first_slot), 1.0, 2.0), state.count)
    )
    state, u_j, info_j = ctrl.update(state, _obs(*TWO_RULES[0]), params)
    u_r, info_r = ref.step(*TWO_RULES[0])
    assert info_r["case"] == int(info_j["case"]) == 1
    assert info_r["merged"] and bool(info_j["merged"])
    assert ref.n_merge_into_partner == 0 and len(ref.rules) == 1
    np.testing.assert_allclose(float(u_j), u_r, **TOL)
    # the merged rule carries the winner's G (it learned on every step, the partner's on
    # one), which decides the next steps' u_g
    slot = int(np.flatnonzero(np.asarray(state.active))[0])
    n = spec.n
    G = (
        state.G[slot]
        if mode == "local"
        else state.G[slot * n : (slot + 1) * n, slot * n : (slot + 1) * n]
    )
    np.testing.assert_allclose(G, ref.rules[0].G if mode == "local" else ref.G, **TOL)
    for e, de in ((0.3, 0.2), (0.2, -0.1)):
        state, u_j, _ = ctrl.update(state, _obs(e, de), params)
        u_r, _ = ref.step(e, de)
        np.testing.assert_allclose(float(u_j), u_r, **TOL)


@pytest.mark.parametrize("mode", ("global", "local"))
def test_case_three_shrink_is_capped_at_64_stages(mode):
    """One rule and rho_b = 1e-3: a sample at its centre fires and is never small, case
    III, whose shrink would take m = ceil(-log rho_b / (k log k_win)) = 348 stages at
    k_win = 1.01; the cap of 64 (docs/controller.md, eq. 19) multiplies Σ⁻¹ by
    k_win^64 a step."""
    spec_kw = dict(capacity=3, features=("e", "edot"), g_mode=mode)
    pkw = {**BASE, "rho_a": 0.5, "rho_b": 1e-3, "k_win": 1.01}
    _, params, ctrl, ref, state = _fresh_pair(spec_kw, pkw)
    obs = gcjax.make_obs(0.2, 0.1, 0.0, 0.0, False)
    precs = []
    for _ in range(3):
        state, u_j, info_j = ctrl.update(state, obs, params)
        u_r, info_r = ref.step(0.2, 0.1)
        np.testing.assert_allclose(float(u_j), u_r, **TOL)
        precs.append(ref.rules[0].prec.copy())
    assert info_r["case"] == int(info_j["case"]) == 3 and len(ref.rules) == 1
    slot = int(np.flatnonzero(np.asarray(state.active))[0])
    np.testing.assert_allclose(state.prec[slot], ref.rules[0].prec, **TOL)
    np.testing.assert_allclose(precs[2], precs[1] * 1.01**64, rtol=1e-12)


def _agree(name, mode, spec_kw, pkw, x, expect_cases=()):
    spec_kw = dict(capacity=6, features=("e", "edot"), g_mode=mode, **spec_kw)
    spec = gcjax.GSpec(**spec_kw)
    params = gcjax.make_params(spec, **pkw)
    state, (u_j, info_j) = _run_jax(spec, params, x)
    ref = RefController(**spec_kw, **{**DEFAULTS, **pkw})
    u_r, info_r = ref.run(x["e"], x["edot"], x["saturated"], x["y"], x["r"], x["rdot"], x["rddot"])
    for key, got, want in (
        ("u", u_j, u_r),
        ("u_arc", info_j["u_arc"], info_r["u_arc"]),
        ("u_g", info_j["u_g"], info_r["u_g"]),
    ):
        bad = np.flatnonzero(~np.isclose(np.asarray(got), want, **TOL))
        assert bad.size == 0, f"{name}/{mode}: {key} differs first at step {bad[0]}"
    for key in ("case", "n_rules"):
        np.testing.assert_array_equal(np.asarray(info_j[key]), info_r[key], err_msg=key)
    assert (
        int(state.n_bad_obs)
        == ref.n_bad_obs
        == np.sum(
            ~np.all(np.isfinite(np.stack([x[k] for k in ("e", "edot", "rdot", "rddot")])), axis=0)
        )
    )
    np.testing.assert_allclose(state.alpha, ref.alpha, **TOL)
    np.testing.assert_allclose(state.int_e, ref.int_e, **TOL)
    got = {c: int(getattr(state, c)) for c in ref.counters()}
    assert got == ref.counters()
    active = np.flatnonzero(np.asarray(state.active))
    assert len(active) == len(ref.rules)
    n = spec.n
    born = np.asarray(state.born)[active]  # freed slots are reused: match by creation step
    slots = [int(active[np.flatnonzero(born == r.born)[0]]) for r in ref.rules]
    assert len(set(slots)) == len(slots)
    active = np.asarray(slots, int)
    for i, rule in zip(active, ref.rules):
        np.testing.assert_allclose(state.center[i], rule.center, **TOL)
        np.testing.assert_allclose(state.omega[i], rule.omega, **TOL)
        if mode == "local":
            np.testing.assert_allclose(state.G[i], rule.G, **TOL)
    if mode == "global":
        idx = np.concatenate([np.arange(s * n, (s + 1) * n) for s in active])
        np.testing.assert_allclose(np.asarray(state.G)[np.ix_(idx, idx)], ref.G, **TOL)
    for case in expect_cases:
        assert np.any(info_r["case"] == case), f"{name}: case {case} never reached"


def test_options_reach_their_branches():
    """The cases exercise what they claim: α reaches alpha_min, frozen runs have rules."""
    x = _inputs()
    spec_kw, extra = CASES["alpha_paper_leak_floor"]
    ref = RefController(capacity=6, **spec_kw, **{**DEFAULTS, **BASE, **extra})
    ref.run(x["e"], x["edot"], x["saturated"], x["y"], x["r"], x["rdot"], x["rddot"])
    np.testing.assert_array_equal(ref.alpha[:2], extra["alpha_min"][:2])
    # e-modification with the |u_ARC| drive: α̇ = γ|u_ARC|(1 - ν α), so every gain moves
    # toward 1/ν = 0.5 from its side and never crosses it (α1 from 1.0, α2 from 0.3)
    spec_kw, extra = CASES["alpha_emod"]
    ref = RefController(capacity=6, **spec_kw, **{**DEFAULTS, **BASE, **extra})
    ref.run(x["e"], x["edot"], x["saturated"], x["y"], x["r"], x["rdot"], x["rddot"])
    assert 0.5 < ref.alpha[0] < 0.6 and 0.35 < ref.alpha[1] < 0.5, ref.alpha
    spec_kw, extra = CASES["frozen_structure"]
    ref = RefController(capacity=6, **spec_kw, **{**DEFAULTS, **BASE, **extra})
    _, info = ref.run(x["e"], x["edot"], x["saturated"], x["y"], x["r"], x["rdot"], x["rddot"])
    assert ref.n_grown == 1 and (info["case"] == -2).sum() > 2000
    spec_kw, extra = CASES["ers_tie_at_k_e"]
    ref = RefController(capacity=6, **spec_kw, **{**DEFAULTS, **BASE, **extra})
    ref.run(x["e"], x["edot"], x["saturated"], x["y"], x["r"], x["rdot"], x["rddot"])
    assert ref.n_pruned > 0 and all(not r.omega.any() for r in ref.rules)
    # utility decides: with prune_utility = 1 more rules are pruned than with 0.3
    spec_kw, extra = CASES["prune_utility"]
    pruned = {}
    for u in (0.3, 1.0):
        ref = RefController(
            capacity=6, **spec_kw, **{**DEFAULTS, **BASE, **extra, "prune_utility": u}
        )
        ref.run(x["e"], x["edot"], x["saturated"], x["y"], x["r"], x["rdot"], x["rddot"])
        pruned[u] = ref.n_pruned
    assert 0 < pruned[0.3] < pruned[1.0], pruned


@pytest.mark.parametrize("mode", ("global", "local"))
def test_growth_on_a_tie_of_the_density_test(mode):
    """k_fs = 1: the first rule and a grown one both have Σ⁻¹ = I, log volume 0, so the
    new rule's density share is DS = 1 / (1 + 1) = 1/2 exactly; with g = 1/2 the tie
    `DS >= g` grows the second rule (case II), one ulp above it does not."""
    spec_kw = dict(capacity=4, features=("e", "edot"), g_mode=mode)
    for g, grows in ((0.5, True), (float(np.nextafter(0.5, 1.0)), False)):
        pkw = {**BASE, "rho_a": 0.5, "rho_b": 0.5, "k_fs": 1.0, "g": g, "z_scale": (1.0, 1.0)}
        _, params, ctrl, ref, state = _fresh_pair(spec_kw, pkw)
        for e, de in TWO_RULES:
            state, u_j, info_j = ctrl.update(state, _obs(e, de), params)
            u_r, info_r = ref.step(e, de)
            np.testing.assert_allclose(float(u_j), u_r, **TOL)
        assert info_r["case"] == int(info_j["case"]) == 2
        assert bool(info_r["grew"]) == bool(info_j["grew"]) == grows, g
        assert len(ref.rules) == int(info_j["n_rules"]) == 1 + grows


@pytest.mark.parametrize("mode", ("global", "local"))
def test_merge_on_a_tie_of_similarity_at_threshold_one(mode):
    """Two rules with one centre: the winner (count 4, Σ⁻¹ = I) sees a sample at that
    centre (case I: centre unchanged, Σ⁻¹ / (1 - 1/5)) and its partner was given that
    very Σ⁻¹, so their similarity is S = exp(0) = 1, the largest merge_threshold: the
    tie `S >= merge_threshold` merges them into one rule."""
    spec = gcjax.GSpec(capacity=4, features=("e", "edot"), g_mode=mode, merge=True)
    params = gcjax.make_params(
        spec,
        **{
            **BASE,
            "rho_a": 0.5,
            "rho_b": 0.9,
            "g": 1e-3,
            "z_scale": (1.0, 1.0),
            "merge_threshold": 1.0,
        },
    )
    ctrl = gcjax.g_controller(spec)
    state = ctrl.init(params)
    for e, de in TWO_RULES:
        state, _, info = ctrl.update(state, _obs(e, de), params)
    assert int(info["n_rules"]) == 2
    act = np.asarray(state.active)
    first = np.asarray(state.born) == np.asarray(state.born)[act].min()
    centre = np.asarray(state.center)[first][0]
    eye = np.eye(2)
    prec = np.where(first[:, None, None], eye, eye / (1.0 - 1.0 / 5.0))
    state = state._replace(
        center=jnp.where(jnp.asarray(act)[:, None], jnp.asarray(centre), state.center),
        prec=jnp.where(jnp.asarray(act)[:, None, None], jnp.asarray(prec), state.prec),
        count=jnp.where(jnp.asarray(act), jnp.where(jnp.asarray(first), 4.0, 1.0), state.count),
    )
    z = centre * np.asarray(params.z_scale)
    state, _, info = ctrl.update(state, _obs(float(z[0]), float(z[1])), params)
    assert int(info["case"]) == 1 and bool(info["merged"]) and int(info["n_rules"]) == 1
