"""Hexacopter with moving masses: trim, mixer, CG-shift moments, momentum, loops, interface."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fd import assert_matches_fd

from plants_jax import Plant, step
from plants_jax import _hexa_model as model
from plants_jax.hexacopter import HexaCommand, hexacopter, hover_omega, hover_trim
from plants_jax.rigid_body import euler_to_quat, quat_to_dcm, quat_to_euler

WIND0 = jnp.zeros(3)
N_STEPS = 400  # 2 s at the default dt
# Tests only: XLA's cheapest CPU pipeline roughly halves compile time; results are the same.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _sim(plant, params, u, s0, wind=WIND0):
    """N_STEPS steps with u and wind held: (state trajectory, y trajectory)."""
    act, _ = plant.actuator(u, params)

    def body(s, _):
        s = step(plant, s, act, wind, params, plant.dt)
        return s, (s, plant.outputs(s, params)[0])

    return jax.lax.scan(body, s0, None, length=N_STEPS)[1]


sim = jax.jit(_sim, static_argnums=(0,), compiler_options=FAST_COMPILE)


@pytest.fixture(scope="module")
def rate_plant():
    return hexacopter()


@pytest.fixture(scope="module")
def params(rate_plant):
    return rate_plant.make_params()


@pytest.fixture(scope="module")
def dyn(rate_plant):
    """The plant's dynamics, jitted once (eager calls would compile every primitive)."""
    return jax.jit(rate_plant.dynamics, compiler_options=FAST_COMPILE)


def _quiet(plant, **kw):
    """Params with the inner loop off (no feedback torques), for open-loop physics checks."""
    z3 = (0.0, 0.0, 0.0)
    return plant.make_params(kp_rate=z3, ki_rate=z3, kd_rate=z3, kp_att=z3, **kw)


def test_interface(rate_plant, params, dyn):
    assert isinstance(rate_plant, Plant)
    assert rate_plant.channels == ("z", "roll", "pitch", "cg_x", "cg_y")
    s = rate_plant.init_state(params)
    act, sat = rate_plant.actuator(jnp.zeros(5), params)
    assert isinstance(act, HexaCommand) and sat.shape == (5,) and sat.dtype == bool
    y, ydot = rate_plant.outputs(s, params)
    assert y.shape == (5,) and ydot.shape == (5,)
    d = dyn(s, act, WIND0, params)
    assert jax.tree_util.tree_structure(d) == jax.tree_util.tree_structure(s)
    assert all(x.dtype == jnp.float64 for x in jax.tree_util.tree_leaves((params, s, d, act)))
    assert abs(float(hover_trim(params)[0])) > 0.1  # u = 0 is not the hover trim


def test_hover_holds_at_the_analytic_rotor_speed(rate_plant, params):
    m_total = 1.5 + 0.2 + 0.2
    w_h = math.sqrt(m_total * 9.81 / (6 * 8.54858e-6))
    np.testing.assert_allclose(hover_omega(params), w_h, rtol=1e-14)
    s0 = rate_plant.init_state(params)
    np.testing.assert_allclose(s0.rotor, w_h, rtol=1e-14)
    traj, y = sim(rate_plant, params, hover_trim(params), s0)
    assert np.max(np.abs(np.asarray(traj.pos))) < 1e-9
    assert np.max(np.abs(np.asarray(traj.omega))) < 1e-9
    assert np.max(np.abs(np.asarray(traj.rotor) - w_h)) < 1e-6
    assert np.max(np.abs(np.asarray(y))) < 1e-7


def test_mixer_reproduces_the_commanded_wrench(params):
    a = np.asarray(model.allocation(params))
    aat = a @ a.T
    np.testing.assert_allclose(aat - np.diag(np.diag(aat)), 0.0, atol=1e-12 * np.max(aat))
    rng = np.random.default_rng(0)
    for _ in range(20):
        wrench = jnp.asarray(
            [rng.uniform(8, 28), *rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.1, 0.1)]
        )
        w = model.rotor_commands(wrench, params)
        assert float(jnp.min(w)) > 0 and float(jnp.max(w)) < float(params.omega_max)
        np.testing.assert_allclose(model.allocation(params) @ (w * w), wrench, atol=1e-6)
    w = model.rotor_commands(jnp.asarray([100.0, 5.0, 0.0, 0.0]), params)
    assert float(jnp.max(w)) == pytest.approx(float(params.omega_max), rel=1e-12)
    assert float(jnp.min(w)) >= 0.0
    # rotor 0 (front left, ccw): positive roll torque wants the left rotors faster
    w = np.asarray(model.rotor_commands(jnp.asarray([18.0, 0.3, 0.0, 0.0]), params))
    assert w[1] > w[4] and w[0] > w[5]


