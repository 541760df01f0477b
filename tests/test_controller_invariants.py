"""Invariants of the padded G-controller: masking, slot reuse, SPD, repair, vmap, retrace,
anti-windup.

One jitted scan runner per spec (fixed horizon T) serves every test, so the module
compiles a handful of programs only.
"""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fd import assert_matches_fd

import gcjax
from gcjax import _rules
from gcjax._adapt import g_times
from gcjax._rules import repair, repair_G
from gcjax._state import canonical_G

T = 200
R = 6
#: Params that make every structural event happen within a few hundred steps.
BUSY = dict(
    k_e=0.05, prune_min_count=20.0, merge_threshold=0.6, rho_b=0.05, g=0.3, gamma=(50.0, 5.0, 1.0)
)
SPECS = {mode: gcjax.GSpec(R, g_mode=mode, prune=True, merge=True) for mode in ("global", "local")}
EVENTS = ("grew", "pruned", "merged")


def _scan_fn(spec):
    ctrl = gcjax.g_controller(spec)

    def run(state, obs, params):
        def body(s, o):
            s2, u, info = ctrl.update(s, o, params)
            return s2, (u, info, s2)

        return jax.lax.scan(body, state, obs)

    return run


@functools.lru_cache(maxsize=None)
def runner(spec):
    """jit(scan of update) -> (final state, (u[T], info[T], states[T])).

    The global-mode runner must trace exactly once over the whole module: every
    test feeds it other float params (chex counts traces per function, so only
    one spec can carry the check).
    """
    fn = _scan_fn(spec)
    if spec == SPECS["global"]:
        fn = chex.assert_max_traces(n=1)(fn)
    return jax.jit(fn)


def obs_seq(seed, n=T, sat=False, scale=1.0):
    """A smooth random error signal (random walk + sine) and its rate."""
    rng = np.random.default_rng(seed)
    e = scale * (np.cumsum(rng.normal(size=n)) * 0.08 + 0.5 * np.sin(np.arange(n) * 0.05 + seed))
    ed = np.gradient(e) * 10 + rng.normal(size=n) * 0.2
    zeros = jnp.zeros(n)
    return gcjax.Obs(jnp.asarray(e), jnp.asarray(ed), zeros, zeros, jnp.full((n,), sat))


def iid_obs(seed, n=T):
    rng = np.random.default_rng(seed)
    zeros = jnp.zeros(n)
    return gcjax.Obs(
        jnp.asarray(rng.normal(size=n)),
        jnp.asarray(3 * rng.normal(size=n)),
        zeros,
        zeros,
        jnp.zeros(n, bool),
    )


def at(tree, t):
    return jax.tree_util.tree_map(lambda x: x[t], tree)


def host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def like(tree, ref):
    """Numpy arrays back to jnp with the dtypes of `ref` (so the runner does not retrace)."""
    return jax.tree_util.tree_map(lambda x, r: jnp.asarray(x, r.dtype), tree, ref)


@pytest.fixture(scope="module", params=list(SPECS))
def busy_run(request):
    """A 2·T-step run with every kind of event, in both G modes."""
    spec = SPECS[request.param]
    p = gcjax.make_params(spec, **BUSY)
    run = runner(spec)
    s = gcjax.g_controller(spec).init(p)
    s1, out1 = run(s, obs_seq(0), p)
    _, out2 = run(s1, obs_seq(1), p)
    cat = functools.partial(jax.tree_util.tree_map, lambda a, b: jnp.concatenate([a, b]))
    return spec, p, host(cat(out1, out2)), host(cat(obs_seq(0), obs_seq(1)))


def active_part(spec, s, act):
    """The parts of a (host) state a rule base is made of, restricted to active slots."""
    n = spec.n
    if spec.g_mode == "global":
        rows = np.repeat(act, n)
        G = s.G[np.ix_(rows, rows)]
    else:
        G = s.G[act]
    return dict(
        center=s.center[act],
        prec=s.prec[act],
        count=s.count[act],
        omega=s.omega[act],
        G=G,
        alpha=s.alpha,
        int_e=s.int_e,
        err=(s.err_n, s.err_mean, s.err_m2, s.err_prev),
        counters=(s.n_grown, s.n_pruned, s.n_merged, s.n_overflow, s.n_repairs, s.step),
    )


