"""Bio-inspired four-wing flapping MAV (the paper's BIFW MAV) as pure JAX dynamics.

Four independently driven wings with quasi-steady blade-element aerodynamics
(`_fwmav_aero`), each wing's force applied at its fixed centre of pressure
(wing 1 front-left, 2 rear-left, 3 front-right, 4 rear-right), on a 6-DOF rigid
body (`rigid_body`). Two fidelities share the params: "resolved" simulates the
wingbeat (the phase theta = 2 pi f t comes from the state's time), "averaged" uses
the wingbeat-mean force and moment of the current state (a fixed phase
quadrature with the body state frozen). attitude="hold" adds a fixed PD loop on
roll/pitch/yaw acting on differential amplitudes and phases; "free" has none.
The outer loop channel is the height "z" through the collective amplitude.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from gcjax import validate as v
from plants_jax._fwmav_aero import COEFFICIENTS, wing_force
from plants_jax._fwmav_params import DEFAULTS, FwmavParams, make_params
from plants_jax._interface import EventModel, Plant
from plants_jax.integrate import rk4_step
from plants_jax.rigid_body import (
    RigidState,
    normalize_quat,
    quat_derivative,
    quat_to_dcm,
    rigid_state,
)

__all__ = [
    "FwmavActuator",
    "FwmavParams",
    "actuator_from_wings",
    "forces_and_moments",
    "fwmav",
    "EVENTS",
    "hover_trim",
    "make_params",
    "payload_params",
    "mean_vertical_force",
    "DEFAULTS",
    "WING_SIDE",
    "WING_FRONT",
    "WING_DIAG",
    "DT_RESOLVED",
    "DT_AVERAGED",
]

FIDELITIES = ("resolved", "averaged")
ATTITUDES = ("hold", "free")
# wing order 1 front-left, 2 rear-left, 3 front-right, 4 rear-right
WING_SIDE = (1.0, 1.0, -1.0, -1.0)  # +1 left (body +y)
WING_FRONT = (1.0, -1.0, 1.0, -1.0)  # +1 front (body +x)
WING_DIAG = (1.0, -1.0, -1.0, 1.0)  # +1 for wings 1 and 4 (Table I's yaw pairs)
DT_RESOLVED = 8.0e-4  # s, <= 1/(50 f) at f = 23 Hz
DT_AVERAGED = 2.0e-2  # s, 25x larger; the averaged roll damping (~40 1/s) limits RK4 here
# Sign of the yaw moment per unit of differential phase (wings 1,4 up, wings 2,3 down),
# measured from hover with the default kinematics (see docs/plant_fwmav.md).
_YAW_SIGN = 1.0


class FwmavActuator(NamedTuple):
    amplitude: jax.Array  # (4,) stroke amplitudes phi_a, rad
    phase: jax.Array  # (4,) pitching-plunging phases Psi, rad


def _const(values, dtype):
    return jnp.asarray(values, dtype)


def actuator_from_wings(
    amplitudes: ArrayLike, phases: ArrayLike, params: FwmavParams
) -> FwmavActuator:
    """Drive the four wings individually: amplitudes (4,), phases (4,), rad."""
    dtype = params.mass.dtype
    amp = jnp.broadcast_to(jnp.asarray(amplitudes, dtype), (4,))
    ph = jnp.broadcast_to(jnp.asarray(phases, dtype), (4,))
    return FwmavActuator(amp, ph)


def _geometry(p):
    """Centres of pressure and wing roots relative to the CG: 3-tuples of (4,) arrays."""
    dtype = p.mass.dtype
    side, front = _const(WING_SIDE, dtype), _const(WING_FRONT, dtype)
    zero = jnp.zeros((4,), dtype)
    cp = (front * p.cp_x - p.cg_x, side * p.cp_y - p.cg_y, zero - p.cg_z)
    root = (front * p.cp_x - p.cg_x, zero - p.cg_y, zero - p.cg_z)
    return cp, root


def _attitude_hold(dcm, omega, act, p):
    """Fixed PD inner loop: differential amplitudes for roll/pitch, differential phase for yaw.

    The angle errors are the DCM entries sin(roll) cos(pitch), sin(pitch) and
    sin(yaw) cos(pitch) (the small-angle Euler angles, smooth everywhere, no
    transcendental functions); the rate errors are the body rates.
    """
    dtype = p.mass.dtype
    roll, pitch, yaw = dcm[2, 1], -dcm[2, 0], dcm[1, 0]
    rate_p, rate_q, rate_r = omega[0], omega[1], omega[2]
    # roll > 0 is right wing down: more lift on the right wings (d_roll < 0 on the left)
    d_roll = jnp.clip(-(p.kp_roll * roll + p.kd_roll * rate_p), -p.att_amp_max, p.att_amp_max)
    # pitch > 0 (rotation about body y-left) is nose down: more lift on the front wings
    d_pitch = jnp.clip(p.kp_pitch * pitch + p.kd_pitch * rate_q, -p.att_amp_max, p.att_amp_max)
    d_yaw = jnp.clip(
        -_YAW_SIGN * (p.kp_yaw * yaw + p.kd_yaw * rate_r), -p.att_phase_max, p.att_phase_max
    )
    amp = act.amplitude + _const(WING_SIDE, dtype) * d_roll + _const(WING_FRONT, dtype) * d_pitch
    return FwmavActuator(amp, act.phase + _const(WING_DIAG, dtype) * d_yaw)


def forces_and_moments(
    state: RigidState,
    act: FwmavActuator,
    wind: ArrayLike,
    params: FwmavParams,
    fidelity: str = "averaged",
    coefficients: str = "wang",
    n_phase: int = 16,
    dcm: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Aerodynamic force and moment about the CG (body frame, (3,) each) of the four wings.

    resolved: at the state's time; averaged: the mean over a wingbeat with the body
    state frozen (n_phase equally spaced phases). The amplitudes are used as given (the
    plant's dynamics clip them to [amp_min, amp_max] first). `dcm`: body->world, if known.
    """
    v.choice("fidelity", fidelity, FIDELITIES)
    v.choice("coefficients", coefficients, COEFFICIENTS)
    p = params
    dtype = p.mass.dtype
    dcm = quat_to_dcm(state.quat) if dcm is None else dcm
    v_body = dcm.T @ state.vel
    wind_body = dcm.T @ jnp.asarray(wind, dtype)
    cp, root = _geometry(p)
    row = lambda x: jnp.reshape(x, (1, 4))  # noqa: E731
    amp = row(act.amplitude)
    if fidelity == "resolved":
        theta = jnp.reshape(2.0 * jnp.pi * p.frequency * state.t, (1, 1))
    else:
        theta = jnp.reshape(
            (2.0 * jnp.pi / n_phase) * jnp.arange(n_phase, dtype=dtype), (n_phase, 1)
        )
    f = wing_force(
        theta,
        amp,
        row(act.phase),
        row(_const(WING_SIDE, dtype)),
        tuple(row(x) for x in root),
        tuple(v_body),
        tuple(state.omega),
        tuple(wind_body),
        p,
        coefficients,
    )
    f = tuple(jnp.mean(x, axis=0) for x in f)  # (4,) per component: mean over the phases
    m = (cp[1] * f[2] - cp[2] * f[1], cp[2] * f[0] - cp[0] * f[2], cp[0] * f[1] - cp[1] * f[0])
    return (jnp.stack([jnp.sum(x) for x in f]), jnp.stack([jnp.sum(x) for x in m]))


