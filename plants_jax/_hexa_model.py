"""Hexacopter physics: rotor geometry, mixer, inner PID and the moving-mass Newton-Euler.

Body frame x forward, y left, z up; world z up. The state's position, velocity and
attitude are those of the frame's geometric centre O, where the frame's own CG sits;
the two moving masses are point masses at r_1 = (x_1, 0, h) and r_2 = (0, y_2, h) in
the body frame. The equations are Newton-Euler of the three bodies written about O,
with the masses' motion along their rails prescribed by their servos (the rail and
servo forces are internal). Unknowns: the body-frame acceleration a of O and ω̇:

    M a + ω̇ × S = F + M g_b − Σ m_j k_j
    S × a + J_O ω̇ = τ − ω × J_b ω + Σ m_j r_j × (g_b − k_j)
    k_j = ω × (ω × r_j) + 2 ω × ṙ_j + r̈_j,   S = Σ m_j r_j,
    J_O = J_b + Σ m_j (|r_j|² I − r_j r_jᵀ)

F, τ: thrust + drag and rotor torques (body frame, about O); g_b: gravity in body axes.

Eliminating a gives (J_O − (|S|² I − S Sᵀ)/M) ω̇ = …, whose matrix is the inertia
about the instantaneous system CG; so the CG offset, the inertia change, the gravity
and thrust moment about the shifted CG and the masses' reactions all appear.
"""

import math

import jax.numpy as jnp

from plants_jax.rigid_body import quat_derivative, quat_to_dcm, quat_to_euler

# Firefly layout (RotorS firefly.xacro): rotor i at 30° + 60° i, spins ccw, cw, ccw, ...
ROTOR_ANGLES = tuple(math.pi / 6 + i * math.pi / 3 for i in range(6))
ROTOR_SPIN = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)  # +1: ccw seen from above (reaction −z)


def allocation(params):
    """4x6 map from rotor speeds squared to [T, τx, τy, τz] (body frame, about O)."""
    dtype = params.arm.dtype
    cos = jnp.asarray([math.cos(a) for a in ROTOR_ANGLES], dtype)
    sin = jnp.asarray([math.sin(a) for a in ROTOR_ANGLES], dtype)
    spin = jnp.asarray(ROTOR_SPIN, dtype)
    x, y = params.arm * cos, params.arm * sin
    return params.k_f * jnp.stack([jnp.ones_like(x), y, -x, -params.c_m * spin])


def mixer(wrench, params, a=None):
    """Pseudo-inverse mixer: [T, τx, τy, τz] -> rotor speed² commands (unclipped).

    The rows of the allocation matrix are orthogonal for this layout (regular hexagon,
    alternating spins), so A⁺ = Aᵀ (A Aᵀ)⁻¹ with a diagonal A Aᵀ.
    """
    a = allocation(params) if a is None else a
    return jnp.sum(a * (wrench / jnp.sum(a * a, axis=1))[:, None], axis=0)


def rotor_commands(wrench, params, a=None):
    """Rotor speed commands (rad/s): the mixer clipped to [omega_min², omega_max²]."""
    w = jnp.clip(mixer(wrench, params, a), params.omega_min**2, params.omega_max**2)
    return jnp.sqrt(jnp.maximum(w, jnp.asarray(1e-12, w.dtype)))  # finite gradient at 0


def _roll(a, k):
    return jnp.concatenate([a[k:], a[:k]])


def _cross(a, b):
    """a × b with contiguous slices (cheaper to compile and vmap than per-entry indexing)."""
    return _roll(a, 1) * _roll(b, 2) - _roll(a, 2) * _roll(b, 1)


def _matvec(a, x):
    """a @ x for a 3x3 a, as multiply-adds (tiny dots vectorise badly under vmap on CPU)."""
    return a[:, 0] * x[0] + a[:, 1] * x[1] + a[:, 2] * x[2]