def assert_trees_close(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        x, y = np.asarray(x, float), np.asarray(y, float)
        scale = max(1.0, float(np.max(np.abs(y), initial=0.0)))
        np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-13 * scale)


def assert_same_run(spec, out_a, out_b):
    ua, ia, sa = out_a
    ub, ib, sb = out_b
    np.testing.assert_allclose(ua, ub, rtol=1e-12, atol=0)
    for key in gcjax.INFO_KEYS:
        np.testing.assert_allclose(ia[key], ib[key], rtol=1e-12, atol=0, err_msg=key)
    for t in range(len(ua)):
        a, b = at(sa, t), at(sb, t)
        np.testing.assert_array_equal(a.active, b.active)
        pa, pb = active_part(spec, a, a.active), active_part(spec, b, b.active)
        for key in pa:
            np.testing.assert_allclose(
                np.asarray(pa[key], float),
                np.asarray(pb[key], float),
                rtol=1e-12,
                atol=0,
                err_msg=f"step {t}: {key}",
            )


def plant_garbage(spec, s, seed):
    """Large finite, slot-different garbage in every inactive slot (cross blocks of G stay 0)."""
    rng = np.random.default_rng(seed)
    s = host(s)
    free = ~s.active
    k, n = spec.n_features, spec.n
    center = np.where(free[:, None], 1e3 * rng.normal(size=s.center.shape), s.center)
    prec = np.where(free[:, None, None], 1e4 * rng.normal(size=s.prec.shape), s.prec)
    count = np.where(free, 1e6 * rng.random(R), s.count)
    omega = np.where(free[:, None], 1e4 * rng.normal(size=s.omega.shape), s.omega)
    G = s.G.copy()
    for j in np.flatnonzero(free):
        block = 1e3 * rng.normal(size=(n, n))
        if spec.g_mode == "global":
            G[j * n : (j + 1) * n, j * n : (j + 1) * n] = block
        else:
            G[j] = block
    assert k == center.shape[1]
    return s._replace(center=center, prec=prec, count=count, omega=omega, G=G)


def test_info_keys_and_dtypes(busy_run):
    spec, p, (u, info, states), _ = busy_run
    assert tuple(sorted(info)) == tuple(sorted(gcjax.INFO_KEYS))
    assert info["n_rules"].dtype == np.int32 and info["case"].dtype == np.int32
    for key in EVENTS:
        assert info[key].dtype == np.bool_
        assert info[key].any(), f"the busy run never {key}"
    assert set(np.unique(info["case"])) <= {0, 1, 2, 3, 4}
    np.testing.assert_array_equal(info["n_rules"], states.active.sum(axis=1))
    s = at(states, -1)
    assert s.n_grown - s.n_pruned - s.n_merged == s.active.sum()


@pytest.mark.parametrize("allow_growth", [False, True])
def test_inactive_slots_are_inert(busy_run, allow_growth):
    spec, p, (_, info, states), _ = busy_run
    # A state with free slots, then garbage in every free slot.
    t0 = int(np.flatnonzero((info["n_rules"] >= 2) & (info["n_rules"] <= R - 2))[5])
    clean = at(states, t0)
    dirty = plant_garbage(spec, clean, seed=t0)
    ref = jax.tree_util.tree_map(jnp.asarray, clean)
    # D < 1: no growth
    params = p if allow_growth else gcjax.make_params(spec, **{**BUSY, "g": 1.0})
    run = runner(spec)
    out_c = host(run(ref, obs_seq(7), params)[1])
    out_d = host(run(like(dirty, ref), obs_seq(7), params)[1])
    assert out_c[1]["grew"].any() == allow_growth
    assert out_c[1]["case"].min() > 0
    assert_same_run(spec, out_c, out_d)