def payload_params(p: FwmavParams, mass: ArrayLike, pos: jax.Array) -> FwmavParams:
    """Params with a point payload `mass` (kg) at body position `pos` (3,) on board: total
    mass, CG (moments act about it) and the principal inertias about the new CG by the
    parallel-axis theorem (products of inertia dropped: exact for an offset along one
    axis). mass = 0 returns every field bit for bit (c' = c + 0, I' = I + 0)."""
    m_new = p.mass + mass
    c = (p.cg_x, p.cg_y, p.cg_z)
    c_new = tuple(ci + mass * (ri - ci) / m_new for ci, ri in zip(c, (pos[0], pos[1], pos[2])))
    d_body = tuple(ci - cn for ci, cn in zip(c, c_new))  # old CG from the new one
    d_load = tuple(pos[i] - c_new[i] for i in range(3))  # payload from the new CG

    def axis(i_old, a, b):
        return (
            i_old
            + p.mass * (d_body[a] * d_body[a] + d_body[b] * d_body[b])
            + mass * (d_load[a] * d_load[a] + d_load[b] * d_load[b])
        )

    return p._replace(
        mass=m_new,
        cg_x=c_new[0],
        cg_y=c_new[1],
        cg_z=c_new[2],
        inertia_xx=axis(p.inertia_xx, 1, 2),
        inertia_yy=axis(p.inertia_yy, 0, 2),
        inertia_zz=axis(p.inertia_zz, 0, 1),
    )