def _solve3(a, b):
    """Solve a 3x3 system by Cramer's rule (no LU custom call; cheap under vmap)."""
    c0, c1, c2 = a[:, 0], a[:, 1], a[:, 2]
    c12 = _cross(c1, c2)
    det = jnp.sum(c0 * c12)
    return (
        jnp.stack([jnp.sum(b * c12), jnp.sum(c0 * _cross(b, c2)), jnp.sum(c0 * _cross(c1, b))])
        / det
    )


def mass_vectors(mass_pos, mass_vel, mass_acc, params):
    """Body-frame (position, velocity, acceleration) of each mass: two tuples of (3,) vectors.

    Mass 1 rides a rail along body x, mass 2 one along body y, both at height rail_z.
    """
    z = jnp.zeros_like(mass_pos[0])
    h = params.rail_z + z
    on_x = lambda a, c: jnp.stack([a, z, c])  # noqa: E731
    on_y = lambda a, c: jnp.stack([z, a, c])  # noqa: E731
    return (
        (on_x(mass_pos[0], h), on_x(mass_vel[0], z), on_x(mass_acc[0], z)),
        (on_y(mass_pos[1], h), on_y(mass_vel[1], z), on_y(mass_acc[1], z)),
    )


def total_mass(params):
    return params.mass_body + jnp.sum(params.mass_moving)


def _point_inertia(m, r):
    """m (|r|² I − r rᵀ): a point mass's inertia about the origin."""
    return m * (jnp.sum(r * r) * jnp.eye(3, dtype=r.dtype) - r[:, None] * r[None, :])


def inertia_about_cg(masses, params, payload=None):
    """(J_cg (3,3), S = Σ m_j r_j) of the whole vehicle; `masses` from `mass_vectors`;
    `payload`: optional (mass, body position (3,)) of a fixed point payload."""
    m = params.mass_moving
    eye = jnp.eye(3, dtype=m.dtype)
    j_o = params.inertia_body[None, :] * eye
    s = jnp.zeros((3,), m.dtype)
    for j, (r, _, _) in enumerate(masses):
        j_o = j_o + _point_inertia(m[j], r)
        s = s + m[j] * r
    mtot = total_mass(params)
    if payload is not None:
        m_p, r_p = payload
        j_o = j_o + _point_inertia(m_p, r_p)
        s = s + m_p * r_p
        mtot = mtot + m_p
    return j_o - _point_inertia(1.0 / mtot, s), s


def accelerations(dcm, omega, masses, f_body, tau_body, params, payload=None):
    """(world acceleration of O, ω̇) from body-frame external force/torque about O.

    `dcm` is body->world; `masses` from `mass_vectors`; `f_body` and `tau_body`
    exclude gravity, which is applied here to every body. `payload`: optional
    (mass, body position (3,)) of a point mass fixed to the frame (a payload change);
    mass 0 adds exact zeros.
    """
    g_b = -params.gravity * dcm[2, :]  # gravity in the body frame (dcm row 2 = ẑ_body)
    mtot = total_mass(params)
    if payload is not None:
        mtot = mtot + payload[0]
    f_t = f_body + mtot * g_b
    f_r = tau_body - _cross(omega, params.inertia_body * omega)
    w2 = jnp.sum(omega * omega)
    for j, (r, rd, rdd) in enumerate(masses):
        # ω × (ω × r) = ω (ω·r) − r |ω|²
        k = omega * jnp.sum(omega * r) - r * w2 + 2.0 * _cross(omega, rd) + rdd
        f_t = f_t - params.mass_moving[j] * k
        f_r = f_r + params.mass_moving[j] * _cross(r, g_b - k)
    if payload is not None:  # fixed to the frame: ṙ = r̈ = 0
        m_p, r_p = payload
        k = omega * jnp.sum(omega * r_p) - r_p * w2
        f_t = f_t - m_p * k
        f_r = f_r + m_p * _cross(r_p, g_b - k)
    j_cg, s = inertia_about_cg(masses, params, payload)
    omega_dot = _solve3(j_cg, f_r - _cross(s, f_t) / mtot)
    acc_body = (f_t + _cross(s, omega_dot)) / mtot
    return _matvec(dcm, acc_body), omega_dot


