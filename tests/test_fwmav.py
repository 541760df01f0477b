"""Four-wing flapping MAV: trim, Table I signs, fidelity agreement, closed-form span integral,
transformability (jit/vmap/grad) and parameter validation."""

import importlib
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fd import assert_matches_fd

from plants_jax import step
from plants_jax._fwmav_aero import span_mean_square, stroke_shape, wing_force
from plants_jax.rigid_body import euler_to_quat, quat_to_dcm, rigid_body_derivative, rigid_state

# the module, even once plants_jax/__init__ exports the factory function under the same name
F = importlib.import_module("plants_jax.fwmav")
D = math.radians
ZERO_WIND = jnp.zeros(3)


@pytest.fixture(scope="module")
def params():
    return F.make_params()


@pytest.fixture(scope="module")
def trim(params):
    return float(F.hover_trim(params, "averaged"))


def _simulator(plant, n_steps, dt=None):
    """jit(act, params, state0?) -> final state after n_steps of plant.step with zero wind."""
    dt = plant.dt if dt is None else dt

    def sim(act, p, wind=ZERO_WIND):
        def body(s, _):
            return step(plant, s, act, wind, p, dt), None

        return jax.lax.scan(body, plant.init_state(p), None, length=n_steps)[0]

    return jax.jit(sim)


# --------------------------------------------------------------------------- trim, take-off


def test_hover_trim_between_60_and_90_deg_and_balances_weight(params, trim):
    assert D(60) < trim < D(90)
    fz = F.mean_vertical_force(trim, params, "averaged")
    np.testing.assert_allclose(fz, params.mass * params.gravity, rtol=1e-6)
    assert abs(trim - float(params.amp0)) > D(5)  # u = 0 is not the trim


def test_resolved_and_averaged_mean_vertical_force_agree(params, trim):
    # resolved: body released at rest and flown for 4 wingbeats; averaged: frozen quadrature
    amps = jnp.array([trim, D(90)])
    f_avg = jax.jit(jax.vmap(lambda a: F.mean_vertical_force(a, params, "averaged")))(amps)
    f_res = jax.jit(jax.vmap(lambda a: F.mean_vertical_force(a, params, "resolved")))(amps)
    np.testing.assert_allclose(f_res, f_avg, rtol=0.05)
    np.testing.assert_allclose(f_res[0], params.mass * params.gravity, rtol=0.01)