def _make_dynamics(fidelity, attitude, coefficients, n_phase, clip=True):
    def dynamics(state, act, wind, params, ex=None):
        """ex (plants_jax.events.EventInputs, optional): payload on board, and each wing's
        amplitude authority (the stroke it achieves = gain x the commanded, clipped one)."""
        p = params
        if ex is not None:  # the barrier keeps XLA from fusing (and so rounding) the
            # nominal arithmetic differently when the payload is 0 (bit-identity)
            p = jax.lax.optimization_barrier(
                payload_params(params, ex.payload_mass, ex.payload_pos)
            )
        dcm = quat_to_dcm(state.quat)
        if attitude == "hold":
            act = _attitude_hold(dcm, state.omega, act, p)
        if clip:  # the stroke limits
            act = act._replace(amplitude=jnp.clip(act.amplitude, p.amp_min, p.amp_max))
        if ex is not None:
            act = act._replace(amplitude=act.amplitude * ex.gain)
        force, moment = forces_and_moments(
            state, act, wind, p, fidelity, coefficients, n_phase, dcm
        )
        return _newton_euler_diag(state, dcm, force, moment, p)

    return dynamics


def _newton_euler_diag(state, dcm, force, moment, p):
    """`rigid_body.rigid_body_derivative` for a principal-axis inertia, without its 3x3 solve
    (a batched LAPACK solve under vmap made it the most expensive part of a step on CPU)."""
    inertia = jnp.stack([p.inertia_xx, p.inertia_yy, p.inertia_zz])
    zero = 0.0 * p.gravity
    acc = dcm @ force / p.mass + jnp.stack([zero, zero, -p.gravity])
    omega_dot = (moment - jnp.cross(state.omega, inertia * state.omega)) / inertia
    return RigidState(
        jnp.ones_like(state.t), state.vel, acc, quat_derivative(state.quat, state.omega), omega_dot
    )


def _check_static(fidelity, attitude, coefficients, n_phase):
    v.choice("fwmav.fidelity", fidelity, FIDELITIES)
    v.choice("fwmav.attitude", attitude, ATTITUDES)
    v.choice("fwmav.coefficients", coefficients, COEFFICIENTS)
    return v.integer("fwmav.n_phase", n_phase, lo=4)


def fwmav(
    fidelity: str = "averaged",
    attitude: str = "hold",
    coefficients: str = "wang",
    n_phase: int = 16,
) -> Plant:
    """The four-wing flapping MAV as a `Plant` with one loop channel, the height "z".

    fidelity: "resolved" (wingbeat simulated, dt = 0.8 ms) or "averaged" (wingbeat-mean
    forces by an n_phase-point quadrature, dt = 20 ms). attitude: "hold" (fixed PD inner
    loop on roll/pitch/yaw) or "free". coefficients: "wang" (Wang 2004) or "dickinson"
    (Dickinson 1999 fits). The actuator maps u to all four amplitudes,
    phi_a = clip(amp0 + k_u u, amp_min, amp_max), phases = params.phase.
    """
    n_phase = _check_static(fidelity, attitude, coefficients, n_phase)

    def init_state(params):
        dtype = params.mass.dtype
        s = rigid_state(dtype=dtype)
        return s._replace(pos=jnp.stack([0.0 * params.z0, 0.0 * params.z0, params.z0]))

    def actuator(u, params):
        dtype = params.mass.dtype
        raw = params.amp0 + params.k_u * jnp.reshape(jnp.asarray(u, dtype), ())
        amp = jnp.clip(raw, params.amp_min, params.amp_max)
        sat = jnp.reshape((raw < params.amp_min) | (raw > params.amp_max), (1,))
        return actuator_from_wings(amp, params.phase, params), sat

    def outputs(state, params):
        return jnp.reshape(state.pos[2], (1,)), jnp.reshape(state.vel[2], (1,))

    dt = DT_RESOLVED if fidelity == "resolved" else DT_AVERAGED
    dynamics = _make_dynamics(fidelity, attitude, coefficients, n_phase)
    return Plant(
        "fwmav",
        ("z",),
        make_params,
        init_state,
        dynamics,
        actuator,
        outputs,
        normalize_quat,
        dt,
        dynamics,
        EVENTS,
    )


