"""jax.grad through the closed loop == central finite differences (float64); forward
mode (gcjax.autodiff) == reverse mode."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax import autodiff, loop, references
import plants_jax
from plants_jax import small, wind

STEPS = 500


@pytest.fixture(scope="module")
def problem():
    plant = small.vertical_mass()
    pp = plant.make_params()
    spec = gcjax.GSpec(capacity=4)
    gp = loop.stack(
        [
            gcjax.make_params(
                spec,
                dt=plant.dt,
                z_scale=(4.0, 4.0),
                u_arc_max=2.0,
                alpha_init=(0.3, 0.3, 0.1),
                alpha_max=(2.0, 2.0, 2.0),
                gamma=(0.05, 0.05, 0.01),
            )
        ]
    )
    sc = loop.Scenario(
        loop.stack([references.make_reference("sine", amp=2.0, freq=0.2)]),
        wind.none(),
        jax.random.PRNGKey(0),
        jnp.zeros((1,)),
    )
    sim = loop.build_simulate(
        plant,
        gcjax.g_controller(spec),
        physics=plants_jax.physics,
        horizon_steps=STEPS,
        dt=plant.dt,
    )

    def run(alpha_init, gamma):
        return sim(pp, gp._replace(alpha_init=alpha_init, gamma=gamma), sc)

    def cost(alpha_init, gamma):
        return jnp.sum(run(alpha_init, gamma).sum_e2) * plant.dt

    return jax.jit(run), jax.jit(cost), gp


def _structure(tr):
    st = tr.ctrl_state
    return (np.asarray(tr.n_rules).tolist(), int(st.n_grown.sum()), int(st.n_overflow.sum()))


def test_grad_matches_central_differences(problem):
    run, cost, gp = problem
    a0, g0 = gp.alpha_init, gp.gamma
    grad_a, grad_g = jax.jit(jax.grad(cost, argnums=(0, 1)))(a0, g0)
    assert np.all(np.isfinite(grad_a)) and np.all(np.isfinite(grad_g))
    base = _structure(run(a0, g0))
    assert 1 <= int(run(a0, g0).n_rules[-1, 0]) < 4  # rules were grown in this run
    checked = 0
    for which, x0, grad in (("alpha", a0, grad_a), ("gamma", g0, grad_g)):
        for j in range(3):
            h = 1e-6 * max(1.0, abs(float(x0[0, j])))
            xp, xm = x0.at[0, j].add(h), x0.at[0, j].add(-h)
            args_p = (xp, g0) if which == "alpha" else (a0, xp)
            args_m = (xm, g0) if which == "alpha" else (a0, xm)
            # the rule structure must not change inside the FD step
            assert _structure(run(*args_p)) == base == _structure(run(*args_m))
            fd = (float(cost(*args_p)) - float(cost(*args_m))) / (2 * h)
            g = float(grad[0, j])
            assert abs(g - fd) <= 1e-4 * max(abs(fd), 1e-3), (which, j, g, fd)
            checked += abs(fd) > 1e-8
    assert checked >= 4  # the check is not vacuous


def test_forward_mode_equals_reverse_mode(problem):
    """gcjax.autodiff in forward mode (one vmapped jvp per entry) gives jax.grad's value
    and gradient, for a pytree argument and with an auxiliary output; `auto` takes
    forward mode up to FORWARD_MAX entries and reverse mode above."""
    _, cost, gp = problem
    a0, g0 = gp.alpha_init, gp.gamma
    pair = (a0, g0)

    def cost2(ag):
        c = cost(*ag)
        return c, {"twice": 2.0 * c}

    (v_r, aux_r), g_r = jax.jit(jax.value_and_grad(cost2, has_aux=True))(pair)
    (v_f, aux_f), g_f = jax.jit(autodiff.value_and_grad(cost2, "forward", has_aux=True))(pair)
    assert float(v_f) == pytest.approx(float(v_r), rel=1e-12)
    assert float(aux_f["twice"]) == pytest.approx(float(aux_r["twice"]), rel=1e-12)
    for f, r in zip(g_f, g_r, strict=True):
        assert f.shape == r.shape
        np.testing.assert_allclose(np.asarray(f), np.asarray(r), rtol=1e-9, atol=1e-12)
    assert np.abs(np.asarray(g_r[0])).max() > 1e-3  # not vacuous
    v_a, g_a = jax.jit(autodiff.value_and_grad(lambda a: cost(a, g0), "auto"))(a0)
    np.testing.assert_allclose(np.asarray(g_a), np.asarray(g_r[0]), rtol=1e-9, atol=1e-12)
    assert autodiff.pick("auto", 3) == "forward" and autodiff.pick("auto", 9) == "reverse"
    assert autodiff.pick("reverse", 1) == "reverse"
    with pytest.raises(ValueError, match="mode"):
        autodiff.value_and_grad(cost, "adjoint")


def _far_rules(dtype):
    """Two active rules, z far from both (m ≈ 57 and 85): ΣR ≈ 2e-25, whose square
    underflows in float32 (the fwmav on sq01_a4 met this at step 250)."""
    spec = gcjax.GSpec(capacity=4)
    p = jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x,
        gcjax.make_params(spec, dt=0.02, z_scale=(1.0, 1.0)),
    )
    s = gcjax.g_controller(spec).init(p)
    s = s._replace(
        active=s.active.at[:2].set(True),
        center=s.center.at[1, 0].set(0.2),
        prec=s.prec.at[:2].set(70.0 * jnp.eye(2, dtype=dtype)),
        count=s.count.at[:2].set(100.0),
        omega=s.omega.at[:2].set(jnp.asarray([[0.1, -0.2, 0.3], [0.2, 0.1, -0.1]], dtype)),
    )
    return spec, s, p, jnp.asarray([-0.9, 0.05], dtype)


def test_float32_firing_gradient_finite_far_from_every_rule():
    from gcjax import _rules

    grads = {}
    for dtype in (jnp.float32, jnp.float64):
        spec, s, p, z = _far_rules(dtype)

        def u_g(z, center, prec):
            return _rules.infer(spec, s._replace(center=center, prec=prec), z, z, p)[4]

        g = jax.jit(jax.grad(u_g, argnums=(0, 1, 2)))(z, s.center, s.prec)
        assert all(x.dtype == dtype for x in g)
        assert all(np.all(np.isfinite(x)) for x in g), (dtype, g)
        grads[dtype] = g
    for a, b in zip(grads[jnp.float32], grads[jnp.float64]):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b), rtol=1e-4, atol=1e-6)
    assert np.abs(grads[jnp.float64][0]).max() > 0.1  # not vacuous


def test_firing_value_unchanged_by_the_stable_derivative():
    from gcjax import _rules

    spec, s, p, z = _far_rules(jnp.float64)
    for zz in (z, jnp.asarray([0.1, 0.0]), jnp.asarray([0.15, -0.02])):
        _, fire, lam, _, _ = _rules.infer(spec, s, zz, zz, p)
        np.testing.assert_array_equal(lam, fire / jnp.sum(fire))
