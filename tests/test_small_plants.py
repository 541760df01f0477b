"""Small SISO plants: closed-form trims, limits, the Plant interface, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fd import assert_matches_fd

from plants_jax import Plant, step
from plants_jax.small import pendulum, pendulum_trim, vertical_mass, vertical_mass_hover_trim

WIND0 = jnp.zeros(3)


def _run(plant, params, u, n, state=None, wind=WIND0):
    """n steps at the plant's dt with u held; returns (final state, y trajectory)."""
    act, _ = plant.actuator(u, params)

    def body(s, _):
        s = step(plant, s, act, wind, params, plant.dt)
        return s, plant.outputs(s, params)[0][0]

    s0 = plant.init_state(params) if state is None else state
    return jax.lax.scan(body, s0, None, length=n)


run = jax.jit(_run, static_argnums=(0, 3))


@pytest.fixture(scope="module", params=["vertical_mass", "pendulum"])
def plant(request):
    return {"vertical_mass": vertical_mass, "pendulum": pendulum}[request.param]()


def test_interface(plant):
    assert isinstance(plant, Plant)
    assert plant.channels == ("z",)
    assert 1e-3 <= plant.dt <= 1e-2
    p = plant.make_params()
    s = plant.init_state(p)
    assert {"t", "z", "zdot"} <= set(s._fields)
    act, sat = plant.actuator(jnp.asarray([0.0]), p)
    assert sat.shape == (1,) and sat.dtype == bool
    y, ydot = plant.outputs(s, p)
    assert y.shape == (1,) and ydot.shape == (1,)
    d = plant.dynamics(s, act, WIND0, p)
    assert jax.tree_util.tree_structure(d) == jax.tree_util.tree_structure(s)
    assert float(d.t) == 1.0
    assert all(x.dtype == jnp.float64 for x in jax.tree_util.tree_leaves((p, s, d)))


def test_vertical_mass_hover_trim_closed_form():
    plant = vertical_mass()
    p = plant.make_params(z0=2.0)
    a_h, u_h = vertical_mass_hover_trim(p)
    np.testing.assert_allclose(a_h, np.sqrt(p.mass * p.gravity / p.k_thrust), rtol=1e-15)
    assert abs(float(u_h)) > 0.1  # u = 0 is not the trim
    act, sat = plant.actuator(jnp.reshape(u_h, (1,)), p)
    assert not bool(sat[0])
    d = plant.dynamics(plant.init_state(p), act, WIND0, p)
    assert abs(float(d.zdot)) < 1e-13
    s, y = run(plant, p, jnp.reshape(u_h, (1,)), 200)
    assert np.max(np.abs(np.asarray(y) - 2.0)) < 1e-10
    # and u = 0 (throttle a0 below the trim) sinks
    _, y0 = run(plant, p, jnp.zeros(1), 200)
    assert float(y0[-1]) < 1.0


def test_vertical_mass_limits_drag_and_wind():
    plant = vertical_mass()
    p = plant.make_params()
    act, sat = plant.actuator(jnp.asarray([-5.0]), p)  # throttle clipped at a_min = 0
    assert bool(sat[0]) and float(act) == float(p.a_min)
    act_hi, sat_hi = plant.actuator(jnp.asarray([5.0]), p)
    assert bool(sat_hi[0]) and float(act_hi) == float(p.a_max)
    v_term = float(jnp.sqrt(p.mass * p.gravity / p.drag))
    s = plant.init_state(p)._replace(zdot=jnp.asarray(-v_term))
    assert abs(float(plant.dynamics(s, act, WIND0, p).zdot)) < 1e-12  # terminal speed
    # drag acts on the airflow: falling with a downdraft of the same speed, no drag
    wind = jnp.asarray([0.0, 0.0, -v_term])
    np.testing.assert_allclose(plant.dynamics(s, act, wind, p).zdot, -p.gravity, rtol=1e-14)


def test_pendulum_trim_lag_and_torque_limit():
    plant = pendulum()
    p = plant.make_params(z0=0.5)
    torque, u_r = pendulum_trim(0.5, p)
    np.testing.assert_allclose(torque, p.mass * p.gravity * p.length * np.sin(0.5))
    s, y = run(plant, p, jnp.reshape(u_r, (1,)), 400)
    assert np.max(np.abs(np.asarray(y) - 0.5)) < 1e-10
    # the torque follows its command with the first-order lag, exactly e^{-t/tau}
    p0 = plant.make_params()
    _, u_small = pendulum_trim(0.2, p0)
    s, _ = run(plant, p0, jnp.reshape(u_small, (1,)), 40)
    t = 40 * plant.dt
    np.testing.assert_allclose(s.torque, float(u_small) * (1 - np.exp(-t / 0.05)), rtol=1e-6)
    # beyond asin(torque_max / (m g l)) no input can hold the angle
    _, u_far = pendulum_trim(1.2, p0)
    act, sat = plant.actuator(jnp.reshape(u_far, (1,)), p0)
    assert bool(sat[0]) and float(act) == float(p0.torque_max)
    s, y = run(plant, p0, jnp.reshape(u_far, (1,)), 1000)
    z_max = np.arcsin(float(p0.torque_max / (p0.mass * p0.gravity * p0.length)))
    assert abs(float(y[-1]) - z_max) < 1e-2 and z_max < 1.2


