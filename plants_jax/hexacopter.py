"""Over-actuated hexacopter with two moving masses (the paper's UNSW@ADFA plant, rebuilt).

6-DOF rigid frame (RotorS Firefly figures), six rotors at 60° with alternating spin,
k_f ω² thrust and k_m ω² drag torque, first-order motor lag, body drag on the relative
airflow, a pseudo-inverse mixer, a fixed inner body-rate PID with yaw held at 0, and
two servo-driven point masses on body-x and body-y rails that shift the CG.

Outer loop channels ("z", "roll", "pitch", "cg_x", "cg_y"): u[0] collective thrust,
u[1:3] roll/pitch commands to the inner loop, u[3:5] mass position commands. Every
channel's sign is chosen so that a larger u raises that channel's output y. Physics
and choices: docs/plant_hexacopter.md; equations: plants_jax/_hexa_model.py.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import validate as v
from plants_jax._hexa_model import derivative, total_mass
from plants_jax._hexa_params import HexaParams, make_params
from plants_jax._interface import EventModel, Plant
from plants_jax.rigid_body import euler_rates, normalize_quat, quat_to_euler

__all__ = [
    "HexaState",
    "HexaCommand",
    "HexaParams",
    "EVENTS",
    "hexacopter",
    "hover_omega",
    "hover_trim",
]

CHANNELS = ("z", "roll", "pitch", "cg_x", "cg_y")


class HexaState(NamedTuple):
    t: jax.Array  # s
    pos: jax.Array  # (3,) world position of the frame centre O, m (z up)
    vel: jax.Array  # (3,) world velocity of O, m/s
    quat: jax.Array  # (4,) body->world unit quaternion (w, x, y, z)
    omega: jax.Array  # (3,) body angular rate, rad/s
    rotor: jax.Array  # (6,) rotor speeds, rad/s
    mass_pos: jax.Array  # (2,) x of the x-rail mass, y of the y-rail mass (body), m
    mass_vel: jax.Array  # (2,) m/s
    rate_int: jax.Array  # (3,) integrals of the body-rate errors, rad
    rate_filt: jax.Array  # (3,) low-passed body rate (state of the derivative filter), rad/s


class HexaCommand(NamedTuple):
    """Physical commands after the actuator map (internal units)."""

    thrust: jax.Array  # () collective thrust command, N
    att: jax.Array  # (2,) roll, pitch: body-rate command (rad/s) or attitude (rad)
    mass: jax.Array  # (2,) mass position commands (x_1, y_2), m, body frame


def hover_omega(params: HexaParams) -> jax.Array:
    """Rotor speed that hovers the whole vehicle: (m_body + Σ m_j) g = 6 k_f ω²."""
    return jnp.sqrt(total_mass(params) * params.gravity / (6.0 * params.k_f))


def hover_trim(params: HexaParams) -> jax.Array:
    """u (5,) that hovers level with the masses centred: thrust = (m_body + Σ m_j) g."""
    u_z = (total_mass(params) * params.gravity - params.thrust_0) / params.thrust_gain
    return jnp.concatenate([jnp.reshape(u_z, (1,)), jnp.zeros((4,), u_z.dtype)])


#: The hexacopter's reference presets (the paper's figures are not in its text, so the set
#: is ours, of the paper's kinds): altitude in m, roll and pitch in degrees, the plant's
#: default `angle_unit` (`gcjax.references.scale_reference(p, DEG)` for "rad"). Ids are
#: `hexa_<channel tag>_...`; pass as `make_reference(id, presets=REFERENCES)`.
REFERENCES = {
    "hexa_alt_step2": dict(kind="step", t1=2.0, a1=2.0, t2=2.0, a2=0.0),
    "hexa_alt_step_1_2": dict(kind="step", t1=0.0, a1=1.0, t2=20.0, a2=1.0),
    "hexa_alt_sq01_a1": dict(kind="square", freq=0.1, amp=1.0),
    "hexa_alt_sine01_a1": dict(kind="sine", freq=0.1, amp=1.0),
    **{
        name.format(axis=axis): fields
        for axis in ("roll", "pitch")
        for name, fields in (
            ("hexa_{axis}_step5", dict(kind="step", t1=2.0, a1=5.0, t2=2.0, a2=0.0)),
            ("hexa_{axis}_sq01_a5", dict(kind="square", freq=0.1, amp=5.0)),
            ("hexa_{axis}_sq02_pm5", dict(kind="square", freq=0.2, amp=10.0, offset=-5.0)),
            ("hexa_{axis}_sine02_a5", dict(kind="sine", freq=0.2, amp=5.0)),
        )
    },
    # the learning ablation's held-out references (configs/ablation_hexacopter.toml):
    # fixed before any tuning, kinds and levels no training run has
    "hexa_alt_ho_chirp": dict(kind="sine", freq=0.05, chirp_rate=0.005, amp=0.5),
    "hexa_alt_ho_msine": dict(
        kind="sine", freq=0.07, amp=0.6, amp2=0.3, freq2=0.19, amp3=0.15, freq3=0.31
    ),
    "hexa_alt_ho_step_1_3": dict(kind="step", t1=2.0, a1=1.5, t2=20.0, a2=-1.0),
    "hexa_alt_ho_sq005_a05": dict(kind="square", freq=0.05, amp=0.5),
    **{
        name.format(axis=axis): fields
        for axis in ("roll", "pitch")
        for name, fields in (
            ("hexa_{axis}_ho_chirp", dict(kind="sine", freq=0.05, chirp_rate=0.01, amp=3.0)),
            (
                "hexa_{axis}_ho_msine",
                dict(kind="sine", freq=0.11, amp=4.0, amp2=2.0, freq2=0.29, amp3=1.0, freq3=0.47),
            ),
            ("hexa_{axis}_ho_step_3_m2", dict(kind="step", t1=2.0, a1=3.0, t2=20.0, a2=-5.0)),
            ("hexa_{axis}_ho_sq005_a8", dict(kind="square", freq=0.05, amp=8.0)),
        )
    },
}
#: channel -> the ids of its presets
REFERENCE_SETS = {
    ch: tuple(k for k in REFERENCES if k.startswith(f"hexa_{tag}_"))
    for ch, tag in (("altitude", "alt"), ("roll", "roll"), ("pitch", "pitch"))
}


def _init_state(params):
    """Hover at z0: rotors at the hover speed, everything else at rest."""
    z = jnp.zeros_like(params.z0)
    z3 = jnp.zeros((3,), z.dtype)
    z2 = jnp.zeros((2,), z.dtype)
    w = jnp.clip(hover_omega(params), params.omega_min, params.omega_max)
    return HexaState(
        t=z,
        pos=jnp.stack([z, z, params.z0]),
        vel=z3,
        quat=jnp.asarray([1.0, 0.0, 0.0, 0.0], z.dtype),
        omega=z3,
        rotor=jnp.full((6,), w, z.dtype),
        mass_pos=z2,
        mass_vel=z2,
        rate_int=z3,
        rate_filt=z3,
    )


def _actuator(u, params, ang, attitude_mode):
    """(HexaCommand, saturated[5]) of the five channels' u (ang: output units per rad)."""
    u = jnp.asarray(u, params.thrust_0.dtype)
    if u.shape != (5,):  # static: checked while tracing
        raise ValueError(
            f"hexacopter.actuator u has shape {u.shape}: must be (5,), one "
            f"entry per channel {CHANNELS}"
        )
    t_raw = params.thrust_0 + params.thrust_gain * u[0]
    thrust = jnp.clip(t_raw, params.thrust_min, params.thrust_max)
    att_raw = params.att_gain * u[1:3] / ang
    lim = params.att_max if attitude_mode else params.rate_max[:2]
    att = jnp.clip(att_raw, -lim, lim)
    sign = jnp.asarray([1.0, -1.0], u.dtype)  # cg_y: +u moves the mass to −y
    m_raw = params.cg_gain * sign * u[3:5]
    mass = jnp.clip(m_raw, -params.rail_limit, params.rail_limit)
    sat = jnp.concatenate(
        [
            jnp.reshape((t_raw < params.thrust_min) | (t_raw > params.thrust_max), (1,)),
            jnp.abs(att_raw) > lim,
            jnp.abs(m_raw) > params.rail_limit,
        ]
    )
    return HexaCommand(thrust, att, mass), sat