def _reference_inertia_about_cg(x1, y2, h, p):
    """Parallel-axis theorem, written independently of the model."""
    m_b, m = float(p.mass_body), np.asarray(p.mass_moving)
    pts = np.array([[0.0, 0.0, 0.0], [x1, 0.0, h], [0.0, y2, h]])
    ms = np.array([m_b, m[0], m[1]])
    c = ms @ pts / ms.sum()
    j = np.diag(np.asarray(p.inertia_body))
    for mi, ri in zip(ms, pts):
        d = ri - c
        j = j + mi * (d @ d * np.eye(3) - np.outer(d, d))
    return j


@pytest.mark.parametrize("x1,y2", [(0.05, 0.0), (0.0, -0.08), (0.1, 0.1)])
def test_mass_shift_moment_at_hover(rate_plant, params, dyn, x1, y2):
    """A mass moved by Δ at hover pitches/rolls the frame with m g Δ about the CG."""
    s = rate_plant.init_state(params)._replace(mass_pos=jnp.asarray([x1, y2]))
    cmd = HexaCommand(hover_trim(params)[0] + params.thrust_0, jnp.zeros(2), jnp.asarray([x1, y2]))
    d = dyn(s, cmd, WIND0, params)
    j_cg = _reference_inertia_about_cg(x1, y2, 0.0, params)
    masses = model.mass_vectors(s.mass_pos, s.mass_vel, s.mass_vel, params)
    np.testing.assert_allclose(model.inertia_about_cg(masses, params)[0], j_cg, atol=1e-15)
    m1, m2 = np.asarray(params.mass_moving)
    g = 9.81
    # (Δx x̂) × (−m g ẑ) = +m g Δx ŷ ;  (Δy ŷ) × (−m g ẑ) = −m g Δy x̂
    np.testing.assert_allclose(
        j_cg @ np.asarray(d.omega), [-m2 * g * y2, m1 * g * x1, 0.0], atol=1e-12
    )
    # the CG itself does not accelerate (thrust = weight): a_O = -ω̇ × c
    c = np.array([m1 * x1, m2 * y2, 0.0]) / (1.5 + m1 + m2)
    np.testing.assert_allclose(d.vel, -np.cross(np.asarray(d.omega), c), atol=1e-12)


def test_forward_mass_pitches_the_nose_down(rate_plant):
    p = _quiet(rate_plant)
    u = hover_trim(p).at[3].set(0.05)  # cg_x: mass 5 cm forward
    traj, y = sim(rate_plant, p, u, rate_plant.init_state(p))
    nose = np.asarray(jax.vmap(quat_to_dcm)(traj.quat[:60]))[:, :, 0]  # body x in world
    assert nose[-1, 2] < -1e-3  # nose below the horizon ...
    assert float(y[59, 2]) > 0.05  # ... which is positive pitch (deg) in FLU
    assert float(y[59, 3]) == float(y[59, 2])  # cg_x reports pitch
    u = hover_trim(p).at[4].set(0.05)  # cg_y: +u moves the mass right (−y)
    traj, y = sim(rate_plant, p, u, rate_plant.init_state(p))
    assert float(traj.mass_pos[-1, 1]) < -0.04
    left = np.asarray(quat_to_dcm(traj.quat[59]))[:, 1]
    assert left[2] > 1e-3  # right side down: positive roll
    assert float(y[59, 1]) > 0.05 and float(y[59, 4]) == float(y[59, 1])


def _momenta(s, p):
    """World linear momentum and angular momentum about the world origin, all three bodies."""
    dcm = np.asarray(quat_to_dcm(s.quat))
    pos, vel, w = np.asarray(s.pos), np.asarray(s.vel), np.asarray(s.omega)
    m_b, m = float(p.mass_body), np.asarray(p.mass_moving)
    h = float(p.rail_z)
    x1, y2 = np.asarray(s.mass_pos)
    xd1, yd2 = np.asarray(s.mass_vel)
    r = np.array([[x1, 0.0, h], [0.0, y2, h]])
    rd = np.array([[xd1, 0.0, 0.0], [0.0, yd2, 0.0]])
    lin = m_b * vel
    ang = m_b * np.cross(pos, vel) + dcm @ (np.asarray(p.inertia_body) * w)
    for j in range(2):
        pj = pos + dcm @ r[j]
        vj = vel + dcm @ (np.cross(w, r[j]) + rd[j])
        lin = lin + m[j] * vj
        ang = ang + m[j] * np.cross(pj, vj)
    return lin, ang


