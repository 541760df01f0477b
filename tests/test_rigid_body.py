"""Shared rigid-body and integrator pieces: free fall, torque-free rotation, attitude maths."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plants_jax.integrate import rk4_step
from plants_jax.rigid_body import (
    RigidState,
    euler_rates,
    euler_to_quat,
    normalize_quat,
    quat_derivative,
    quat_to_dcm,
    quat_to_euler,
    rigid_body_derivative,
    rigid_state,
)

G = 9.81
# asymmetric, not diagonal: principal axes rotated away from the body axes
_ROT = np.asarray(quat_to_dcm(euler_to_quat(0.3, -0.5, 0.8)))
INERTIA = _ROT @ np.diag([0.0348, 0.0459, 0.0977]) @ _ROT.T


def _simulate(f, state, dt, n, normalize=False):
    def body(s, _):
        s = rk4_step(f, s, dt)
        return (normalize_quat(s) if normalize else s), s

    return jax.jit(lambda s: jax.lax.scan(body, s, None, length=n))(state)


def test_free_fall_accelerates_at_g():
    s0 = rigid_state(pos=(1.0, 2.0, 3.0), vel=(0.5, 0.0, 0.0), omega=(0.4, -0.2, 0.1))
    zero, j = jnp.zeros(3), jnp.asarray(INERTIA)
    d = rigid_body_derivative(s0, zero, zero, 1.3, j, gravity=G)
    np.testing.assert_allclose(d.vel, [0.0, 0.0, -G], atol=1e-15)
    f = lambda s: rigid_body_derivative(s, zero, zero, 1.3, j, gravity=G)  # noqa: E731
    s, _ = _simulate(f, s0, 0.01, 100)
    t = 1.0
    np.testing.assert_allclose(s.t, t, rtol=1e-12)
    np.testing.assert_allclose(s.pos, [1.0 + 0.5 * t, 2.0, 3.0 - 0.5 * G * t * t], rtol=1e-12)
    np.testing.assert_allclose(s.vel, [0.5, 0.0, -G * t], rtol=1e-12, atol=1e-12)


def test_body_force_is_rotated_to_world():
    q = euler_to_quat(0.0, jnp.pi / 2, 0.0)  # +90° about +y: body x points down (-z world)
    s0 = rigid_state(quat=q)
    d = rigid_body_derivative(
        s0, jnp.asarray([2.0, 0.0, 0.0]), jnp.zeros(3), 2.0, jnp.eye(3), gravity=0.0
    )
    np.testing.assert_allclose(d.vel, [0.0, 0.0, -1.0], atol=1e-12)


@pytest.fixture(scope="module")
def tumbling():
    """10 s of torque-free rotation, ω about no principal axis, quaternion not renormalised."""
    j = jnp.asarray(INERTIA)
    zero = jnp.zeros(3)
    f = lambda s: rigid_body_derivative(s, zero, zero, 1.0, j, gravity=0.0)  # noqa: E731
    s0 = rigid_state(omega=(1.5, -2.0, 0.7))
    _, traj = _simulate(f, s0, 1e-3, 10_000)
    return s0, traj


def _energy_momentum(quat, omega):
    h_body = omega @ INERTIA.T
    energy = 0.5 * np.sum(omega * h_body, axis=-1)
    dcm = np.asarray(jax.vmap(quat_to_dcm)(jnp.asarray(quat)))
    h_world = np.einsum("nij,nj->ni", dcm, h_body)
    return energy, h_world


def test_torque_free_rotation_conserves_energy_and_momentum(tumbling):
    s0, traj = tumbling
    omega, quat = np.asarray(traj.omega), np.asarray(traj.quat)
    assert np.ptp(omega[:, 0]) > 0.1  # the rate really changes
    e, h = _energy_momentum(quat, omega)
    e0, h0 = _energy_momentum(np.asarray(s0.quat)[None], np.asarray(s0.omega)[None])
    assert np.max(np.abs(e / e0[0] - 1.0)) <= 1e-6
    h_mag = np.linalg.norm(h, axis=1)
    assert np.max(np.abs(h_mag / np.linalg.norm(h0[0]) - 1.0)) <= 1e-6
    # the world-frame angular momentum vector itself is fixed
    assert np.max(np.linalg.norm(h - h0, axis=1)) / np.linalg.norm(h0[0]) <= 1e-6


def test_quaternion_stays_unit(tumbling):
    _, traj = tumbling
    norms = np.linalg.norm(np.asarray(traj.quat), axis=1)
    assert np.max(np.abs(norms - 1.0)) < 1e-8  # RK4 alone, no renormalisation
    s = normalize_quat(RigidState(*[jnp.asarray(x[-1]) for x in traj]))
    assert abs(float(jnp.linalg.norm(s.quat)) - 1.0) < 1e-15


def test_euler_quaternion_round_trip_and_dcm_orthonormal():
    angles = np.array([[0.1, -0.2, 0.3], [-1.0, 0.7, 2.5], [2.0, -1.2, -3.0]])
    for a in angles:
        q = euler_to_quat(*a)
        np.testing.assert_allclose(quat_to_euler(q), a, atol=1e-12)
        r = np.asarray(quat_to_dcm(q))
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
        # ZYX: R = Rz(yaw) Ry(pitch) Rx(roll)
        cr, sr, cp, sp, cy, sy = (
            np.cos(a[0]),
            np.sin(a[0]),
            np.cos(a[1]),
            np.sin(a[1]),
            np.cos(a[2]),
            np.sin(a[2]),
        )
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        np.testing.assert_allclose(r, rz @ ry @ rx, atol=1e-12)


def test_attitude_kinematics_match_finite_differences():
    q = euler_to_quat(0.3, -0.4, 1.1)
    w = jnp.asarray([0.7, -0.3, 0.5])
    h = 1e-6
    qdot = quat_derivative(q, w)
    # Ṙ = R [ω]x
    rdot = (quat_to_dcm(q + h * qdot) - quat_to_dcm(q - h * qdot)) / (2 * h)
    wx = jnp.asarray([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    np.testing.assert_allclose(rdot, quat_to_dcm(q) @ wx, atol=1e-8)
    edot = (quat_to_euler(q + h * qdot) - quat_to_euler(q - h * qdot)) / (2 * h)
    np.testing.assert_allclose(euler_rates(q, w), edot, atol=1e-8)


def test_rk4_substeps_and_pytrees():
    # exponential decay on a pytree: n_sub = 4 is four steps of dt/4
    f = lambda s: {"a": -s["a"], "b": (-2.0 * s["b"][0],)}  # noqa: E731
    s0 = {"a": jnp.asarray(1.0), "b": (jnp.asarray([1.0, 2.0]),)}
    one = rk4_step(f, s0, 0.1, 4)
    four = s0
    for _ in range(4):
        four = rk4_step(f, four, 0.025)
    np.testing.assert_allclose(one["a"], four["a"], rtol=1e-14)
    np.testing.assert_allclose(one["b"][0], four["b"][0], rtol=1e-14)
    np.testing.assert_allclose(one["a"], np.exp(-0.1), rtol=1e-9)