@pytest.mark.parametrize("event", ["pruned", "merged"])
def test_freed_slot_is_reset_and_reused_like_fresh(busy_run, event):
    spec, p, (_, info, states), obs = busy_run
    n = spec.n
    fresh = host(gcjax.g_controller(spec).init(p))
    other = "pruned" if event == "merged" else "merged"
    run = runner(spec)
    reused = False
    for t in np.flatnonzero(info[event] & ~info[other]):
        if t + 1 + T > len(info["case"]):
            break
        before, after = at(states, t - 1), at(states, t)
        freed = before.active & ~after.active
        assert freed.any()
        # Build the state in which the freed slots were never used: init's values.
        G = after.G.copy()
        for j in np.flatnonzero(freed):
            if spec.g_mode == "global":
                sl = slice(j * n, (j + 1) * n)
                G[sl, :] = fresh.G[sl, :]
                G[:, sl] = fresh.G[:, sl]
            else:
                G[j] = fresh.G[j]
        f1, f2 = freed[:, None], freed[:, None, None]
        built = after._replace(
            active=np.where(freed, fresh.active, after.active),
            center=np.where(f1, fresh.center, after.center),
            prec=np.where(f2, fresh.prec, after.prec),
            count=np.where(freed, fresh.count, after.count),
            omega=np.where(f1, fresh.omega, after.omega),
            G=G,
        )
        for name, a, b in zip(after._fields, after, built):
            np.testing.assert_array_equal(a, b, err_msg=f"freed slot, field {name}")
        # Continue with the busy run's own inputs until a freed slot is grown into
        # again: the run from the freed state equals the run from the never-used one.
        window = at(states, slice(t + 1, t + 1 + T))
        if not window.active[:, freed].any():
            continue
        ref = jax.tree_util.tree_map(jnp.asarray, after)
        inputs = jax.tree_util.tree_map(lambda x: jnp.asarray(x[t + 1 : t + 1 + T]), obs)
        out_a = host(run(ref, inputs, p)[1])
        out_b = host(run(like(built, ref), inputs, p)[1])
        assert_same_run(spec, out_a, out_b)
        np.testing.assert_allclose(out_a[2].omega, window.omega, rtol=1e-12, atol=0)
        reused = True
        break
    assert reused, f"no slot freed by {event} was grown into again within {T} steps"


@pytest.mark.parametrize("mode", list(SPECS))
def test_prec_and_G_stay_spd_over_a_long_run(mode):
    spec = SPECS[mode]
    p = gcjax.make_params(spec, **{**BUSY, "k_e": 3.0})  # ω grows open-loop: prune harder
    run = runner(spec)
    s = gcjax.g_controller(spec).init(p)
    events = np.zeros(3, int)
    for chunk in range(15):  # 3,000 steps of random e, ė: iid and smooth in turn
        obs = iid_obs(100 + chunk) if chunk % 3 == 0 else obs_seq(100 + chunk, scale=2.0)
        s, (u, info, states) = run(s, obs, p)
        st, info = host(states), host(info)
        events += [info[k].sum() for k in EVENTS]
        for leaf in st:
            assert np.all(np.isfinite(leaf))
        assert np.all(np.isfinite(np.asarray(u)))
        prec = st.prec[st.active]  # every active rule at every step
        np.testing.assert_array_equal(prec, np.swapaxes(prec, -1, -2))
        assert np.linalg.eigvalsh(prec).min() > 0
        G = st.G[::10]
        np.testing.assert_array_equal(G, np.swapaxes(G, -1, -2))
        assert np.linalg.eigvalsh(G).min() > 0
        assert st.n_repairs[-1] == 0
    assert np.all(events > 0), events


def _planted(spec, p):
    """A busy state with rule 0 given an indefinite Σ⁻¹, rule 1 a NaN ω and G a NaN."""
    s = gcjax.g_controller(spec).init(p)
    s, _ = runner(spec)(s, obs_seq(3), p)
    s = host(s)
    act = np.flatnonzero(s.active)
    assert len(act) >= 2
    prec, omega, G = s.prec.copy(), s.omega.copy(), s.G.copy()
    prec[act[0]] = np.array([[1.0, 2.0], [2.0, 1.0]])
    omega[act[1], 0] = np.nan
    n = spec.n
    if spec.g_mode == "global":
        G[act[1] * n + 1, act[0] * n + 2] = np.nan  # a cross block of two rules
    else:
        G[act[1], 1, 2] = np.nan
    return s, s._replace(prec=prec, omega=omega, G=G), act


def repair_all(spec, state, p):
    """Step 0 as `update` does it: the rules, then G through G ψ (any finite ψ)."""
    state, L, n_rep = repair(spec, state, p)
    psi = jnp.ones(state.omega.shape, state.omega.dtype)
    G, _, bad_G = repair_G(spec, state.G, g_times(spec, state.G, psi), psi, p)
    return state._replace(G=G), L, n_rep + bad_G.astype(jnp.int32), bad_G


