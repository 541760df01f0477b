"""The fixed sliding-gain law u = clip(α·[e, ė, ∫e], ±u_arc_max) + k_ff·x_ff.

The G-controller with nothing learning (`GSpec(learn=())`, ω = 0) is this law with
k_ff = 0: the baseline the learning must beat ("fixed-gain law" in docs/learning.md).
With k_ff it is the G-controller's structure with every learned quantity frozen:
fixed feedback plus a fixed feedforward in the reference's derivatives,
x_ff = clip([ṙ, r̈] / x_scale, -1, 1) (the learner's consequent inputs).
∫e is integrated before u is formed and frozen while the actuator was saturated,
as in the G-controller; a non-finite e, ė, ṙ or r̈ is a held step (as the PID).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from gcjax._types import Controller, Obs
from gcjax.pid import bad_obs, baseline_info, hold
from gcjax.validate import checked_fields, fail, finite, positive


class SlidingParams(NamedTuple):
    alpha: jax.Array  # (3,) gains on e, ė, ∫e
    u_arc_max: jax.Array  # |u_ARC| clip
    k_ff: jax.Array  # (2,) feedforward weights on the scaled ṙ, r̈
    x_scale: jax.Array  # (2,) scales of ṙ, r̈
    dt: jax.Array


class SlidingState(NamedTuple):
    int_e: jax.Array
    u_last: jax.Array
    n_bad_obs: jax.Array


@checked_fields("SlidingParams")
def make_sliding_params(
    alpha: ArrayLike | tuple[float, ...] = (1.0, 0.0, 0.0),
    u_arc_max: ArrayLike = 10.0,
    k_ff: ArrayLike | tuple[float, ...] = (0.0, 0.0),
    x_scale: ArrayLike | tuple[float, ...] = (1.0, 1.0),
    dt: ArrayLike = 1e-3,
) -> SlidingParams:
    """Validated parameters (one channel), in the default float dtype."""
    fdt = jnp.asarray(0.0).dtype
    out = {}
    for name, value, length in (("alpha", alpha, 3), ("k_ff", k_ff, 2), ("x_scale", x_scale, 2)):
        arr = jnp.asarray(finite(name, value), fdt)
        if arr.ndim == 0:
            arr = jnp.full((length,), arr)
        if arr.shape != (length,):
            fail(name, value, f"a scalar or {length} numbers")
        out[name] = arr
    if not bool(jnp.all(out["x_scale"] > 0)):
        fail("x_scale", x_scale, "> 0")
    return SlidingParams(
        alpha=out["alpha"],
        k_ff=out["k_ff"],
        x_scale=out["x_scale"],
        u_arc_max=jnp.asarray(positive("u_arc_max", u_arc_max), fdt),
        dt=jnp.asarray(positive("dt", dt), fdt),
    )


def sliding_controller() -> Controller:
    """The fixed law as a `Controller(init, update)`."""

    def init(params: SlidingParams) -> SlidingState:
        zero = jnp.zeros_like(params.dt)
        return SlidingState(zero, zero, jnp.zeros(jnp.shape(zero), jnp.int32))

    def update(state: SlidingState, obs: Obs, params: SlidingParams):
        rdot = jnp.zeros_like(obs.e) if obs.rdot is None else obs.rdot
        rddot = jnp.zeros_like(obs.e) if obs.rddot is None else obs.rddot
        bad = bad_obs(obs.e, obs.edot, rdot, rddot)
        e, edot, rdot, rddot = (jnp.where(bad, 0.0, x) for x in (obs.e, obs.edot, rdot, rddot))
        int_e = jnp.where(obs.saturated, state.int_e, state.int_e + params.dt * e)
        a = params.alpha
        u_arc = jnp.clip(a[0] * e + a[1] * edot + a[2] * int_e, -params.u_arc_max, params.u_arc_max)
        x_ff = jnp.clip(jnp.stack([rdot, rddot]) / params.x_scale, -1.0, 1.0)
        u = u_arc + jnp.dot(params.k_ff, x_ff)
        new = hold(bad, state, SlidingState(int_e, u, state.n_bad_obs))
        new = new._replace(n_bad_obs=state.n_bad_obs + bad.astype(jnp.int32))
        u = jnp.where(bad, state.u_last, u)
        info = baseline_info(u, 0)
        info["u_arc"] = jnp.where(bad, 0.0, u_arc)
        info["u_g"] = jnp.where(bad, -state.u_last, u_arc - u)
        return new, u, info

    return Controller(init, update)
