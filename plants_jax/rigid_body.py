"""6-DOF rigid-body dynamics with a unit quaternion, and attitude conversions.

Frames: world z up (gravity along -z), body x forward, y left, z up. The quaternion
`quat = (w, x, y, z)` rotates body vectors into the world frame; `omega` is the
body angular rate. Euler angles are ZYX (yaw, pitch, roll), returned as
(roll, pitch, yaw).
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike, DTypeLike


class RigidState(NamedTuple):
    t: jax.Array  # time, s (its derivative is 1)
    pos: jax.Array  # (3,) world position, m
    vel: jax.Array  # (3,) world velocity, m/s
    quat: jax.Array  # (4,) body->world unit quaternion (w, x, y, z)
    omega: jax.Array  # (3,) body angular rate, rad/s


def rigid_state(
    pos: ArrayLike | tuple[float, ...] = (0.0, 0.0, 0.0),
    vel: ArrayLike | tuple[float, ...] = (0.0, 0.0, 0.0),
    quat: ArrayLike | tuple[float, ...] = (1.0, 0.0, 0.0, 0.0),
    omega: ArrayLike | tuple[float, ...] = (0.0, 0.0, 0.0),
    t: ArrayLike = 0.0,
    dtype: DTypeLike | None = None,
) -> RigidState:
    dtype = dtype or jnp.asarray(0.0).dtype
    a = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return RigidState(a(t), a(pos), a(vel), a(quat), a(omega))


def quat_to_dcm(q: jax.Array) -> jax.Array:
    """Body->world rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def quat_to_euler(q: jax.Array) -> jax.Array:
    """(roll, pitch, yaw), ZYX convention, of a unit quaternion."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw])


def euler_to_quat(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> jax.Array:
    """Unit quaternion (w, x, y, z) of ZYX Euler angles."""
    cr, sr = jnp.cos(roll / 2), jnp.sin(roll / 2)
    cp, sp = jnp.cos(pitch / 2), jnp.sin(pitch / 2)
    cy, sy = jnp.cos(yaw / 2), jnp.sin(yaw / 2)
    return jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def euler_rates(q: jax.Array, omega: jax.Array) -> jax.Array:
    """(roll_dot, pitch_dot, yaw_dot) from the body rate (singular at pitch = ±90°)."""
    roll, pitch, _ = quat_to_euler(q)
    sr, cr = jnp.sin(roll), jnp.cos(roll)
    tp, cp = jnp.tan(pitch), jnp.cos(pitch)
    p, qq, r = omega[0], omega[1], omega[2]
    return jnp.stack([p + (qq * sr + r * cr) * tp, qq * cr - r * sr, (qq * sr + r * cr) / cp])


def quat_derivative(q: jax.Array, omega: jax.Array) -> jax.Array:
    """dq/dt = ½ q ⊗ (0, ω) for a body rate ω."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    p, qq, r = omega[0], omega[1], omega[2]
    return 0.5 * jnp.stack(
        [
            -x * p - y * qq - z * r,
            w * p + y * r - z * qq,
            w * qq + z * p - x * r,
            w * r + x * qq - y * p,
        ]
    )


def rigid_body_derivative(
    state: RigidState,
    force_body: ArrayLike,
    torque_body: ArrayLike,
    mass: ArrayLike,
    inertia: ArrayLike,
    gravity: ArrayLike = 9.81,
    force_world: ArrayLike | None = None,
) -> RigidState:
    """Newton-Euler: body-frame force and torque about the CG, gravity added here.

    `inertia` is the 3x3 body inertia about the CG; `force_world` is an optional extra
    world-frame force (e.g. drag computed in the world frame).
    """
    dcm = quat_to_dcm(state.quat)
    f_world = dcm @ force_body
    if force_world is not None:
        f_world = f_world + force_world
    acc = f_world / mass + jnp.stack([0.0 * gravity, 0.0 * gravity, -gravity])
    jw = inertia @ state.omega
    omega_dot = jnp.linalg.solve(inertia, torque_body - jnp.cross(state.omega, jw))
    return RigidState(
        jnp.ones_like(state.t), state.vel, acc, quat_derivative(state.quat, state.omega), omega_dot
    )


def normalize_quat(state: Any) -> Any:
    """Renormalise the quaternion of any NamedTuple state with a `quat` field."""
    q = state.quat
    return state._replace(quat=q / jnp.linalg.norm(q))
