"""Small SISO plants with known answers, for controller unit tests.

`vertical_mass()`: a point mass on a vertical line with gravity, quadratic drag on
the relative airflow and a thrust quadratic in a clipped throttle; its hover trim
is closed-form. `pendulum()`: a damped pendulum driven through a first-order-lag
torque motor with torque limits (it cannot hold angles beyond
asin(torque_max / (m g l))); a plant no controller default was tuned on.

Both expose one loop channel "z" (the height, resp. the pendulum angle in rad) and
a state NamedTuple holding `t`, `z`, `zdot` (+ the motor torque for the pendulum).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from gcjax import validate as v
from plants_jax._interface import Plant


def _fill(cls, defaults, overrides, plant):
    """Merge overrides into defaults; an unknown name is the one-line input error."""
    v.known_fields(plant, cls._fields, overrides)
    vals = {**defaults, **overrides}
    for name, val in vals.items():
        vals[name] = float(v.shape(f"{plant}.{name}", val, ()))
    return vals


def _to_params(cls, vals):
    dtype = jnp.asarray(0.0).dtype
    return cls(**{k: jnp.asarray(vals[k], dtype) for k in cls._fields})


def _check_dt(plant, dt):
    v.positive(f"{plant}.dt", dt)
    return float(dt)


def _one_input(plant, u, dtype):
    u = jnp.asarray(u, dtype)
    if u.size != 1:  # static: checked while tracing
        raise ValueError(f"{plant}.actuator u has shape {u.shape}: must be (1,) (channel 'z')")
    return jnp.reshape(u, ())


def _sat(raw, lo, hi):
    """(clip(raw), [raw outside [lo, hi]]) with the flag shaped (1,)."""
    return jnp.clip(raw, lo, hi), jnp.reshape((raw < lo) | (raw > hi), (1,))


# --------------------------------------------------------------------------- vertical mass


class VerticalMassParams(NamedTuple):
    mass: jax.Array  # kg
    gravity: jax.Array  # m/s^2
    drag: jax.Array  # N/(m/s)^2, quadratic drag on the relative vertical airflow
    k_thrust: jax.Array  # N per throttle^2: thrust = k_thrust * a * |a|
    a0: jax.Array  # throttle at u = 0 (mid-range, NOT the hover trim)
    k_u: jax.Array  # throttle per unit of controller output
    a_min: jax.Array  # throttle limits
    a_max: jax.Array
    z0: jax.Array  # initial height, m
    zdot0: jax.Array  # initial vertical speed, m/s


class VerticalMassState(NamedTuple):
    t: jax.Array
    z: jax.Array
    zdot: jax.Array


# k_thrust = 2 m g puts the hover trim at a = 1/sqrt(2) ~ 0.707, away from a0 = 0.5.
_VM_DEFAULTS = dict(
    mass=0.5,
    gravity=9.81,
    drag=0.05,
    k_thrust=2 * 0.5 * 9.81,
    a0=0.5,
    k_u=1.0,
    a_min=0.0,
    a_max=1.0,
    z0=0.0,
    zdot0=0.0,
)


def vertical_mass_hover_trim(params: VerticalMassParams) -> tuple[jax.Array, jax.Array]:
    """(throttle a_h, controller output u_h) that hover: k_thrust a_h^2 = m g."""
    a_h = jnp.sqrt(params.mass * params.gravity / params.k_thrust)
    return a_h, (a_h - params.a0) / params.k_u


def vertical_mass(dt: float = 0.01) -> Plant:
    """A vertical point mass: m z'' = k_t a|a| - m g - c (z' - w_z)|z' - w_z|.

    a = clip(a0 + k_u u, a_min, a_max); the hover trim u_h = (sqrt(m g / k_t) - a0) / k_u
    (see `vertical_mass_hover_trim`). dt: default step (1e-3..1e-2 s all work).
    """
    dt = _check_dt("vertical_mass", dt)

    def make_params(**overrides):
        vals = _fill(VerticalMassParams, _VM_DEFAULTS, overrides, "vertical_mass")
        v.positive("vertical_mass.mass", vals["mass"])
        v.nonnegative("vertical_mass.gravity", vals["gravity"])
        v.nonnegative("vertical_mass.drag", vals["drag"])
        v.positive("vertical_mass.k_thrust", vals["k_thrust"])
        v.positive("vertical_mass.k_u", vals["k_u"])
        v.ordered("vertical_mass.a_min", vals["a_min"], "vertical_mass.a_max", vals["a_max"])
        v.in_range("vertical_mass.a0", vals["a0"], vals["a_min"], vals["a_max"])
        return _to_params(VerticalMassParams, vals)

    def init_state(params):
        return VerticalMassState(jnp.zeros_like(params.z0), params.z0, params.zdot0)

    def actuator(u, params):
        u = _one_input("vertical_mass", u, params.a0.dtype)
        return _sat(params.a0 + params.k_u * u, params.a_min, params.a_max)

    def dynamics(state, act, wind, params):
        v_rel = state.zdot - wind[2]
        force = (
            params.k_thrust * act * jnp.abs(act)
            - params.mass * params.gravity
            - params.drag * v_rel * jnp.abs(v_rel)
        )
        return VerticalMassState(jnp.ones_like(state.t), state.zdot, force / params.mass)

    def outputs(state, params):
        return jnp.reshape(state.z, (1,)), jnp.reshape(state.zdot, (1,))

    return Plant(
        "vertical_mass",
        ("z",),
        make_params,
        init_state,
        dynamics,
        actuator,
        outputs,
        lambda s: s,
        dt,
    )


# --------------------------------------------------------------------------- pendulum


class PendulumParams(NamedTuple):
    mass: jax.Array  # kg, bob mass
    length: jax.Array  # m, rod length (massless rod)
    gravity: jax.Array  # m/s^2
    damping: jax.Array  # N m s/rad, viscous damping at the pivot
    tau_motor: jax.Array  # s, first-order lag of the motor torque
    torque_0: jax.Array  # N m, torque command at u = 0
    k_u: jax.Array  # N m per unit of controller output
    torque_min: jax.Array  # N m, limits of the torque command
    torque_max: jax.Array
    z0: jax.Array  # initial angle from hanging straight down, rad
    zdot0: jax.Array  # initial angular rate, rad/s


class PendulumState(NamedTuple):
    t: jax.Array
    z: jax.Array  # angle from the downward vertical, rad
    zdot: jax.Array  # rad/s
    torque: jax.Array  # motor torque (lagged), N m


# m g l = 0.589 N m > torque_max: the motor holds at most asin(0.5 / 0.589) ~ 58 deg.
_PD_DEFAULTS = dict(
    mass=0.2,
    length=0.3,
    gravity=9.81,
    damping=0.05,
    tau_motor=0.05,
    torque_0=0.0,
    k_u=1.0,
    torque_min=-0.5,
    torque_max=0.5,
    z0=0.0,
    zdot0=0.0,
)


def pendulum_trim(z_ref: ArrayLike, params: PendulumParams) -> tuple[jax.Array, jax.Array]:
    """(torque, u) that hold the pendulum at angle z_ref (rad): torque = m g l sin z_ref."""
    torque = params.mass * params.gravity * params.length * jnp.sin(z_ref)
    return torque, (torque - params.torque_0) / params.k_u


def pendulum(dt: float = 0.005) -> Plant:
    """m l^2 z'' = T - m g l sin z - b z';  tau_m T' = T_cmd - T;
    T_cmd = clip(torque_0 + k_u u, torque_min, torque_max). Wind is ignored.
    """
    dt = _check_dt("pendulum", dt)

    def make_params(**overrides):
        vals = _fill(PendulumParams, _PD_DEFAULTS, overrides, "pendulum")
        v.positive("pendulum.mass", vals["mass"])
        v.positive("pendulum.length", vals["length"])
        v.nonnegative("pendulum.gravity", vals["gravity"])
        v.nonnegative("pendulum.damping", vals["damping"])
        v.positive("pendulum.tau_motor", vals["tau_motor"])
        v.positive("pendulum.k_u", vals["k_u"])
        v.ordered(
            "pendulum.torque_min", vals["torque_min"], "pendulum.torque_max", vals["torque_max"]
        )
        v.in_range("pendulum.torque_0", vals["torque_0"], vals["torque_min"], vals["torque_max"])
        return _to_params(PendulumParams, vals)

    def init_state(params):
        torque, _ = pendulum_trim(params.z0, params)
        torque = jnp.clip(torque, params.torque_min, params.torque_max)
        return PendulumState(jnp.zeros_like(params.z0), params.z0, params.zdot0, torque)

    def actuator(u, params):
        u = _one_input("pendulum", u, params.torque_0.dtype)
        return _sat(params.torque_0 + params.k_u * u, params.torque_min, params.torque_max)

    def dynamics(state, act, wind, params):
        del wind
        ml2 = params.mass * params.length**2
        zddot = (
            state.torque
            - params.mass * params.gravity * params.length * jnp.sin(state.z)
            - params.damping * state.zdot
        ) / ml2
        return PendulumState(
            jnp.ones_like(state.t), state.zdot, zddot, (act - state.torque) / params.tau_motor
        )

    def outputs(state, params):
        return jnp.reshape(state.z, (1,)), jnp.reshape(state.zdot, (1,))

    return Plant(
        "pendulum", ("z",), make_params, init_state, dynamics, actuator, outputs, lambda s: s, dt
    )