def test_hover_is_balanced(params, trim):
    state = F._hover_state(params)
    force, moment = F.forces_and_moments(
        state, F.actuator_from_wings(trim, 0.0, params), ZERO_WIND, params
    )
    np.testing.assert_allclose(force[:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(moment, 0.0, atol=1e-12)


# --------------------------------------------------------------------------- Table I

# (amplitudes deg, phases deg, body axis that must rotate, sign); None = the hover trim.
TABLE_I = {
    "take_off": ((90, 90, 90, 90), (0, 0, 0, 0)),
    "sink": ((60, 60, 60, 60), (0, 0, 0, 0)),
    "roll_right": ((90, 90, 60, 60), (0, 0, 0, 0)),
    "roll_left": ((60, 60, 90, 90), (0, 0, 0, 0)),
    "pitch_up": ((90, 60, 90, 60), (0, 0, 0, 0)),
    "pitch_down": ((60, 90, 60, 90), (0, 0, 0, 0)),
    "yaw_right": (None, (90, 60, 60, 90)),
    "yaw_left": (None, (60, 90, 90, 60)),
}


def _rotation_signs(dcm):
    """(roll right, nose up, nose right) indicators from the body->world DCM."""
    return {
        "roll_right": dcm[2, 1],
        "roll_left": -dcm[2, 1],  # left wing tip rises
        "pitch_up": dcm[2, 0],
        "pitch_down": -dcm[2, 0],  # nose rises
        "yaw_right": -dcm[1, 0],
        "yaw_left": dcm[1, 0],
    }  # nose swings to -y


@pytest.mark.parametrize("fidelity,n_steps,dt", [("averaged", 8, 5e-3), ("resolved", 50, 8e-4)])
def test_table_I_rows_rotate_the_stated_way(params, trim, fidelity, n_steps, dt):
    plant = F.fwmav(fidelity, "free")
    sim = _simulator(plant, n_steps, dt)
    names = list(TABLE_I)
    amps = np.array([[D(a) for a in (TABLE_I[n][0] or (math.degrees(trim),) * 4)] for n in names])
    phases = np.array([[D(x) for x in TABLE_I[n][1]] for n in names])
    acts = jax.vmap(lambda a, ph: F.actuator_from_wings(a, ph, params))(amps, phases)
    final = jax.vmap(lambda act: sim(act, params))(acts)
    dcms = jax.vmap(quat_to_dcm)(final.quat)
    vz = {n: float(final.vel[i, 2]) for i, n in enumerate(names)}
    assert vz["take_off"] > 0.05 and vz["sink"] < -0.05, vz
    for i, name in enumerate(names):
        if name in ("take_off", "sink"):
            np.testing.assert_allclose(dcms[i], np.eye(3), atol=1e-9)
            continue
        ind = _rotation_signs(np.asarray(dcms[i]))
        assert ind[name] > 1e-3, (name, ind)
        # the other two axes stay (nearly) still
        others = [k for k in ("roll_right", "pitch_up", "yaw_right") if k[:3] != name[:3]]
        for k in others:
            assert abs(ind[k]) < 0.2 * ind[name], (name, k, ind)


def test_attitude_hold_recovers_from_an_offset(params, trim):
    plant = F.fwmav("averaged", "hold")
    u_trim = (trim - float(params.amp0)) / float(params.k_u)
    act, _ = plant.actuator(jnp.array([u_trim]), params)
    s0 = plant.init_state(params)._replace(quat=euler_to_quat(D(10), D(-8), D(15)))

    def body(s, _):
        return step(plant, s, act, ZERO_WIND, params, plant.dt), None

    s1 = jax.jit(lambda s: jax.lax.scan(body, s, None, length=50)[0])(s0)
    dcm = np.asarray(quat_to_dcm(s1.quat))
    np.testing.assert_allclose(dcm, np.eye(3), atol=2e-3)


# --------------------------------------------------------------------------- aerodynamics


def test_closed_form_span_integral_matches_quadrature():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=3), rng.normal(size=3)
    R = 0.1
    r = (np.arange(20000) + 0.5) / 20000 * R
    # rectangular wing: r1 = 1/2, r2 = 1/sqrt(3)
    numeric = np.mean(np.sum((a[None] + r[:, None] * b[None]) ** 2, axis=1))
    closed = span_mean_square(tuple(a), tuple(b), R, 0.5, math.sqrt(1 / 3))
    np.testing.assert_allclose(closed, numeric, rtol=1e-8)


def test_pure_flapping_force_equals_blade_element_sum(params):
    # With no body motion the velocity is proportional to r, so the closed form is exact.
    p = params._replace(
        r1_hat=jnp.asarray(0.5),
        r2_hat=jnp.asarray(math.sqrt(1 / 3)),
        r3_hat=jnp.asarray(0.25 ** (1 / 3)),
    )
    theta, amp, side = 1.1, D(70), 1.0
    root = (0.08, 0.0, 0.0)
    z3 = (0.0, 0.0, 0.0)
    closed = jnp.stack(wing_force(theta, amp, 0.3, side, root, z3, z3, z3, p, "wang"))
    n = 4000
    radii = (np.arange(n) + 0.5) / n * float(p.wing_length)
    # element force: same direction as the closed form, |U|^2 scales with r^2
    elem = jnp.stack(
        wing_force(
            theta,
            amp,
            0.3,
            side,
            root,
            z3,
            z3,
            z3,
            p._replace(
                wing_length=jnp.asarray(1.0),
                r1_hat=jnp.asarray(1.0),
                r2_hat=jnp.asarray(1.0),
                r3_hat=jnp.asarray(1.0),
                chord=jnp.asarray(1.0),
            ),
            "wang",
        )
    )
    total = np.asarray(elem) * float(p.chord) * np.sum(radii**2) * (float(p.wing_length) / n)
    np.testing.assert_allclose(closed, total, rtol=1e-6)


def test_stroke_shape_kappa():
    th = jnp.linspace(0.0, 2 * math.pi, 7)
    s0, d0 = stroke_shape(th, 0.0)
    np.testing.assert_allclose(s0, np.cos(th), atol=1e-12)
    np.testing.assert_allclose(d0, -np.sin(th), atol=1e-12)
    s, d = stroke_shape(th, 0.6)
    np.testing.assert_allclose(s, np.arcsin(0.6 * np.cos(th)) / np.arcsin(0.6), atol=1e-12)
    fd = jax.jit(jax.vmap(jax.grad(lambda t: stroke_shape(t, 0.6)[0])))(th)
    np.testing.assert_allclose(d, fd, atol=1e-10)
    assert np.isfinite(jax.jit(jax.grad(lambda k: stroke_shape(0.3, k)[0]))(0.0))


def test_gust_of_40_m_s_dominates_the_mean_force(params, trim):
    """The paper's 40 m/s gust against ~19 m/s wing tips: horizontal drag ~20x the weight."""
    state = F._hover_state(params)
    act = F.actuator_from_wings(trim, 0.0, params)
    force, moment = F.forces_and_moments(state, act, jnp.array([40.0, 0.0, 0.0]), params)
    weight = float(params.mass * params.gravity)
    assert force[0] > 10 * weight and force[2] > 3 * weight
    np.testing.assert_allclose(moment, 0.0, atol=1e-9)  # symmetric layout: no moment


def test_newton_euler_matches_shared_rigid_body(params):
    s = rigid_state(
        vel=(0.3, -0.2, 0.1),
        quat=tuple(np.asarray(euler_to_quat(0.2, -0.1, 0.4))),
        omega=(1.0, -2.0, 0.5),
    )
    f, m = jnp.array([0.1, 0.2, 0.5]), jnp.array([1e-3, -2e-3, 5e-4])
    inertia = jnp.diag(jnp.stack([params.inertia_xx, params.inertia_yy, params.inertia_zz]))
    ref = rigid_body_derivative(s, f, m, params.mass, inertia, params.gravity)
    got = F._newton_euler_diag(s, quat_to_dcm(s.quat), f, m, params)
    for x, y in zip(got, ref):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- interface


def test_altitude_actuator_saturates(params):
    plant = F.fwmav()
    act, sat = plant.actuator(jnp.array([0.0]), params)
    np.testing.assert_allclose(act.amplitude, params.amp0)
    assert sat.shape == (1,) and not bool(sat[0])
    act, sat = plant.actuator(jnp.array([10.0]), params)
    np.testing.assert_allclose(act.amplitude, params.amp_max)
    assert bool(sat[0])
    act, sat = plant.actuator(jnp.array([-10.0]), params)
    np.testing.assert_allclose(act.amplitude, params.amp_min)
    assert bool(sat[0])
    y, ydot = plant.outputs(plant.init_state(params), params)
    assert y.shape == (1,) and ydot.shape == (1,)
    assert plant.channels == ("z",)
    assert F.fwmav("resolved").dt < F.fwmav("averaged").dt
    # the dynamics clip each wing to the stroke limits
    free = F.fwmav("averaged", "free")
    s = free.init_state(params)
    over = free.dynamics(s, F.actuator_from_wings(D(120), 0.0, params), ZERO_WIND, params)
    at = free.dynamics(s, F.actuator_from_wings(params.amp_max, 0.0, params), ZERO_WIND, params)
    np.testing.assert_allclose(over.vel, at.vel, rtol=1e-12)


def _final_z(plant, n_steps, wind):
    def final_z(u, mass, p):
        p = p._replace(mass=mass)
        act, _ = plant.actuator(jnp.reshape(u, (1,)), p)

        def body(s, _):
            return step(plant, s, act, wind, p, plant.dt), None

        return jax.lax.scan(body, plant.init_state(p), None, length=n_steps)[0].pos[2]

    return final_z


def test_jit_vmap_grad_through_one_second_averaged(params):
    plant = F.fwmav("averaged", "hold")
    final_z = _final_z(plant, int(round(1.0 / plant.dt)), jnp.array([1.0, 0.0, 0.0]))
    z = jax.jit(jax.vmap(final_z, in_axes=(0, 0, None)))(
        jnp.array([0.0, 0.1, 0.2]), jnp.array([0.04, 0.04, 0.035]), params
    )
    assert np.all(np.isfinite(z)) and z[0] < z[1] and z[2] > 0  # more amplitude, higher
    g_u, g_m = jax.jit(jax.grad(final_z, argnums=(0, 1)))(0.1, 0.04, params)
    assert g_u > 0 and g_m < 0  # heavier, lower
    f = jax.jit(final_z)
    assert_matches_fd(g_u, lambda v: f(v, 0.04, params), 0.1, label="u")
    assert_matches_fd(g_m, lambda v: f(0.1, v, params), 0.04, label="mass")


def test_grad_through_resolved_simulation(params):
    plant = F.fwmav("resolved", "free")
    final_z = _final_z(plant, 125, ZERO_WIND)
    g_u, g_m = jax.jit(jax.grad(final_z, argnums=(0, 1)))(0.2, 0.04, params)
    assert g_u > 0 and g_m < 0
    f = jax.jit(final_z)
    assert_matches_fd(g_u, lambda v: f(v, 0.04, params), 0.2, label="u")
    assert_matches_fd(g_m, lambda v: f(0.2, v, params), 0.04, label="mass")


def test_float32_stays_float32():
    p64 = F.make_params()
    p = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), p64)
    plant = F.fwmav("averaged", "hold")
    s = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), plant.init_state(p))
    act, _ = plant.actuator(jnp.zeros(1, jnp.float32), p)
    ds = jax.jit(plant.dynamics)(s, act, jnp.zeros(3, jnp.float32), p)
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(ds))


