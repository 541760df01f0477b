"""RK4 (plants_jax/integrate.py) against closed forms and a textbook step written here.

Each check is exact to rounding, so a changed tableau entry, weight, step size or
sub-step count shows at 1e-3 or more while the tolerances are 1e-13.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plants_jax import Plant, integrate

A = np.array([[-0.7, 0.4, 0.0], [-0.3, -0.2, 0.9], [0.1, -1.1, -0.5]])


def _taylor4(m, h):
    """I + hM + (hM)²/2 + (hM)³/6 + (hM)⁴/24: RK4's step matrix on x' = M x."""
    z = h * m
    out, term = np.eye(len(m)), np.eye(len(m))
    for k in range(1, 5):
        term = term @ z / k
        out = out + term
    return out


def _textbook_rk4(f, x, h):
    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@pytest.mark.parametrize("h", [0.05, 0.3, 1.0])
def test_linear_system_step_is_the_degree_4_taylor_polynomial(h):
    x0 = np.array([1.0, -2.0, 0.5])
    got = integrate.rk4_step(lambda x: jnp.asarray(A) @ x, jnp.asarray(x0), h)
    np.testing.assert_allclose(got, _taylor4(A, h) @ x0, rtol=1e-13, atol=1e-15)


def test_nonlinear_step_equals_the_textbook_step():
    def f_np(x):
        return np.array([x[1], -math.sin(x[0]) - 0.3 * x[1] * x[1] + x[2] ** 3, -x[0] * x[2]])

    def f_jax(x):
        return jnp.stack([x[1], -jnp.sin(x[0]) - 0.3 * x[1] * x[1] + x[2] ** 3, -x[0] * x[2]])

    x = np.array([0.9, -0.4, 0.6])
    for h in (0.01, 0.2):
        np.testing.assert_allclose(
            integrate.rk4_step(f_jax, jnp.asarray(x), h),
            _textbook_rk4(f_np, x, h),
            rtol=1e-14,
            atol=1e-15,
        )


def test_fourth_order_convergence():
    """Halving h divides the one-step error of x' = -x by 2^5 (local error O(h^5))."""
    errs = []
    for h in (0.4, 0.2, 0.1):
        got = float(integrate.rk4_step(lambda x: -x, jnp.asarray(1.0), h))
        errs.append(abs(got - math.exp(-h)))
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    assert all(28.0 < r < 34.0 for r in ratios), ratios


@pytest.mark.parametrize("n_sub", [2, 3, 5])
def test_substeps_are_n_steps_of_dt_over_n(n_sub):
    x0 = np.array([0.3, 1.0, -1.0])
    dt = 0.9
    got = integrate.rk4_step(lambda x: jnp.asarray(A) @ x, jnp.asarray(x0), dt, n_sub)
    expected = np.linalg.matrix_power(_taylor4(A, dt / n_sub), n_sub) @ x0
    np.testing.assert_allclose(got, expected, rtol=1e-13, atol=1e-15)
    one = integrate.rk4_step(lambda x: jnp.asarray(A) @ x, jnp.asarray(x0), dt)
    assert np.max(np.abs(np.asarray(got) - np.asarray(one))) > 1e-4  # sub-steps matter here


def test_pytree_leaves_step_independently_and_keep_dtypes():
    def f(s):
        return {"a": -2.0 * s["a"], "b": (s["b"][0] * jnp.asarray([1.0, -3.0], s["b"][0].dtype),)}

    s0 = {"a": jnp.asarray(1.5), "b": (jnp.asarray([1.0, 2.0], jnp.float32),)}
    out = integrate.rk4_step(f, s0, 0.1)
    assert out["a"].dtype == jnp.float64 and out["b"][0].dtype == jnp.float32
    np.testing.assert_allclose(out["a"], 1.5 * _taylor4(np.array([[-2.0]]), 0.1)[0, 0], rtol=1e-14)
    exp32 = [
        float(_taylor4(np.array([[lam]]), 0.1)[0, 0]) * x for lam, x in ((1.0, 1.0), (-3.0, 2.0))
    ]
    np.testing.assert_allclose(out["b"][0], exp32, rtol=1e-6)


def test_grad_of_a_step_is_the_step_matrix():
    x0 = jnp.asarray([1.0, -2.0, 0.5])
    jac = jax.jacobian(lambda x: integrate.rk4_step(lambda y: jnp.asarray(A) @ y, x, 0.3))(x0)
    np.testing.assert_allclose(jac, _taylor4(A, 0.3), rtol=1e-13, atol=1e-15)


def _toy_plant(log):
    """x' = -k x + u + wind_z; normalize scales by 1/2 (to see that step applies it once)."""

    def dynamics(s, act, wind, p):
        log.append(np.shape(wind))
        return -p * s + act + wind[2]

    return Plant(
        name="toy",
        channels=("x",),
        make_params=lambda: jnp.asarray(0.5),
        init_state=lambda p: jnp.asarray(1.0),
        dynamics=dynamics,
        actuator=lambda u, p: (u, jnp.zeros(1, bool)),
        outputs=lambda s, p: (s, s),
        normalize=lambda s: 0.5 * s,
        dt=0.1,
    )


def test_step_holds_input_and_wind_then_normalizes_once():
    log = []
    plant = _toy_plant(log)
    k, u, w, dt = 0.5, 0.2, 0.3, 0.4
    got = integrate.step(plant, jnp.asarray(1.0), jnp.asarray(u), [0.0, 0.0, w], jnp.asarray(k), dt)
    assert log and all(s == (3,) for s in log)  # the wind reaches f as a (3,) array
    expected = _textbook_rk4(lambda x: -k * x + u + w, 1.0, dt)
    np.testing.assert_allclose(got, 0.5 * expected, rtol=1e-14)
    log.clear()
    sub = integrate.step(
        plant, jnp.asarray(1.0), jnp.asarray(u), [0.0, 0.0, w], jnp.asarray(k), dt, n_sub=2
    )
    half = _textbook_rk4(lambda x: -k * x + u + w, 1.0, dt / 2)
    np.testing.assert_allclose(
        sub, 0.5 * _textbook_rk4(lambda x: -k * x + u + w, half, dt / 2), rtol=1e-14
    )