def _principal_inertia(params):
    """Host-side (float64): the randomisation's triangle-inequality check reads it."""
    return np.asarray([params.inertia_xx, params.inertia_yy, params.inertia_zz], float)


#: the payload and wing-fault model of `dynamics_ev` (plants_jax.events)
EVENTS = EventModel(
    4,
    "wing (1 front-left, 2 rear-left, 3 front-right, 4 rear-right; 0-based)",
    _principal_inertia,
    (("inertia", ("inertia_xx", "inertia_yy", "inertia_zz")),),
)


def _hover_state(params):
    return rigid_state(pos=(0.0, 0.0, 0.0), dtype=params.mass.dtype)


def mean_vertical_force(
    amplitude: ArrayLike,
    params: FwmavParams,
    fidelity: str = "averaged",
    coefficients: str = "wang",
    n_phase: int = 16,
    n_beats: int = 4,
    steps_per_beat: int = 64,
) -> jax.Array:
    """Wingbeat-mean vertical force (N, world z) at hover with all four amplitudes equal.

    averaged: the frozen-body quadrature at rest. resolved: the body is released at rest
    and flown free (no inner loop, no wind) for n_beats wingbeats at dt = 1/(steps_per_beat f);
    the mean force is m (vz(T) - vz(0)) / T + m g.
    """
    p = params
    dtype = p.mass.dtype
    act = actuator_from_wings(amplitude, p.phase, p)
    wind = jnp.zeros((3,), dtype)
    s0 = _hover_state(p)
    if fidelity == "averaged":
        force, _ = forces_and_moments(s0, act, wind, p, "averaged", coefficients, n_phase)
        return (quat_to_dcm(s0.quat) @ force)[2]
    f = _make_dynamics("resolved", "free", coefficients, n_phase, clip=False)
    period = 1.0 / p.frequency
    dt = period / steps_per_beat

    def one(s, _):
        s = rk4_step(lambda x: f(x, act, wind, p), s, dt)
        return normalize_quat(s), None

    s1, _ = jax.lax.scan(one, s0, None, length=n_beats * steps_per_beat)
    return p.mass * ((s1.vel[2] - s0.vel[2]) / (n_beats * period) + p.gravity)


def hover_trim(
    params: FwmavParams,
    fidelity: str = "averaged",
    coefficients: str = "wang",
    n_phase: int = 16,
    n_beats: int = 4,
    n_iter: int = 6,
) -> jax.Array:
    """Collective amplitude (rad) whose wingbeat-mean vertical force equals m g.

    fidelity: "averaged" (frozen-body quadrature) or "resolved" (n_beats simulated
    wingbeats, see `mean_vertical_force`). The amplitude limits are not applied, so a
    trim beyond amp_max shows as such (the result is clipped to (0.01, pi/2) only).
    Lift grows about as amplitude^2, so the fixed-point iteration
    phi <- phi sqrt(m g / F(phi)) converges in a few steps (contraction ~ |1 - p/2|,
    p = dlnF/dlnphi ~ 2). Pure JAX: jit- and vmap-able over params.
    """
    v.choice("fidelity", fidelity, FIDELITIES)
    p = params
    weight = p.mass * p.gravity

    def body(_, phi):
        force = mean_vertical_force(phi, p, fidelity, coefficients, n_phase, n_beats)
        ratio = jnp.maximum(force, 1e-3 * weight) / weight
        return jnp.clip(phi / jnp.sqrt(ratio), 1e-2, math.pi / 2)

    return jax.lax.fori_loop(0, n_iter, body, p.amp0)