def test_normalised_firing_is_the_quotient_bit_for_bit():
    """λ's value is R / ΣR exactly (its derivative comes from the shifted form, whose
    value differs in the last bits): checked where the two forms do differ."""
    spec = SPECS["global"]
    p = gcjax.make_params(spec, **BUSY)
    s = _two_rules(spec, p)  # two rules: ΣR is the same in any order
    infer = jax.jit(functools.partial(_rules.infer, spec))
    stable = jax.jit(_rules._normalised_firing)
    differs = 0
    for z0 in np.linspace(-0.9, 0.9, 25):
        z = jnp.asarray([z0, -0.5 * z0])
        m, fire, lam, _, _ = infer(s, z, z, p)
        quotient = np.where(s.active, fire / np.sum(fire), 0.0)
        np.testing.assert_array_equal(lam, quotient)
        differs += int(np.any(np.asarray(stable(m, s.active)) != quotient))
    assert differs > 0


def _two_rules(spec, p):
    """Slots 1 and 3 active with arbitrary SPD Σ⁻¹, centres and consequents."""
    rng = np.random.default_rng(3)
    R, n = spec.capacity, spec.n
    a = rng.normal(size=(R, 2, 2))
    return (
        gcjax.g_controller(spec)
        .init(p)
        ._replace(
            active=jnp.asarray(np.isin(np.arange(R), (1, 3))),
            center=jnp.asarray(rng.uniform(-0.5, 0.5, (R, 2))),
            prec=jnp.asarray(a @ np.swapaxes(a, 1, 2) + 0.5 * np.eye(2)),
            omega=jnp.asarray(rng.normal(size=(R, n))),
        )
    )


@pytest.mark.parametrize("mode", list(SPECS))
def test_safe_rules_gives_inactive_slots_the_canonical_empty_values(mode):
    """Θ = 0, Σ⁻¹ = k_fs·I, ω = 0 on every inactive slot, whatever it held (NaN here);
    the active slots' values untouched."""
    spec = SPECS[mode]
    p = gcjax.make_params(spec, **BUSY)
    s = _two_rules(spec, p)
    act = np.asarray(s.active)
    junk = s._replace(
        center=jnp.where(s.active[:, None], s.center, jnp.nan),
        prec=jnp.where(s.active[:, None, None], s.prec, jnp.nan),
        omega=jnp.where(s.active[:, None], s.omega, jnp.nan),
    )
    center, prec, omega = _rules.safe_rules(spec, junk, p)
    np.testing.assert_array_equal(center[~act], 0.0)
    np.testing.assert_array_equal(omega[~act], 0.0)
    np.testing.assert_array_equal(
        prec[~act], np.broadcast_to(float(p.k_fs) * np.eye(2), prec[~act].shape)
    )
    for got, want in ((center, s.center), (prec, s.prec), (omega, s.omega)):
        np.testing.assert_array_equal(got[act], np.asarray(want)[act])


def test_firing_derivative_is_softmaxs_where_the_quotient_rule_underflows():
    """Two rules at m ≈ 490 from z: ΣR ≈ 1e-213 is a number but ΣR² underflows, so
    λ's derivative must come from the shifted form; it equals softmax(-m)'s."""
    spec = SPECS["global"]
    p = gcjax.make_params(spec, **BUSY)
    s = gcjax.g_controller(spec).init(p)
    R = spec.capacity
    centers = (
        jnp.zeros((R, 2)).at[0].set(jnp.asarray([0.5, 0.5])).at[1].set(jnp.asarray([0.501, 0.5]))
    )
    s = s._replace(
        active=jnp.arange(R) < 2, center=centers, prec=jnp.broadcast_to(1e3 * jnp.eye(2), (R, 2, 2))
    )
    weights = jnp.arange(1.0, R + 1.0)

    def ours(z):
        return jnp.sum(_rules.infer(spec, s, z, z, p)[2] * weights)

    def softmax(z):
        d = z[None, :] - centers
        m = jnp.einsum("ri,rij,rj->r", d, s.prec, d)
        lam = jax.nn.softmax(jnp.where(s.active, -m, -jnp.inf))
        return jnp.sum(jnp.where(s.active, lam, 0.0) * weights)

    z = jnp.asarray([-0.2, 0.5])
    fire = jax.jit(functools.partial(_rules.infer, spec))(s, z, z, p)[1]
    assert 0 < float(jnp.sum(fire)) < 1e-200 and float(jnp.sum(fire) ** 2) == 0.0
    g, g_ref = jax.jit(jax.grad(ours))(z), jax.jit(jax.grad(softmax))(z)
    assert np.all(np.isfinite(g)) and abs(float(g_ref[0])) > 0.1
    np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("mode", list(SPECS))
