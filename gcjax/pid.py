"""PID baseline: u = kp e + ki ∫e + kd ė_f, with conditional-integration anti-windup.

Same `Controller` interface and info keys as the G-controller, so the loop and the
metrics treat every controller alike. Order within a step (as the G-controller):
integrate first (`∫e ← ∫e + dt e` unless the actuator was saturated), then filter the
error derivative, then form and clip `u`.

A non-finite observation (`e` or `edot`, the fields the PID reads) makes the step a
hold: the state is kept bit for bit except the counter `n_bad_obs`, and the output
is the last output (`u_last`, 0 before the first step). The next finite sample then
continues exactly as if the bad samples had not arrived.
"""

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from gcjax._types import Controller, Obs
from gcjax.validate import checked_fields, fail, finite, nonnegative, positive


class PIDParams(NamedTuple):
    kp: jax.Array
    ki: jax.Array
    kd: jax.Array
    dt: jax.Array  # control step, s (integrator and derivative filter)
    tau_d: jax.Array  # derivative low-pass time constant, s; 0 = unfiltered ė
    u_max: jax.Array  # output clip |u| <= u_max; inf = no clip


class PIDState(NamedTuple):
    integral: jax.Array  # ∫e (conditional)
    d_filt: jax.Array  # filtered ė
    u_last: jax.Array  # the last output (the safe output of a held step)
    n_bad_obs: jax.Array  # int32: observations held for a non-finite field


def check_limit(field: str, value: ArrayLike) -> float:
    """u_max-like limits: > 0, +inf allowed (no clip). Returns the float value."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        fail(field, value, "a number > 0 (inf for none)")
    if not v > 0 or math.isnan(v):
        fail(field, value, "> 0 (inf for none)")
    return v


@checked_fields("PIDParams")
def make_pid_params(
    kp: ArrayLike = 1.0,
    ki: ArrayLike = 0.0,
    kd: ArrayLike = 0.0,
    dt: ArrayLike = 1e-3,
    tau_d: ArrayLike = 0.0,
    u_max: ArrayLike = math.inf,
) -> PIDParams:
    """Validated PID params (scalars), in the default float dtype."""
    vals = dict(
        kp=finite("kp", kp),
        ki=finite("ki", ki),
        kd=finite("kd", kd),
        dt=positive("dt", dt),
        tau_d=nonnegative("tau_d", tau_d),
        u_max=check_limit("u_max", u_max),
    )
    for k, v in vals.items():
        if jnp.ndim(v) != 0:
            fail(k, v, "a scalar (stack params for a batch)")
    fdt = jnp.asarray(0.0).dtype
    return PIDParams(**{k: jnp.asarray(float(v), fdt) for k, v in vals.items()})


def baseline_info(u: jax.Array, n_rules: ArrayLike) -> dict[str, jax.Array]:
    """The shared info dict for rule-free / fixed-rule baselines (u_arc = u, u_g = 0)."""
    false = jnp.asarray(False)
    return {
        "u_arc": u,
        "u_g": jnp.zeros_like(u),
        "n_rules": jnp.asarray(n_rules, jnp.int32),
        "case": jnp.asarray(-1, jnp.int32),
        "grew": false,
        "pruned": false,
        "merged": false,
        "rising": false,
    }


def bad_obs(*fields: ArrayLike) -> jax.Array:
    """True where any of the observation fields a controller reads is non-finite."""
    ok = jnp.asarray(True)
    for f in fields:
        ok = ok & jnp.all(jnp.isfinite(f))
    return ~ok


def hold(bad: jax.Array, old: Any, new: Any) -> Any:
    """`old` where the step is held (`bad`), else `new`: leaf by leaf, branch-free."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(bad, a, b.astype(a.dtype)), old, new)


def pid_controller() -> Controller:
    """The PID as a `Controller(init, update)`."""

    def init(params: PIDParams) -> PIDState:
        zero = jnp.zeros_like(params.kp)
        return PIDState(
            integral=zero, d_filt=zero, u_last=zero, n_bad_obs=jnp.zeros(jnp.shape(zero), jnp.int32)
        )

    def update(state: PIDState, obs: Obs, params: PIDParams):
        bad = bad_obs(obs.e, obs.edot)
        # the held step still computes (branch-free) on zeros, so nothing non-finite
        # enters the arithmetic (nor a gradient through the discarded branch)
        e = jnp.where(bad, 0.0, obs.e)
        edot = jnp.where(bad, 0.0, obs.edot)
        integral = jnp.where(obs.saturated, state.integral, state.integral + params.dt * e)
        # Backward-Euler first-order filter; tau_d = 0 passes ė through.
        a = params.dt / (params.tau_d + params.dt)
        d_filt = state.d_filt + a * (edot - state.d_filt)
        u = params.kp * e + params.ki * integral + params.kd * d_filt
        u = jnp.clip(u, -params.u_max, params.u_max)
        new = hold(bad, state, PIDState(integral, d_filt, u, state.n_bad_obs))
        new = new._replace(n_bad_obs=state.n_bad_obs + bad.astype(jnp.int32))
        u = jnp.where(bad, state.u_last, u)
        return new, u, baseline_info(u, 0)

    return Controller(init, update)