def test_jit_vmap_grad(plant):
    p = plant.make_params()
    s0 = plant.init_state(p)
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x + 0.1, x - 0.2]), s0)
    act, _ = plant.actuator(jnp.asarray([0.1]), p)
    d = jax.jit(jax.vmap(plant.dynamics, in_axes=(0, None, None, None)))(batch, act, WIND0, p)
    for i in range(3):
        one = plant.dynamics(jax.tree_util.tree_map(lambda x: x[i], batch), act, WIND0, p)
        for a, b in zip(jax.tree_util.tree_leaves(d), jax.tree_util.tree_leaves(one)):
            np.testing.assert_allclose(a[i], b, rtol=1e-13)
    us = jnp.asarray([[-9.0], [0.0], [9.0]])
    acts, sats = jax.jit(jax.vmap(plant.actuator, in_axes=(0, None)))(us, p)
    assert sats.shape == (3, 1) and bool(sats[0, 0]) and bool(sats[2, 0])
    ys, ydots = jax.jit(jax.vmap(plant.outputs, in_axes=(0, None)))(batch, p)
    assert ys.shape == (3, 1) and ydots.shape == (3, 1)
    n = int(round(1.0 / plant.dt))

    def loss(params, u):
        s, y = _run(plant, params, u, n)
        return s.z + jnp.sum(y) * plant.dt

    u0 = jnp.asarray([0.05])
    g_p, g_u = jax.jit(jax.grad(loss, argnums=(0, 1)))(p, u0)
    f = jax.jit(loss)
    assert_matches_fd(g_u[0], lambda v: f(p, jnp.reshape(v, (1,))), u0[0], label="u")
    assert float(g_u[0]) > 0.0  # more input, higher z
    # every float parameter: AD along a random direction == the difference along it
    leaves, tree = jax.tree_util.tree_flatten(p)
    floats = [i for i, x in enumerate(leaves) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    rng = np.random.default_rng(0)
    d = [rng.normal(size=np.shape(leaves[i])) * np.maximum(np.abs(leaves[i]), 1e-3) for i in floats]

    def along(s):
        moved = list(leaves)
        for i, di in zip(floats, d):
            moved[i] = leaves[i] + s * di
        return f(jax.tree_util.tree_unflatten(tree, moved), u0)

    g_leaves = jax.tree_util.tree_leaves(g_p)
    assert_matches_fd(
        sum(float(jnp.sum(g_leaves[i] * di)) for i, di in zip(floats, d)),
        along,
        0.0,
        label="params along a direction",
    )


@pytest.mark.parametrize(
    "factory,field,value,needle",
    [
        (vertical_mass, "mass", -1.0, "vertical_mass.mass = -1.0: must be in (0, inf]"),
        (vertical_mass, "k_thrust", float("nan"), "vertical_mass.k_thrust = nan: must be finite"),
        (vertical_mass, "drag", float("inf"), "vertical_mass.drag = inf: must be finite"),
        (vertical_mass, "a0", 1.5, "vertical_mass.a0 = 1.5: must be in [0, 1]"),
        (vertical_mass, "mass", [1.0, 2.0], "vertical_mass.mass = [1., 2.]: must be of shape ()"),
        (pendulum, "length", 0.0, "pendulum.length = 0.0: must be in (0, inf]"),
        (pendulum, "tau_motor", -0.1, "pendulum.tau_motor = -0.1: must be in (0, inf]"),
        (pendulum, "mass", float("nan"), "pendulum.mass = nan: must be finite"),
    ],
)
def test_bad_params_raise_one_line(factory, field, value, needle):
    with pytest.raises(ValueError) as err:
        factory().make_params(**{field: value})
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(needle), msg


def test_reversed_limits_and_unknown_field_raise():
    with pytest.raises(
        ValueError,
        match=r"^vertical_mass.a_min = 1.0, vertical_mass.a_max = "
        r"0.0: must satisfy vertical_mass.a_min < vertical_mass.a_max$",
    ):
        vertical_mass().make_params(a_min=1.0, a_max=0.0, a0=0.5)
    with pytest.raises(
        ValueError,
        match=r"^pendulum.torque_min = 1.0, pendulum.torque_max = "
        r"-1.0: must satisfy",
    ):
        pendulum().make_params(torque_min=1.0, torque_max=-1.0)
    with pytest.raises(
        ValueError,
        match=r"^pendulum.masss = 1.0: must be a field of pendulum "
        r"\(unknown name; the fields are mass, length, ",
    ):
        pendulum().make_params(masss=1.0)


def test_wrong_input_shape_raises(plant):
    with pytest.raises(ValueError, match=r"actuator u has shape \(2,\): must be \(1,\)"):
        plant.actuator(jnp.zeros(2), plant.make_params())


@pytest.mark.parametrize("factory", [vertical_mass, pendulum])
@pytest.mark.parametrize("dt", [0.0, -0.01, float("nan")])
def test_bad_dt_raises(factory, dt):
    with pytest.raises(ValueError, match=r"^(vertical_mass|pendulum)\.dt = "):
        factory(dt=dt)