def test_G_is_left_unchecked_by_a_partly_non_finite_psi(mode):
    """repair_G's contract: G is judged through G ψ only when every entry of ψ is
    finite; one NaN in ψ (a sample the step then holds) must not reset a sound G."""
    spec = SPECS[mode]
    p = gcjax.make_params(spec, **BUSY)
    G = canonical_G(spec, p.g0, jnp.float64) * 0.5
    psi = jnp.ones((spec.capacity, spec.n), jnp.float64).at[0, 1].set(jnp.nan)
    G2, _, bad = repair_G(spec, G, g_times(spec, G, psi), psi, p)
    assert not bool(bad)
    np.testing.assert_array_equal(G2, G)
    psi_ok = jnp.ones_like(psi)
    G_nan = G.at[(0,) * G.ndim].set(jnp.nan)
    G3, Gpsi3, bad3 = repair_G(spec, G_nan, g_times(spec, G_nan, psi_ok), psi_ok, p)
    assert bool(bad3)
    np.testing.assert_array_equal(G3, canonical_G(spec, p.g0, G.dtype))
    np.testing.assert_array_equal(Gpsi3, p.g0 * psi_ok)


@pytest.mark.parametrize("mode", list(SPECS))
def test_planted_non_finite_is_repaired_and_counted(mode):
    spec = SPECS[mode]
    p = gcjax.make_params(spec, **BUSY)
    clean, bad, act = _planted(spec, p)
    ref = jax.tree_util.tree_map(jnp.asarray, clean)
    fixed, L, n_rep, bad_G = jax.jit(functools.partial(repair_all, spec))(like(bad, ref), p)
    assert int(n_rep) == 3 and bool(bad_G)
    np.testing.assert_array_equal(fixed.prec[act[0]], float(p.k_fs) * np.eye(2))
    np.testing.assert_array_equal(fixed.omega[act[1]], 0.0)
    np.testing.assert_array_equal(fixed.G, canonical_G(spec, p.g0, fixed.G.dtype))
    assert np.all(np.isfinite(np.asarray(L)))
    # Nothing spreads: the whole run stays finite and counts the three repairs once.
    s, (u, info, states) = run_out = runner(spec)(like(bad, ref), obs_seq(4), p)
    assert int(at(states, 0).n_repairs) == int(clean.n_repairs) + 3
    assert int(s.n_repairs) == int(clean.n_repairs) + 3
    for leaf in jax.tree_util.tree_leaves(run_out):
        assert np.all(np.isfinite(np.asarray(leaf, float)))
    # The planted state itself had not been repaired by anything but step 0.
    assert int(jax.jit(functools.partial(repair_all, spec))(ref, p)[2]) == 0


def _param_batch(spec, n):
    rng = np.random.default_rng(5)
    ps = [
        gcjax.make_params(
            spec,
            **{
                **BUSY,
                "rho_a": rng.uniform(0.5, 0.99),
                "rho_b": rng.uniform(0.01, 0.2),
                "g": rng.uniform(0.1, 0.6),
                "g0": rng.uniform(1.0, 50.0),
                "k_fs": rng.uniform(2.0, 20.0),
                "gamma": rng.uniform(0.0, 50.0, 3),
                "u_arc_max": rng.uniform(1.0, 10.0),
            },
        )
        for _ in range(n)
    ]
    return ps, jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *ps)


def test_vmap_over_states_and_params_equals_separate_calls(busy_run):
    """One vmapped program over a batch of states, observation sequences and params
    (64 in global mode, 16 in local mode)."""
    spec, p, (_, info, states), _ = busy_run
    B = 64 if spec.g_mode == "global" else 16
    run = runner(spec)
    ps, pb = _param_batch(spec, B)
    ts = np.linspace(1, len(info["case"]) - 1, B).astype(int)
    sb = jax.tree_util.tree_map(lambda x: jnp.asarray(x[ts]), states)
    obs = [obs_seq(200 + i) for i in range(B)]
    ob = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *obs)
    vb = host(jax.jit(jax.vmap(_scan_fn(spec)))(sb, ob, pb))
    for i in range(0, B, 3):
        assert_trees_close(at(vb, i), host(run(at(sb, i), obs[i], ps[i])))
    assert len({int(vb[0].n_grown[i]) for i in range(B)}) > 1  # the batch really differs
    # init over a batch of params, too.
    init = gcjax.g_controller(spec).init
    ib = host(jax.vmap(init)(pb))
    for i in (0, B - 1):
        assert_trees_close(at(ib, i), host(init(ps[i])))