def body_drag(dcm, vel_world, wind, params):
    """Body-frame drag force on the airflow relative to the frame (wind = air velocity)."""
    v_rel = _matvec(dcm.T, vel_world - wind)
    return -(params.drag_lin * v_rel + params.drag_quad * jnp.abs(v_rel) * v_rel)


def _yaw(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def inner_loop(state, roll_pitch_cmd, attitude_mode, params):
    """Body-rate PID (+ attitude P): (torque command (3,), ∫e', filter') in the body frame.

    attitude_mode (static): roll_pitch_cmd is an attitude command (rad) rather than a
    body-rate command (rad/s). Yaw is always held at 0 by an attitude P on the yaw rate.
    """
    if attitude_mode:
        euler = quat_to_euler(state.quat)
        pq = params.kp_att[:2] * (roll_pitch_cmd - euler[:2])
        yaw = euler[2]
    else:
        pq = roll_pitch_cmd
        yaw = _yaw(state.quat)
    r = -params.kp_att[2] * yaw
    rate_cmd = jnp.clip(
        jnp.concatenate([pq, jnp.reshape(r, (1,))]), -params.rate_max, params.rate_max
    )
    err = rate_cmd - state.omega
    d = params.d_cutoff * (state.omega - state.rate_filt)  # filtered measured ω̇
    torque = params.inertia_body * (
        params.kp_rate * err + params.ki_rate * state.rate_int - params.kd_rate * d
    )
    held = (jnp.abs(state.rate_int) >= params.rate_int_max) & (err * state.rate_int > 0)
    int_dot = jnp.where(held, jnp.zeros_like(err), err)
    return torque, int_dot, d


def rotor_wrench(rotor, alloc, rotor_gain=None):
    """[T, τx, τy, τz] of the rotors at speeds `rotor` (6,); `rotor_gain` (6,): each rotor's
    thrust (and drag torque) efficiency, 1 = nominal (a damaged or failing rotor < 1)."""
    w2 = rotor * rotor
    if rotor_gain is not None:
        w2 = rotor_gain * w2
    return jnp.sum(alloc * w2[None, :], axis=1)


def derivative(state, cmd, wind, params, attitude_mode, rotor_gain=None, payload=None):
    """state_dot of the full hexacopter (see `plants_jax.hexacopter.HexaState`).

    rotor_gain (6,), optional: rotor thrust efficiencies the mixer does not know of;
    payload, optional: (mass, body position (3,)) of a point payload fixed to the frame."""
    torque_cmd, int_dot, filt_dot = inner_loop(state, cmd.att, attitude_mode, params)
    wrench_cmd = jnp.concatenate([jnp.reshape(cmd.thrust, (1,)), torque_cmd])
    alloc = allocation(params)
    rotor_dot = (rotor_commands(wrench_cmd, params, alloc) - state.rotor) / params.tau_motor

    wrench = rotor_wrench(state.rotor, alloc, rotor_gain)
    dcm = quat_to_dcm(state.quat)
    up = jnp.asarray((0.0, 0.0, 1.0), wrench.dtype)
    f_body = wrench[0] * up + body_drag(dcm, state.vel, wind, params)

    wn, zeta = params.servo_wn, params.servo_zeta
    mass_acc = wn * wn * (cmd.mass - state.mass_pos) - 2.0 * zeta * wn * state.mass_vel
    masses = mass_vectors(state.mass_pos, state.mass_vel, mass_acc, params)
    acc, omega_dot = accelerations(dcm, state.omega, masses, f_body, wrench[1:], params, payload)
    return type(state)(
        t=jnp.ones_like(state.t),
        pos=state.vel,
        vel=acc,
        quat=quat_derivative(state.quat, state.omega),
        omega=omega_dot,
        rotor=rotor_dot,
        mass_pos=state.mass_vel,
        mass_vel=mass_acc,
        rate_int=int_dot,
        rate_filt=filt_dot,
    )
