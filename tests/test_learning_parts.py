"""The learning parts freeze exactly what they say, and the fixed law is the G-controller
with nothing learning; every learning option stays finite on long random inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax import references, sliding_law
from gcjax._spec import LEARN_PARTS
from plants_jax import altitude_references
from plants_jax.altitude_references import REFERENCES as ALT_REFS

T = 3000
P = dict(
    rho_a=0.9,
    rho_b=0.05,
    g=0.3,
    k_fs=20.0,
    g0=10.0,
    z_scale=(1.0, 0.5),
    gamma=(2.0, 0.5, 0.3),
    nu=(0.1, 0.1, 0.1),
    alpha_max=(5.0, 3.0, 3.0),
    u_arc_max=2.0,
    alpha_init=(0.5, 0.2, 0.1),
    dt=1e-3,
    x_scale=(2.0, 4.0),
)


def _inputs(T=T, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    x = {
        k: scale
        * (np.repeat(rng.uniform(-1, 1, T // 50 + 1), 50)[:T] + 0.05 * rng.standard_normal(T))
        for k in ("e", "edot", "rdot", "rddot")
    }
    x["sat"] = rng.uniform(size=T) < 0.05
    return {k: jnp.asarray(v) for k, v in x.items()}


def _run(ctrl, params, x):
    def body(s, xs):
        obs = gcjax.make_obs(xs["e"], xs["edot"], 0.0, 0.0, xs["sat"], xs["rdot"], xs["rddot"])
        s, u, info = ctrl.update(s, obs, params)
        return s, (s, u, info)

    return jax.jit(lambda s: jax.lax.scan(body, s, x))(ctrl.init(params))


FROZEN = {
    "consequents": ("omega", "G"),
    "alpha": ("alpha",),
    "structure": ("center", "active", "prec", "count"),
}


@pytest.mark.parametrize("frozen", LEARN_PARTS)
def test_a_frozen_part_is_bit_identical(frozen):
    spec = gcjax.GSpec(
        capacity=6,
        consequent_inputs=("rdot", "rddot"),
        g_law="leak",
        prune=True,
        learn=tuple(p for p in LEARN_PARTS if p != frozen),
    )
    params = gcjax.make_params(spec, g_leak=5.0, **P)
    _, (states, _, info) = _run(gcjax.g_controller(spec), params, _inputs())
    for field in FROZEN[frozen]:
        a = np.asarray(getattr(states, field))
        np.testing.assert_array_equal(
            a[1:],
            np.broadcast_to(a[:1], a[1:].shape),
            err_msg=f"{field} moved with {frozen} frozen",
        )
    for part, fields in FROZEN.items():  # and the others do learn
        if part != frozen:
            a = np.asarray(getattr(states, fields[0]))
            assert np.any(a[-1] != a[1]), f"{part} did not learn with only {frozen} frozen"
    if frozen == "structure":
        assert int(states.n_grown[-1]) == 1 and int(states.n_pruned[-1]) == 0
        assert np.all(np.asarray(info["case"])[1:] == -2)


def test_fixed_law_is_the_g_controller_with_nothing_learning():
    spec = gcjax.GSpec(capacity=4, learn=())
    gp = gcjax.make_params(spec, **{k: v for k, v in P.items() if k != "x_scale"})
    sp = sliding_law.make_sliding_params(
        alpha=P["alpha_init"], u_arc_max=P["u_arc_max"], dt=P["dt"]
    )
    x = _inputs()
    _, (_, u_g, info_g) = _run(gcjax.g_controller(spec), gp, x)
    _, (_, u_s, info_s) = _run(sliding_law.sliding_controller(), sp, x)
    # the same arithmetic; XLA may fuse it differently (an ulp)
    np.testing.assert_allclose(np.asarray(u_g), np.asarray(u_s), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(
        np.asarray(info_g["u_arc"]), np.asarray(info_s["u_arc"]), rtol=1e-14, atol=1e-15
    )
    assert np.abs(np.asarray(u_s)).max() > 0.5


def test_sliding_law_feedforward_and_hold():
    sp = sliding_law.make_sliding_params(
        alpha=(1.0, 0.0, 0.0), k_ff=(0.5, 2.0), x_scale=(1.0, 4.0), dt=0.01
    )
    ctrl = sliding_law.sliding_controller()
    s = ctrl.init(sp)
    s, u, _ = ctrl.update(s, gcjax.make_obs(0.2, 0.0, rdot=3.0, rddot=2.0), sp)
    assert float(u) == pytest.approx(0.2 + 0.5 * 1.0 + 2.0 * 0.5)
    s2, u2, info = ctrl.update(s, gcjax.make_obs(float("nan"), 0.0), sp)
    assert float(u2) == float(u) and int(s2.n_bad_obs) == 1 and float(s2.int_e) == float(s.int_e)
    with pytest.raises(ValueError, match="x_scale"):
        sliding_law.make_sliding_params(x_scale=(0.0, 1.0))


#: name -> (spec options, params beyond P)
OPTIONS = {
    "feedforward_leak": (dict(consequent_inputs=("rdot", "rddot"), g_law="leak"), {}),
    "e_rdot_local": (dict(consequent_inputs=("e", "rdot"), g_mode="local", g_law="leak"), {}),
    "gradient_alpha": (dict(alpha_law="gradient"), {}),
    "emod_alpha": (dict(consequent_inputs=("rdot", "rddot"), g_law="leak", alpha_leak="emod"), {}),
    "omega_leak": (
        dict(consequent_inputs=("rdot", "rddot"), g_law="leak", prune=True),
        dict(omega_leak=5.0, omega_sat_leak=0.5),
    ),
    "everything_pruned": (
        dict(
            consequent_inputs=("edot", "rddot"),
            g_law="leak",
            alpha_law="gradient",
            prune=True,
            merge=True,
        ),
        {},
    ),
}


@pytest.mark.parametrize("name", list(OPTIONS))
def test_long_random_run_stays_finite(name):
    opts, extra = OPTIONS[name]
    spec = gcjax.GSpec(capacity=6, **opts)
    xs = len(spec.consequent_index)
    params = gcjax.make_params(spec, g_leak=2.0, **{**P, "x_scale": np.ones(xs), **extra})
    x = _inputs(T=20_000, seed=3, scale=20.0)
    final, (_, u, _) = _run(gcjax.g_controller(spec), params, x)
    assert np.all(np.isfinite(np.asarray(u)))
    for leaf in jax.tree_util.tree_leaves(final):
        assert np.all(np.isfinite(np.asarray(leaf)))
    G = np.asarray(final.G)
    blocks = [G] if G.ndim == 2 else list(G)
    for b in blocks:
        np.testing.assert_allclose(b, b.T, atol=1e-9)
        assert np.linalg.eigvalsh(b).min() > 0


@pytest.mark.parametrize(
    "train, held",
    [
        (altitude_references.TRAIN_REFERENCES, altitude_references.HELDOUT_REFERENCES),
        (altitude_references.TRAIN_SAT_REFERENCES, altitude_references.HELDOUT_V2_REFERENCES),
        # the second held-out set is fresh: nothing of the first pair's references
        (
            altitude_references.TRAIN_REFERENCES + altitude_references.HELDOUT_REFERENCES,
            altitude_references.HELDOUT_V2_REFERENCES,
        ),
    ],
)
def test_heldout_references_are_disjoint_from_training(train, held):
    train, held = set(train), set(held)
    assert train and held and not train & held
    # and none is the same reference under another name
    params = {n: references.make_reference(n, ALT_REFS) for n in train | held}
    for a in train:
        for b in held:
            assert any(
                np.any(np.asarray(x) != np.asarray(y)) for x, y in zip(params[a], params[b])
            ), (a, b)


def test_the_second_training_set_adds_one_saturating_chirp():
    """TRAIN_SAT is TRAIN plus a chirp whose demanded acceleration passes g inside the
    tuning's 50 s (so the actuator saturates there), which no TRAIN reference does."""
    extra = set(altitude_references.TRAIN_SAT) - set(altitude_references.TRAIN)
    assert extra == {"tr_chirp_a2s"}
    assert all(altitude_references.TRAIN_SAT[n] == v for n, v in altitude_references.TRAIN.items())
    t = jnp.linspace(0.0, 50.0, 2501)
    r = references.make_reference("tr_chirp_a2s", ALT_REFS)
    _, _, rddot = references.reference_derivs(t, r)
    assert float(jnp.max(-rddot)) > 9.81


def test_learn_is_checked():
    with pytest.raises(ValueError, match="learn"):
        gcjax.GSpec(capacity=2, learn=("alpha", "rules"))
    assert gcjax.GSpec(capacity=2, learn=["structure", "alpha"]).learn == ("alpha", "structure")
