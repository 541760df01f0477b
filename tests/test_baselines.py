"""PID and TS fuzzy baselines: hand-computed outputs, anti-windup, offline fit, jit/vmap."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gcjax import references as R
from gcjax import ts_fuzzy as TS
from gcjax._types import INFO_KEYS, Obs, make_obs
from gcjax.pid import bad_obs, make_pid_params, pid_controller

PID = pid_controller()


def run_open_loop(ctrl, params, e, edot, sat):
    """Scan a controller over an open-loop observation sequence -> (u [T], info, final state)."""

    def body(state, x):
        state, u, info = ctrl.update(state, Obs(x[0], x[1], 0 * x[0], 0 * x[0], x[2]), params)
        return state, (u, info)

    state, (u, info) = jax.lax.scan(
        body, ctrl.init(params), (jnp.asarray(e), jnp.asarray(edot), jnp.asarray(sat))
    )
    return u, info, state


RUN = jax.jit(run_open_loop, static_argnums=0)
E_SEQ = [1.0, 0.5, -0.2]
EDOT_SEQ = [0.0, -5.0, -7.0]
NOSAT = [False, False, False]


@pytest.mark.parametrize(
    "tau_d, u_max, expected",
    [
        (0.0, math.inf, [2.05, 0.575, -1.035]),
        (0.1, math.inf, [2.05, 0.825, -0.81]),  # filter a = dt/(tau_d+dt) = 0.5
        (0.0, 1.0, [1.0, 0.575, -1.0]),
    ],
)
def test_pid_hand_computed(tau_d, u_max, expected):
    p = make_pid_params(kp=2.0, ki=0.5, kd=0.1, dt=0.1, tau_d=tau_d, u_max=u_max)
    u, info, state = RUN(PID, p, E_SEQ, EDOT_SEQ, NOSAT)
    np.testing.assert_allclose(u, expected, atol=1e-12)
    assert float(state.integral) == pytest.approx(0.13)
    assert set(info) == set(INFO_KEYS)
    np.testing.assert_array_equal(info["n_rules"], 0)
    np.testing.assert_array_equal(info["case"], -1)
    assert info["n_rules"].dtype == jnp.int32 and info["case"].dtype == jnp.int32
    np.testing.assert_allclose(info["u_arc"], u)
    assert not bool(jnp.any(info["u_g"] != 0) | jnp.any(info["grew"]) | jnp.any(info["merged"]))


def test_pid_anti_windup_freezes_integral():
    p = make_pid_params(kp=0.0, ki=1.0, kd=0.0, dt=0.1)
    e = jnp.ones(8)
    sat = jnp.asarray([False, False, True, True, True, False, True, False])
    u, _, state = RUN(PID, p, e, 0 * e, sat)
    # integral (= u with ki = 1) grows only on unsaturated steps
    np.testing.assert_allclose(u, [0.1, 0.2, 0.2, 0.2, 0.2, 0.3, 0.3, 0.4], atol=1e-12)
    assert float(state.integral) == pytest.approx(0.4)


def test_pid_vmap_over_params_and_float32():
    ps = [make_pid_params(kp=k, ki=0.3 * k, kd=0.05, dt=0.01, tau_d=0.02) for k in (0.5, 1.0, 4.0)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ps)
    e = jnp.sin(jnp.arange(50) * 0.1)
    ed = jnp.cos(jnp.arange(50) * 0.1)
    sat = jnp.arange(50) % 7 == 0
    ub, _, _ = jax.jit(
        jax.vmap(run_open_loop, in_axes=(None, 0, None, None, None)), static_argnums=0
    )(PID, batch, e, ed, sat)
    for i, p in enumerate(ps):
        np.testing.assert_allclose(ub[i], RUN(PID, p, e, ed, sat)[0], rtol=1e-12)
    p32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), ps[0])
    u32, _, s32 = RUN(PID, p32, e.astype(jnp.float32), ed.astype(jnp.float32), sat)
    assert u32.dtype == jnp.float32 and s32.integral.dtype == jnp.float32
    np.testing.assert_allclose(u32, RUN(PID, ps[0], e, ed, sat)[0], rtol=1e-5, atol=1e-6)


def test_pid_grad_through_gain():
    e = jnp.linspace(1.0, 0.0, 20)

    def cost(kp):
        p = make_pid_params(dt=0.1)._replace(kp=kp)
        return jnp.sum(run_open_loop(PID, p, e, 0 * e, jnp.zeros(20, bool))[0])

    assert float(jax.grad(cost)(1.0)) == pytest.approx(float(jnp.sum(e)))


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(dt=0.0), "dt"),
        (dict(tau_d=-1.0), "tau_d"),
        (dict(u_max=0.0), "u_max"),
        (dict(u_max=float("nan")), "u_max"),
        (dict(kp=float("nan")), "kp"),
        (dict(ki=float("inf")), "ki"),
        (dict(kd="x"), "kd"),
        (dict(kp=[1.0, 2.0]), "kp"),
    ],
)
def test_pid_bad_params_one_line(kw, field):
    with pytest.raises(ValueError) as err:
        make_pid_params(**kw)
    assert str(err.value).startswith(field) and "\n" not in str(err.value)


# --- TS fuzzy ---------------------------------------------------------------------------


def test_ts_hand_computed_two_rules():
    c = np.asarray([[-0.5, 0.0], [0.5, 0.2]])
    s = np.asarray([[0.4, 0.5], [0.3, 0.6]])
    a = np.asarray([[1.0, 2.0, -1.0], [-0.5, 0.3, 0.7]])
    zs = np.asarray([2.0, 10.0])
    p = TS.make_ts_params(2, 2, centers=c, sigmas=s, conseq=a, z_scale=zs, dt=0.1)
    e, ed = 0.4, -3.0
    z = np.clip(np.asarray([e, ed]) / zs, -1, 1)
    w = np.exp(-0.5 * np.sum(((z - c) / s) ** 2, axis=1))
    lam = w / w.sum()
    expected = float(np.sum(lam * (a[:, 0] + a[:, 1:] @ z)))
    ctrl = TS.ts_controller(2, 2)
    state, u, info = jax.jit(ctrl.update)(ctrl.init(p), make_obs(e, ed), p)
    assert float(u) == pytest.approx(expected, rel=1e-12)
    assert int(info["n_rules"]) == 2 and int(info["case"]) == -1 and set(info) == set(INFO_KEYS)
    # untrained default params give u = 0
    p0 = TS.make_ts_params()
    ts = TS.ts_controller()
    assert float(ts.update(ts.init(p0), make_obs(e, ed), p0)[1]) == 0.0


def test_ts_softmax_never_nan_far_from_rules():
    p = TS.make_ts_params(5, 2, sigmas=np.full((5, 2), 1e-3), conseq=np.ones((5, 3)))
    u = TS.ts_output(jnp.asarray([0.123, -0.9]), p)
    assert np.isfinite(u)


def test_ts_conditional_integration():
    ctrl = TS.ts_controller(5, 3)
    p = TS.make_ts_params(5, 3, dt=0.1)
    e = jnp.ones(6)
    sat = jnp.asarray([False, True, True, False, True, False])
    _, _, state = RUN(ctrl, p, e, 0 * e, sat)
    assert float(state.integral) == pytest.approx(0.3)


def nonlinear_data(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    z = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-5, 5, n)])
    u = np.tanh(2.0 * z[:, 0]) + 0.1 * z[:, 1] * np.abs(z[:, 0]) + 0.5 * np.sin(0.6 * z[:, 1])
    return z, u


def test_fit_reduces_error():
    z, u = nonlinear_data()
    p5, err5 = TS.fit_ts(z, u, 5, n_iter=30)
    p1, err1 = TS.fit_ts(z, u, 1, n_iter=30)
    _, err5g = TS.fit_ts(z, u, 5, n_iter=30, consequents="global")
    err0 = float(
        np.sqrt(
            np.mean((np.asarray(TS.predict(TS.make_ts_params(z_scale=p5.z_scale), z)) - u) ** 2)
        )
    )
    assert err5 < 0.6 * err1 < err0
    assert err5g <= err5 * (1 + 1e-6)  # the joint fit minimises the same error over more
    # the reported error is the RMSE of the returned params' predictions
    pred = np.asarray(TS.predict(p5, z))
    assert err5 == pytest.approx(float(np.sqrt(np.mean((pred - u) ** 2))), rel=1e-6)
    assert p5.centers.shape == (5, 2) and bool(jnp.all(p5.sigmas > 0))
    # deterministic
    p5b, err5b = TS.fit_ts(z, u, 5, n_iter=30)
    np.testing.assert_array_equal(p5.centers, p5b.centers)
    assert err5b == err5


def mass_loop(ctrl, params, ref, n=1000, dt=0.01, m=1.0, c=0.5, u_sat=15.0):
    """Inline Euler mass x'' = (sat(u) - c x')/m tracking `ref`; returns (rmse, z[T,3], u[T])."""

    def body(carry, k):
        (x, v), cs, sat = carry
        t = k * dt
        r, rdot = R.reference(t, ref)
        obs = Obs(r - x, rdot - v, x, r, sat)
        cs, u, _ = ctrl.update(cs, obs, params)
        ua = jnp.clip(u, -u_sat, u_sat)
        x, v = x + dt * v, v + dt * (ua - c * v) / m
        integ = cs.integral
        return (
            ((x, v), cs, jnp.abs(u) >= u_sat),
            (r - obs.y, jnp.stack([obs.e, obs.edot, integ]), u),
        )

    zero = jnp.zeros(())
    carry0 = ((zero, zero), ctrl.init(params), jnp.asarray(False))
    _, (e, z, u) = jax.lax.scan(body, carry0, jnp.arange(n))
    return jnp.sqrt(jnp.mean(e * e)), z, u


MASS_LOOP = jax.jit(mass_loop, static_argnums=0)


def test_ts_trained_on_pid_loop_tracks():
    """PID loop data -> fit a 3-input TS -> the TS loop tracks about as well as the PID."""
    ref = R.make_reference("square", amp=1.0, freq=0.2)
    pid_p = make_pid_params(kp=40.0, ki=10.0, kd=10.0, dt=0.01, u_max=15.0)
    rmse_pid, z, u = MASS_LOOP(PID, pid_p, ref)
    z, u = np.asarray(z), np.asarray(u)
    assert np.any(np.abs(u) >= 15.0)  # the clip makes the map nonlinear
    p5, err5 = TS.fit_ts(z, u, 5, dt=0.01, u_max=15.0)
    _, err1 = TS.fit_ts(z, u, 1, dt=0.01, u_max=15.0)
    assert err5 < 0.7 * err1
    rmse_ts, _, _ = MASS_LOOP(TS.ts_controller(5, 3), p5, ref)
    assert float(rmse_ts) < 1.3 * float(rmse_pid)


def test_ts_vmap_over_params():
    z, u = nonlinear_data()
    ps = [TS.fit_ts(z, u * s, 5, n_iter=30)[0] for s in (1.0, 2.0)]  # reuses the fit's compile
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ps)
    ctrl = TS.ts_controller()
    e, ed = jnp.linspace(-2, 2, 30), jnp.linspace(4, -4, 30)
    sat = jnp.zeros(30, bool)
    ub = jax.jit(jax.vmap(run_open_loop, in_axes=(None, 0, None, None, None)), static_argnums=0)(
        ctrl, batch, e, ed, sat
    )[0]
    for i, p in enumerate(ps):
        np.testing.assert_allclose(ub[i], RUN(ctrl, p, e, ed, sat)[0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ub[1], 2 * ub[0], rtol=1e-6, atol=1e-9)  # LS is linear in u


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: TS.make_ts_params(sigmas=np.zeros((5, 2))), "sigmas"),
        (lambda: TS.make_ts_params(centers=np.zeros((4, 2))), "centers"),
        (lambda: TS.make_ts_params(conseq=np.zeros((5, 2))), "conseq"),
        (lambda: TS.make_ts_params(z_scale=[1.0, -1.0]), "z_scale"),
        (lambda: TS.make_ts_params(n_inputs=4), "n_inputs"),
        (lambda: TS.make_ts_params(n_rules=0), "n_rules"),
        (lambda: TS.make_ts_params(dt=-1.0), "dt"),
        (lambda: TS.ts_controller(n_rules=2.5), "n_rules"),
        (lambda: TS.fit_ts(np.zeros((10, 4)), np.zeros(10)), "z_data"),
        (lambda: TS.fit_ts(np.zeros((3, 2)), np.zeros(3)), "z_data"),
        (lambda: TS.fit_ts(np.zeros((10, 2)), np.zeros(9)), "u_data"),
        (lambda: TS.fit_ts(np.zeros((10, 2)), np.zeros(10), ridge=-1.0), "ridge"),
        (lambda: TS.fit_ts(np.zeros((10, 2)), np.zeros(10), consequents="both"), "consequents"),
        (lambda: TS.ts_controller(3, 2).init(TS.make_ts_params(5, 2)), "TSParams.centers"),
    ],
)
def test_ts_bad_input_one_line(call, field):
    with pytest.raises(ValueError) as err:
        call()
    assert str(err.value).startswith(field) and "\n" not in str(err.value)


def test_pid_param_defaults():
    """make_pid_params() is a pure P controller with gain 1, no filter, no clip."""
    p = make_pid_params()
    assert (float(p.kp), float(p.ki), float(p.kd), float(p.tau_d)) == (1.0, 0.0, 0.0, 0.0)
    assert float(p.dt) == 1e-3 and math.isinf(float(p.u_max))


def test_bad_obs_flags_any_non_finite_entry():
    """A field with one non-finite entry among finite ones is bad (not only all-bad)."""
    assert bool(bad_obs(jnp.asarray([1.0, jnp.nan]), jnp.zeros(2)))
    assert bool(bad_obs(jnp.zeros(2), jnp.asarray([jnp.inf, 0.0])))
    assert not bool(bad_obs(jnp.zeros(2), jnp.ones(2)))
