"""Hexacopter parameters: defaults with their sources, and host-side validation.

Airframe, rotor and motor figures are RotorS's Firefly (ethz-asl/rotors_simulator,
rotors_description/urdf/firefly.xacro). Moving-mass figures follow the spec (about
0.2 kg, rails of about ±0.1 m) and LARICS's MMC-UAV (larics/mmuav_gazebo,
mmcuav.base.urdf.xacro: mm_mass 0.208 kg, mm_ver_offset 0). Everything marked
"ours" is an engineering choice documented in docs/plant_hexacopter.md.
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import validate as v

_K_F = 8.54858e-6  # N/(rad/s)^2, Firefly motor_constant
_OMEGA_MAX = 838.0  # rad/s, Firefly max_rot_velocity


class HexaParams(NamedTuple):
    # airframe (RotorS Firefly)
    mass_body: jax.Array  # kg, frame without the two moving masses
    inertia_body: jax.Array  # (3,) kg m^2, principal inertia of the frame about its centre
    arm: jax.Array  # m, rotor distance from the centre
    k_f: jax.Array  # N/(rad/s)^2, thrust k_f w^2
    c_m: jax.Array  # m, moment constant: drag torque k_m w^2 with k_m = c_m k_f
    tau_motor: jax.Array  # s, first-order motor lag
    omega_min: jax.Array  # rad/s, rotor speed limits
    omega_max: jax.Array
    # moving masses (x-rail mass, y-rail mass)
    mass_moving: jax.Array  # (2,) kg
    rail_limit: jax.Array  # (2,) m, each mass commanded within ±rail_limit
    rail_z: jax.Array  # m, height of the rails above the centre (negative: below)
    servo_wn: jax.Array  # rad/s, servo natural frequency (second order)
    servo_zeta: jax.Array  # servo damping ratio (>= 1: no overshoot from rest)
    # aerodynamics and environment
    drag_lin: jax.Array  # (3,) N/(m/s), body-axis linear (rotor) drag on the airflow
    drag_quad: jax.Array  # (3,) N/(m/s)^2, body-axis quadratic (parasitic) drag
    gravity: jax.Array  # m/s^2
    # inner loop (fixed PID on body rates; P on attitude; torque = J (kp e + ki ∫e - kd d))
    kp_rate: jax.Array  # (3,) 1/s
    ki_rate: jax.Array  # (3,) 1/s^2
    kd_rate: jax.Array  # (3,) dimensionless (on the filtered measured rate derivative)
    d_cutoff: jax.Array  # rad/s, derivative filter bandwidth
    rate_int_max: jax.Array  # (3,) rad, clamp of the rate-error integrators
    kp_att: jax.Array  # (3,) 1/s, attitude P (roll, pitch in "attitude" mode; yaw always)
    rate_max: jax.Array  # (3,) rad/s, body-rate command limits
    att_max: jax.Array  # rad, roll/pitch command limit in "attitude" mode
    # outer-loop actuator maps u -> physical commands
    thrust_0: jax.Array  # N, collective thrust at u_z = 0 (NOT the hover trim)
    thrust_gain: jax.Array  # N per unit u_z
    thrust_min: jax.Array  # N, collective thrust command limits
    thrust_max: jax.Array
    att_gain: jax.Array  # roll/pitch command (deg/s, deg, rad/s or rad) per unit u
    cg_gain: jax.Array  # m of mass travel per unit u_cg
    z0: jax.Array  # m, initial altitude


_SHAPES = {
    "inertia_body": (3,),
    "mass_moving": (2,),
    "rail_limit": (2,),
    "drag_lin": (3,),
    "drag_quad": (3,),
    "kp_rate": (3,),
    "ki_rate": (3,),
    "kd_rate": (3,),
    "rate_int_max": (3,),
    "kp_att": (3,),
    "rate_max": (3,),
}

_DEFAULTS = dict(
    mass_body=1.5,  # Firefly mass
    inertia_body=(0.0347563, 0.0458929, 0.0977),  # Firefly body_inertia ixx, iyy, izz
    arm=0.215,  # Firefly arm_length
    k_f=_K_F,
    c_m=0.016,  # Firefly moment_constant
    tau_motor=0.025,  # Firefly time_constant_up = _down
    omega_min=0.0,  # ours (RotorS has none)
    omega_max=_OMEGA_MAX,
    mass_moving=(0.2, 0.2),  # spec "about 0.2 kg"; LARICS 0.208 kg
    rail_limit=(0.1, 0.1),  # spec "about ±0.1 m"; LARICS path 0.17 m
    rail_z=0.0,  # LARICS mm_ver_offset
    servo_wn=15.0,  # ours: ~2.4 Hz hobby-servo bandwidth
    servo_zeta=1.0,  # ours: critically damped
    drag_lin=(0.25, 0.25, 0.25),  # ours: rotor-drag order of magnitude
    drag_quad=(0.03, 0.03, 0.06),  # ours: 0.5 rho Cd A, A = 0.05 / 0.10 m^2
    gravity=9.81,
    kp_rate=(20.0, 20.0, 10.0),  # ours: ~20 rad/s rate bandwidth
    ki_rate=(40.0, 40.0, 10.0),
    kd_rate=(0.05, 0.05, 0.0),
    d_cutoff=100.0,
    rate_int_max=(0.5, 0.5, 0.5),
    kp_att=(5.0, 5.0, 2.0),
    rate_max=(3.0, 3.0, 1.5),  # ~172 deg/s roll/pitch, 86 deg/s yaw
    att_max=0.5,  # ~29 deg
    thrust_0=None,  # default: half of 6 k_f omega_max^2
    thrust_gain=1.0,
    thrust_min=0.0,
    thrust_max=None,  # default: 6 k_f omega_max^2 (all rotors flat out)
    att_gain=1.0,
    cg_gain=1.0,
    z0=0.0,
)

_POSITIVE = (
    "mass_body",
    "inertia_body",
    "arm",
    "k_f",
    "c_m",
    "tau_motor",
    "omega_max",
    "mass_moving",
    "rail_limit",
    "servo_wn",
    "servo_zeta",
    "d_cutoff",
    "rate_int_max",
    "rate_max",
    "att_max",
    "thrust_gain",
    "att_gain",
    "cg_gain",
)
_NONNEG = (
    "omega_min",
    "drag_lin",
    "drag_quad",
    "gravity",
    "kp_rate",
    "ki_rate",
    "kd_rate",
    "kp_att",
    "thrust_min",
)


def make_params(**overrides: Any) -> HexaParams:
    """Defaults + overrides, validated on the host (one-line ValueError naming the field)."""
    v.known_fields("hexacopter", HexaParams._fields, overrides)
    vals = {**_DEFAULTS, **{k: val for k, val in overrides.items()}}
    for name in ("k_f", "omega_max"):
        vals[name] = float(v.shape(f"hexacopter.{name}", vals[name], ()))
    if vals["thrust_max"] is None:
        vals["thrust_max"] = 6.0 * vals["k_f"] * vals["omega_max"] ** 2
    if vals["thrust_0"] is None:
        vals["thrust_0"] = 0.5 * (
            float(v.finite("hexacopter.thrust_min", vals["thrust_min"]))
            + float(v.finite("hexacopter.thrust_max", vals["thrust_max"]))
        )
    arrs = {}
    for name in HexaParams._fields:
        arrs[name] = v.shape(f"hexacopter.{name}", vals[name], _SHAPES.get(name, ()))
    for name in _POSITIVE:
        v.positive(f"hexacopter.{name}", arrs[name])
    for name in _NONNEG:
        v.nonnegative(f"hexacopter.{name}", arrs[name])
    v.ordered("hexacopter.omega_min", arrs["omega_min"], "hexacopter.omega_max", arrs["omega_max"])
    v.ordered(
        "hexacopter.thrust_min", arrs["thrust_min"], "hexacopter.thrust_max", arrs["thrust_max"]
    )
    v.in_range(
        "hexacopter.thrust_0",
        arrs["thrust_0"],
        float(arrs["thrust_min"]),
        float(arrs["thrust_max"]),
    )
    dtype = jnp.asarray(0.0).dtype
    return HexaParams(**{k: jnp.asarray(np.asarray(a), dtype) for k, a in arrs.items()})