def _outputs(state, ang, cg_output):
    """(y, ydot) of the five channels: altitude, roll and pitch in output units (ang per
    rad), and the CG channels as `cg_output` says."""
    rp = quat_to_euler(state.quat)[:2] * ang
    rp_dot = euler_rates(state.quat, state.omega)[:2] * ang
    if cg_output == "attitude":
        cg, cg_dot = rp[::-1], rp_dot[::-1]  # cg_x -> pitch, cg_y -> roll
    else:
        sign = jnp.asarray([1.0, -1.0], state.mass_pos.dtype)
        cg, cg_dot = sign * state.mass_pos, sign * state.mass_vel
    y = jnp.concatenate([state.pos[2:], rp, cg])
    ydot = jnp.concatenate([state.vel[2:], rp_dot, cg_dot])
    return y, ydot


def hexacopter(
    dt: float = 0.005,
    inner_loop: str = "rate",
    angle_unit: str = "deg",
    cg_output: str = "attitude",
) -> Plant:
    """Build the hexacopter plant.

    dt: default step, s. inner_loop: "rate" (u_roll, u_pitch are body-rate commands
    to the inner PID; the outer loop is the attitude loop, as in the paper) or
    "attitude" (they are attitude commands to an inner P + rate PID). angle_unit:
    "deg" (the paper's attitude references) or "rad" for the roll/pitch outputs and
    commands; the state is always SI/radians. cg_output: "attitude" (cg_x reports
    pitch, cg_y roll: the CG loops help the attitude loops, as the paper describes) or
    "mass" (they report the mass positions; cg_y as rightward travel −y_2).
    """
    v.positive("hexacopter.dt", dt)
    v.choice("hexacopter.inner_loop", inner_loop, ("rate", "attitude"))
    v.choice("hexacopter.angle_unit", angle_unit, ("deg", "rad"))
    v.choice("hexacopter.cg_output", cg_output, ("attitude", "mass"))
    attitude_mode = inner_loop == "attitude"
    ang = 180.0 / math.pi if angle_unit == "deg" else 1.0  # output units per rad

    def actuator(u, params):
        return _actuator(u, params, ang, attitude_mode)

    def dynamics(state, cmd, wind, params):
        return derivative(state, cmd, wind, params, attitude_mode)

    def dynamics_ev(state, cmd, wind, params, ex):
        """Under scenario events: rotor thrust efficiencies ex.gain (6,) (the mixer is not
        told) and a point payload ex.payload_mass at ex.payload_pos (body frame, from O)."""
        return derivative(
            state,
            cmd,
            wind,
            params,
            attitude_mode,
            rotor_gain=ex.gain,
            payload=(ex.payload_mass, ex.payload_pos),
        )

    def outputs(state, params):
        return _outputs(state, ang, cg_output)

    return Plant(
        "hexacopter",
        CHANNELS,
        make_params,
        _init_state,
        dynamics,
        actuator,
        outputs,
        normalize_quat,
        float(dt),
        dynamics_ev,
        EVENTS,
    )


#: the payload and rotor-fault model of `dynamics_ev` (plants_jax.events)
EVENTS = EventModel(
    6,
    "rotor (at 30 + 60 i deg, 0-based)",
    lambda params: np.asarray(params.inertia_body, float),
    (
        ("mass", ("mass_body",)),
        ("inertia", ("inertia_body",)),
        ("inertia_xx", (("inertia_body", 0),)),
        ("inertia_yy", (("inertia_body", 1),)),
        ("inertia_zz", (("inertia_body", 2),)),
    ),
)
