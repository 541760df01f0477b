"""Parameters of the four-wing flapping MAV: defaults with their sources, and host-side checks."""

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from gcjax import validate as v

_DEG = math.pi / 180.0


class FwmavParams(NamedTuple):
    # body
    mass: jax.Array  # kg
    gravity: jax.Array  # m/s^2
    inertia_xx: jax.Array  # kg m^2, principal inertia about the CG
    inertia_yy: jax.Array
    inertia_zz: jax.Array
    cp_x: jax.Array  # m, |x| of the four wing centres of pressure
    cp_y: jax.Array  # m, |y| of the four wing centres of pressure
    cg_x: jax.Array  # m, CG position in the body frame (moments act about it)
    cg_y: jax.Array
    cg_z: jax.Array
    z0: jax.Array  # m, initial height
    # air and wing
    rho: jax.Array  # kg/m^3
    wing_length: jax.Array  # m, root to tip, R
    chord: jax.Array  # m, mean chord (area S = R * chord)
    r1_hat: jax.Array  # non-dimensional 1st, 2nd, 3rd moments of wing area
    r2_hat: jax.Array
    r3_hat: jax.Array
    # the paper's eight flapping parameters F1..F8
    stroke_plane_angle: jax.Array  # F1, rad, forward tilt of the stroke plane about body y
    frequency: jax.Array  # F2, Hz, wingbeat frequency f (phi = phi_a cos(2 pi f t))
    amp0: jax.Array  # F3, rad, amplitude at u = 0 (mid-range, NOT the trim)
    mean_aoa: jax.Array  # F4, rad, A_mn, mean wing pitch from the stroke plane
    pitch_amplitude: jax.Array  # F5, rad, A_p
    phase: jax.Array  # F6, rad, Psi, pitching-plunging phase (all wings)
    time_step: jax.Array  # F7, s, the resolved step (informational; Plant.dt is used)
    kappa: jax.Array  # F8, stroke-waveform shape (0 = cosine, the paper's value)
    # altitude channel: phi_a = clip(amp0 + k_u u, amp_min, amp_max)
    k_u: jax.Array  # rad per unit of controller output
    amp_min: jax.Array  # rad
    amp_max: jax.Array  # rad
    # fixed inner attitude loop (attitude="hold"): PD on Euler angles and body rates
    kp_roll: jax.Array  # rad of differential amplitude per rad of roll
    kd_roll: jax.Array  # rad per rad/s of roll rate
    kp_pitch: jax.Array
    kd_pitch: jax.Array
    kp_yaw: jax.Array  # rad of differential phase per rad of yaw
    kd_yaw: jax.Array
    att_amp_max: jax.Array  # rad, limit of each differential amplitude
    att_phase_max: jax.Array  # rad, limit of the differential phase


DEFAULTS = dict(
    mass=0.040,  # spec: 40 g (Kok & Chahl simulator, per Santoso et al.)
    gravity=9.81,
    # estimate: 30 g fuselage rod 0.2 m long plus four 2.5 g wing/actuator masses at the CPs
    inertia_xx=2.65e-5,
    inertia_yy=1.64e-4,
    inertia_zz=1.89e-4,
    cp_x=0.08,
    cp_y=0.05,  # spec (paper's CP table with its CP1 = CP2 misprint fixed)
    cg_x=0.0,
    cg_y=0.0,
    cg_z=0.0,  # paper: CG = [0 0 0]
    z0=0.0,
    rho=1.225,  # ISA sea level
    wing_length=0.10,
    chord=0.03,  # spec sizing
    # Ellington (1984) shape relations for r2 = 0.55 (spec): r1 = (r2/0.929)^(1/0.732),
    # r3 = 0.9 r1^0.581
    r1_hat=0.489,
    r2_hat=0.55,
    r3_hat=0.594,
    stroke_plane_angle=0.0,  # horizontal stroke plane: normal hovering (Wang 2004)
    frequency=23.0,  # spec sizing: hover needs 60..90 deg of amplitude
    amp0=60.0 * _DEG,  # mid-range of [30, 90] deg, below the ~73 deg trim
    mean_aoa=90.0 * _DEG,  # Wang 2004/2005 symmetric hovering: alpha0 = pi/2
    pitch_amplitude=45.0 * _DEG,  # Wang 2004: beta = pi/4 (45 deg AoA at mid-stroke)
    phase=0.0,  # Wang 2004: symmetric rotation
    time_step=8.0e-4,  # spec: resolved dt <= 1/(50 f) ~ 0.87 ms
    kappa=0.0,  # paper: "kappa set as zero"
    k_u=1.0,
    amp_min=30.0 * _DEG,
    amp_max=90.0 * _DEG,  # paper's Table I take-off value
    # gains from the hover derivatives (docs/plant_fwmav.md): roll and pitch placed at
    # w_n = 25 rad/s, zeta = 0.7; yaw at w_n = 10 rad/s, zeta = 0.7
    kp_roll=0.52,
    kd_roll=0.026,
    kp_pitch=2.0,
    kd_pitch=0.108,
    kp_yaw=1.9,
    kd_yaw=0.197,
    att_amp_max=20.0 * _DEG,
    att_phase_max=45.0 * _DEG,
)


def make_params(**overrides: Any) -> FwmavParams:
    """Defaults merged with overrides, each checked on the host (one-line ValueError)."""
    v.known_fields("fwmav", FwmavParams._fields, overrides)
    vals = {**DEFAULTS, **overrides}
    for name, val in vals.items():
        v.shape(f"fwmav.{name}", val, ())
    f = lambda name: f"fwmav.{name}"  # noqa: E731
    for name in (
        "mass",
        "gravity",
        "inertia_xx",
        "inertia_yy",
        "inertia_zz",
        "rho",
        "wing_length",
        "chord",
        "frequency",
        "time_step",
        "k_u",
    ):
        v.positive(f(name), vals[name])
    for name in (
        "cp_x",
        "cp_y",
        "pitch_amplitude",
        "kp_roll",
        "kd_roll",
        "kp_pitch",
        "kd_pitch",
        "kp_yaw",
        "kd_yaw",
        "att_amp_max",
        "att_phase_max",
    ):
        v.nonnegative(f(name), vals[name])
    for name in ("r1_hat", "r2_hat", "r3_hat"):
        v.in_range(f(name), vals[name], 0.0, 1.0, lo_open=True, hi_open=True)
    v.ordered(f("r1_hat"), vals["r1_hat"], f("r2_hat"), vals["r2_hat"])
    v.ordered(f("r2_hat"), vals["r2_hat"], f("r3_hat"), vals["r3_hat"])
    v.in_range(f("stroke_plane_angle"), vals["stroke_plane_angle"], -math.pi / 2, math.pi / 2)
    v.in_range(f("kappa"), vals["kappa"], 0.0, 0.95)
    v.in_range(f("amp_min"), vals["amp_min"], 0.0, math.pi / 2)
    v.in_range(f("amp_max"), vals["amp_max"], 0.0, math.pi / 2)
    v.ordered(f("amp_min"), vals["amp_min"], f("amp_max"), vals["amp_max"])
    v.in_range(f("amp0"), vals["amp0"], float(vals["amp_min"]), float(vals["amp_max"]))
    dtype = jnp.asarray(0.0).dtype
    return FwmavParams(**{k: jnp.asarray(vals[k], dtype) for k in FwmavParams._fields})