def test_changing_float_params_does_not_retrace():
    spec = SPECS["global"]
    run = runner(spec)  # wrapped in chex.assert_max_traces(n=1)
    s = gcjax.g_controller(spec).init(gcjax.make_params(spec))
    outs = []
    for kw in (
        dict(BUSY),
        dict(
            BUSY,
            rho_a=0.7,
            g0=3.0,
            prune_min_count=5.0,
            k_win=1.3,
            z_scale=(2.0, 4.0),
            alpha_init=(0.5, 0.1, 0.01),
        ),
    ):
        outs.append(host(run(s, obs_seq(9), gcjax.make_params(spec, **kw))))
    assert not np.allclose(outs[0][1][0], outs[1][1][0])
    assert run._cache_size() == 1


@pytest.mark.parametrize("mode", list(SPECS))
def test_anti_windup_freezes_learning_while_saturated(mode):
    spec = SPECS[mode]
    p = gcjax.make_params(spec, **BUSY)
    run = runner(spec)
    s0, _ = run(gcjax.g_controller(spec).init(p), obs_seq(0), p)
    # Neither pruning nor merging (they reset ω / G by design); growth stays on.
    q = gcjax.make_params(spec, **{**BUSY, "k_e": 0.0, "merge_threshold": 1.0})
    h0 = host(s0)
    for sat, frozen in ((True, True), (False, False)):
        _, (u, info, states) = run(s0, obs_seq(8, sat=sat), q)
        st = host(states)
        was = h0.active
        same = [
            np.array_equal(st.int_e, np.full(T, h0.int_e)),
            np.array_equal(st.alpha, np.broadcast_to(h0.alpha, st.alpha.shape)),
            np.array_equal(
                st.omega[:, was], np.broadcast_to(h0.omega[was], st.omega[:, was].shape)
            ),
            np.array_equal(st.G, np.broadcast_to(h0.G, st.G.shape)),
        ]
        assert all(same) if frozen else not any(same), same
        # Structure learning goes on while saturated.
        assert st.count.sum(axis=1)[-1] > h0.count.sum()
        assert np.all(st.err_n == h0.err_n + np.arange(1, T + 1))


def test_gradients_wrt_sliding_gains_match_differences():
    """d(Σ e²)/d(alpha_init, gamma) through a closed loop on a double integrator."""
    spec = gcjax.GSpec(4)
    ctrl = gcjax.g_controller(spec)
    p0 = gcjax.make_params(
        spec,
        alpha_init=(1.0, 0.5, 0.0),
        gamma=(5.0, 1.0, 0.0),
        alpha_max=(50.0, 20.0, 1.0),
        dt=0.01,
    )

    def loss(alpha_init, gamma):
        p = p0._replace(alpha_init=alpha_init, gamma=gamma)

        def body(c, t):
            s, x, v = c
            r = jnp.where(t > 20, 1.0, 0.0)
            s, u, _ = ctrl.update(s, gcjax.make_obs(r - x, -v, x, r), p)
            v = v + p.dt * (u - 0.2 * v)
            x = x + p.dt * v
            return (s, x, v), (r - x) ** 2

        zero = jnp.zeros((), p.dt.dtype)
        (_, _, _), e2 = jax.lax.scan(body, (ctrl.init(p), zero, zero), jnp.arange(300))
        return jnp.sum(e2)

    g_a, g_g = jax.jit(jax.grad(loss, argnums=(0, 1)))(p0.alpha_init, p0.gamma)
    f = jax.jit(loss)
    for j in (0, 1):
        assert_matches_fd(
            g_a[j],
            lambda v: f(p0.alpha_init.at[j].set(v), p0.gamma),
            p0.alpha_init[j],
            label=f"alpha_init[{j}]",
        )
        assert_matches_fd(
            g_g[j],
            lambda v: f(p0.alpha_init, p0.gamma.at[j].set(v)),
            p0.gamma[j],
            label=f"gamma[{j}]",
        )