@pytest.mark.parametrize(
    "overrides,field",
    [
        (dict(mass=-1.0), "fwmav.mass"),
        (dict(mass=float("nan")), "fwmav.mass"),
        (dict(frequency=0.0), "fwmav.frequency"),
        (dict(time_step=0.0), "fwmav.time_step"),
        (dict(amp_min=D(80), amp_max=D(70), amp0=D(75)), "fwmav.amp_min"),
        (dict(amp0=D(95)), "fwmav.amp0"),
        (dict(kappa=1.0), "fwmav.kappa"),
        (dict(r2_hat=0.7), "fwmav.r2_hat"),
        (dict(chord=(0.03, 0.03)), "fwmav.chord"),
        (dict(wingspan=0.2), "fwmav.wingspan"),
    ],
)
def test_bad_params_raise_one_line(overrides, field):
    with pytest.raises(ValueError) as err:
        F.make_params(**overrides)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(field), msg


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(fidelity="exact"), "fwmav.fidelity"),
        (dict(attitude="loose"), "fwmav.attitude"),
        (dict(coefficients="flat"), "fwmav.coefficients"),
        (dict(n_phase=2), "fwmav.n_phase"),
    ],
)
def test_bad_factory_options_raise_one_line(kwargs, field):
    with pytest.raises(ValueError) as err:
        F.fwmav(**kwargs)
    assert "\n" not in str(err.value) and str(err.value).startswith(field)