def test_internal_mass_motion_conserves_momentum(rate_plant):
    """No gravity, thrust or drag: moving the masses is internal, P and H stay fixed."""
    p = _quiet(rate_plant, gravity=0.0, drag_lin=(0.0,) * 3, drag_quad=(0.0,) * 3, rail_z=-0.05)
    s0 = rate_plant.init_state(p)._replace(
        rotor=jnp.zeros(6),
        vel=jnp.asarray([0.1, -0.2, 0.05]),
        omega=jnp.asarray([0.3, -0.2, 0.5]),
        pos=jnp.asarray([1.0, 2.0, 3.0]),
    )
    u = jnp.asarray([-1e3, 0.0, 0.0, 0.08, 0.06])  # zero thrust; masses to +x and -y
    traj, _ = sim(rate_plant, p, u, s0)
    last = jax.tree_util.tree_map(lambda x: x[-1], traj)
    assert float(last.mass_pos[0]) > 0.07 and float(last.mass_pos[1]) < -0.05
    assert float(jnp.max(jnp.abs(traj.omega[:, 0] - s0.omega[0]))) > 1e-3  # not a trivial rest
    lin0, ang0 = _momenta(s0, p)
    for i in (N_STEPS // 4, N_STEPS - 1):
        lin, ang = _momenta(jax.tree_util.tree_map(lambda x: x[i], traj), p)
        # RK4 error only (4th order: 3e-8 at dt = 5 ms, 2e-9 at 2.5 ms); a wrong coupling
        # term shows up at 1e-3 and above
        np.testing.assert_allclose(lin, lin0, rtol=0, atol=2e-7)
        np.testing.assert_allclose(ang, ang0, rtol=0, atol=2e-7)


def test_free_fall_with_zero_thrust(rate_plant, params, dyn):
    cmd, _ = rate_plant.actuator(jnp.asarray([-1e3, 0, 0, 0.05, 0.05]), params)
    assert float(cmd.thrust) == 0.0
    for mass_pos in ([0.0, 0.0], [0.05, -0.05]):  # also with the CG shifted
        s = rate_plant.init_state(params)._replace(
            rotor=jnp.zeros(6), mass_pos=jnp.asarray(mass_pos), quat=euler_to_quat(0.3, -0.2, 0.1)
        )
        d = dyn(s, cmd._replace(mass=s.mass_pos), WIND0, params)
        np.testing.assert_allclose(d.vel, [0.0, 0.0, -9.81], atol=1e-13)
        np.testing.assert_allclose(d.omega, 0.0, atol=1e-13)


def test_wind_is_relative_airflow(rate_plant, params, dyn):
    cmd, _ = rate_plant.actuator(hover_trim(params), params)
    s = rate_plant.init_state(params)
    wind = jnp.asarray([5.0, 0.0, 0.0])
    d = dyn(s, cmd, wind, params)
    f = float(params.drag_lin[0]) * 5.0 + float(params.drag_quad[0]) * 25.0
    np.testing.assert_allclose(d.vel, [f / 1.9, 0.0, 0.0], atol=1e-12)
    d = dyn(s._replace(vel=wind), cmd, wind, params)  # drifting with the air
    np.testing.assert_allclose(d.vel, 0.0, atol=1e-12)


def test_channel_signs_and_inner_rate_loop(rate_plant, params):
    """+u raises every channel's output; the rate PID damps a rate disturbance; yaw -> 0."""
    s0 = rate_plant.init_state(params)
    _, y_base = sim(rate_plant, params, hover_trim(params), s0)
    for k, du in enumerate([0.5, 10.0, 10.0, 0.05, 0.05]):
        _, y = sim(rate_plant, params, hover_trim(params).at[k].add(du), s0)
        assert float(y[99, k] - y_base[99, k]) > 1e-2, rate_plant.channels[k]
    # a rate step of 10 deg/s for 0.5 s gives ~5 deg of roll
    _, y = sim(rate_plant, params, hover_trim(params).at[1].add(10.0), s0)
    assert 4.0 < float(y[99, 1]) < 5.0
    traj, _ = sim(
        rate_plant, params, hover_trim(params), s0._replace(omega=jnp.asarray([0.5, -0.3, 0.4]))
    )
    assert float(jnp.max(jnp.abs(traj.omega[-1]))) < 1e-2
    yaw = jax.vmap(quat_to_euler)(traj.quat)[:, 2]
    assert abs(float(yaw[-1])) < 0.2 * float(jnp.max(jnp.abs(yaw)))


def test_attitude_mode_levels_the_frame():
    plant = hexacopter(inner_loop="attitude", angle_unit="rad")
    p = plant.make_params()
    s0 = plant.init_state(p)._replace(quat=euler_to_quat(0.2, -0.15, 0.3))
    traj, y = sim(plant, p, hover_trim(p), s0)
    np.testing.assert_allclose(y[-1, 1:], 0.0, atol=math.radians(0.5))
    assert abs(float(quat_to_euler(traj.quat[-1])[2])) < 0.05
    # an attitude command of 0.1 rad is tracked
    traj, y = sim(plant, p, hover_trim(p).at[2].set(0.1), plant.init_state(p))
    np.testing.assert_allclose(y[-1, 2], 0.1, atol=2e-3)


def test_units_outputs_and_saturation(rate_plant, params):
    rad = hexacopter(angle_unit="rad")
    mass_out = hexacopter(cg_output="mass")
    s = rate_plant.init_state(params)._replace(
        quat=euler_to_quat(0.1, -0.2, 0.0),
        omega=jnp.asarray([0.3, 0.1, 0.0]),
        mass_pos=jnp.asarray([0.03, 0.04]),
        mass_vel=jnp.asarray([0.1, 0.2]),
        pos=jnp.asarray([0.0, 0.0, 7.0]),
        vel=jnp.asarray([0.0, 0.0, -1.0]),
    )
    y_deg, yd_deg = rate_plant.outputs(s, params)
    y_rad, yd_rad = rad.outputs(s, params)
    np.testing.assert_allclose(y_deg[1:], np.degrees(y_rad[1:]), rtol=1e-14)
    np.testing.assert_allclose(yd_deg[1:], np.degrees(yd_rad[1:]), rtol=1e-14)
    np.testing.assert_allclose(y_rad, [7.0, 0.1, -0.2, -0.2, 0.1], atol=1e-14)
    assert float(yd_rad[0]) == -1.0
    y_m, yd_m = mass_out.outputs(s, params)
    np.testing.assert_allclose(y_m[3:], [0.03, -0.04])
    np.testing.assert_allclose(yd_m[3:], [0.1, -0.2])
    act_deg, _ = rate_plant.actuator(jnp.asarray([0.0, 57.29577951308232, 0, 0, 0]), params)
    act_rad, _ = rad.actuator(jnp.asarray([0.0, 1.0, 0, 0, 0]), params)
    np.testing.assert_allclose(act_deg.att, act_rad.att, rtol=1e-14)
    _, sat = rate_plant.actuator(hover_trim(params), params)
    assert not bool(jnp.any(sat))
    act, sat = rate_plant.actuator(jnp.asarray([1e3, -1e4, 1e4, 1.0, -1.0]), params)
    assert bool(jnp.all(sat))
    np.testing.assert_allclose(act.mass, [0.1, 0.1])
    assert float(act.thrust) == float(params.thrust_max)


def test_jit_vmap_grad(rate_plant, params, dyn):
    s0 = rate_plant.init_state(params)
    cmd, _ = rate_plant.actuator(hover_trim(params).at[1].add(5.0), params)
    offs = jnp.asarray([0.0, 0.1, -0.2, 0.3])
    batch = jax.tree_util.tree_map(
        lambda x: x[None] + offs.reshape((4,) + (1,) * x.ndim) * jnp.ones_like(x)[None], s0
    )
    batch = batch._replace(quat=jax.vmap(lambda a: euler_to_quat(a, -a, 0.5 * a))(offs))
    d = jax.jit(jax.vmap(rate_plant.dynamics, in_axes=(0, None, None, None)))(
        batch, cmd, WIND0, params
    )
    for i in range(4):
        one = dyn(jax.tree_util.tree_map(lambda x: x[i], batch), cmd, WIND0, params)
        for a, b in zip(jax.tree_util.tree_leaves(d), jax.tree_util.tree_leaves(one)):
            np.testing.assert_allclose(a[i], b, rtol=1e-11, atol=1e-11)
    us = jnp.stack([hover_trim(params), jnp.full((5,), 1e4)])
    _, sats = jax.jit(jax.vmap(rate_plant.actuator, in_axes=(0, None)))(us, params)
    assert sats.shape == (2, 5) and not bool(jnp.any(sats[0])) and bool(jnp.all(sats[1]))
    ys, _ = jax.jit(jax.vmap(rate_plant.outputs, in_axes=(0, None)))(batch, params)
    assert ys.shape == (4, 5)

    n = int(round(1.0 / rate_plant.dt))

    def loss(p, u):
        act, _ = rate_plant.actuator(u, p)
        s = jax.lax.fori_loop(
            0,
            n,
            lambda i, s: step(rate_plant, s, act, WIND0, p, rate_plant.dt),
            rate_plant.init_state(p),
        )
        return s.pos[2] + 0.1 * quat_to_euler(s.quat)[0]

    u0 = hover_trim(params).at[3].set(0.02)
    g_p, g_u = jax.jit(jax.grad(loss, argnums=(0, 1)), compiler_options=FAST_COMPILE)(params, u0)
    f = jax.jit(loss, compiler_options=FAST_COMPILE)
    assert_matches_fd(g_u[0], lambda v: f(params, u0.at[0].set(v)), u0[0], label="u[0]")
    assert_matches_fd(
        g_p.mass_body,
        lambda v: f(params._replace(mass_body=v), u0),
        params.mass_body,
        label="mass_body",
    )


@pytest.mark.parametrize(
    "field,value,needle",
    [
        ("mass_body", -1.5, "hexacopter.mass_body = -1.5: must be in (0, inf]"),
        ("k_f", float("nan"), "hexacopter.k_f = nan: must be finite"),
        (
            "inertia_body",
            (0.03, 0.0, 0.1),
            "hexacopter.inertia_body = [0.03, 0.  , 0.1 ]: must be in (0, inf]",
        ),
        (
            "inertia_body",
            (0.03, 0.04),
            "hexacopter.inertia_body = [0.03, 0.04]: must be of shape (3,)",
        ),
        ("mass_moving", (0.2, float("inf")), "hexacopter.mass_moving = [0.2, inf]: must be finite"),
        ("tau_motor", 0.0, "hexacopter.tau_motor = 0.0: must be in (0, inf]"),
        ("kp_rate", (1.0, -1.0, 1.0), "hexacopter.kp_rate = [ 1., -1.,  1.]: must be in [0, inf]"),
        ("thrust_0", 50.0, "hexacopter.thrust_0 = 50.0: must be in [0, 36.0191]"),
        (
            "omega_min",
            900.0,
            "hexacopter.omega_min = 900.0, hexacopter.omega_max = 838.0: must "
            "satisfy hexacopter.omega_min < hexacopter.omega_max",
        ),
        (
            "wings",
            4.0,
            "hexacopter.wings = 4.0: must be a field of hexacopter (unknown name; "
            "the fields are mass_body, ",
        ),
    ],
)
def test_bad_params_raise_one_line(rate_plant, field, value, needle):
    with pytest.raises(ValueError) as err:
        rate_plant.make_params(**{field: value})
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(needle), msg


def test_reversed_thrust_limits_and_bad_options_raise(rate_plant):
    with pytest.raises(
        ValueError,
        match=r"^hexacopter.thrust_min = 30.0, hexacopter.thrust_max"
        r" = 10.0: must satisfy hexacopter.thrust_min < hexacopter.thrust_max$",
    ):
        rate_plant.make_params(thrust_min=30.0, thrust_max=10.0, thrust_0=20.0)
    for kw, needle in [
        ({"dt": 0.0}, "hexacopter.dt = 0.0: must be in (0, inf]"),
        ({"dt": -1e-3}, "hexacopter.dt = -0.001: must be in (0, inf]"),
        (
            {"inner_loop": "angle"},
            "hexacopter.inner_loop = 'angle': must be one of 'rate', 'attitude'",
        ),
        ({"angle_unit": "grad"}, "hexacopter.angle_unit = 'grad'"),
        ({"cg_output": "cg"}, "hexacopter.cg_output = 'cg'"),
    ]:
        with pytest.raises(ValueError) as err:
            hexacopter(**kw)
        assert "\n" not in str(err.value) and str(err.value).startswith(needle), str(err.value)
    with pytest.raises(ValueError, match=r"^hexacopter.actuator u has shape \(4,\): must be"):
        rate_plant.actuator(jnp.zeros(4), rate_plant.make_params())
