"""Sensing and actuation impairments of a run: measurement latency, extra noise, dropout
bursts and an actuator rate limit (docs/scenarios.md), used by `gcjax.loop`.

Every impairment acts from the first control step with t >= `t_on` (0: the whole run).
The params are a pytree of arrays (vmappable per run); the latency buffer's length
(`max_latency` + 1 samples) is static, fixed when the loop is built. Neutral values
(latency 0, noise 0, dropout start probability 0, rate limit +inf) reproduce the
unimpaired run bit for bit: the buffer returns the sample just written, y + 0 * n = y,
and the selections keep the original values.

Order within a step: the sensor's sample (true output + the run's noise) gets the extra
noise, then may be lost (a dropout makes it NaN: the controllers hold their last output
and count it in n_bad_obs), then enters the latency buffer; the controller sees the
sample of `latency` steps ago. Its output then passes the rate limit before the plant's
actuator. What sensing did is counted in its state: dropped samples, rate-limited steps.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike, DTypeLike


class SensingParams(NamedTuple):
    t_on: jax.Array  # s: the impairments act from the first step with t >= t_on
    latency: jax.Array  # int32, control steps (clipped to the build's max_latency)
    noise_std: jax.Array  # [n_ch] extra additive noise σ on the measured output
    drop_start: jax.Array  # probability per step that a dropout burst starts
    drop_stop: jax.Array  # probability per step that a burst ends (1 / mean length, steps)
    rate_limit: jax.Array  # [n_ch] |du/dt| limit of the controller output, u per s (inf: none)


class SenseState(NamedTuple):
    buf_y: jax.Array  # [max_latency + 1, n_ch] ring buffer of delivered samples
    buf_ydot: jax.Array
    dropped: jax.Array  # bool: the dropout process is in a burst
    u_prev: jax.Array  # [n_ch] the last output applied
    n_dropped: jax.Array  # int32: samples lost to dropouts
    n_limited: jax.Array  # [n_ch] int32: steps whose output the rate limit changed


def neutral(n_ch: int, dtype: DTypeLike = jnp.float32) -> SensingParams:
    """Sensing that changes nothing."""
    z = jnp.zeros((n_ch,), dtype)
    return SensingParams(
        jnp.asarray(0.0, dtype),
        jnp.asarray(0, jnp.int32),
        z,
        jnp.asarray(0.0, dtype),
        jnp.asarray(1.0, dtype),
        jnp.full((n_ch,), jnp.inf, dtype),
    )


def init(y0: jax.Array, ydot0: jax.Array, max_latency: int) -> SenseState:
    """Buffers filled with the initial outputs (the sensor was on before t = 0)."""
    n = max_latency + 1
    i0 = jnp.asarray(0, jnp.int32)
    return SenseState(
        jnp.broadcast_to(y0, (n,) + y0.shape),
        jnp.broadcast_to(ydot0, (n,) + y0.shape),
        jnp.asarray(False),
        jnp.zeros_like(y0),
        i0,
        jnp.zeros(y0.shape, jnp.int32),
    )


def measure(
    ss: SenseState,
    sp: SensingParams,
    k: ArrayLike,
    t: ArrayLike,
    y: jax.Array,
    ydot: jax.Array,
    key: jax.Array,
    max_latency: int,
) -> tuple[SenseState, jax.Array, jax.Array]:
    """(state, y seen, ydot seen) at step k (time t) from the sensor's sample y, ydot."""
    on = t >= sp.t_on
    k_noise, k_drop = jax.random.fold_in(key, 1), jax.random.fold_in(key, 2)
    std = jnp.where(on, sp.noise_std, jnp.zeros_like(sp.noise_std))
    y = y + std * jax.random.normal(k_noise, y.shape, y.dtype)
    p_drop = jnp.where(ss.dropped, 1.0 - sp.drop_stop, sp.drop_start)
    dropped = on & (jax.random.uniform(k_drop, (), y.dtype) < p_drop)
    nan = jnp.asarray(jnp.nan, y.dtype)
    y = jnp.where(dropped, nan, y)
    ydot = jnp.where(dropped, nan, ydot)
    ss = ss._replace(dropped=dropped, n_dropped=ss.n_dropped + dropped.astype(jnp.int32))
    if max_latency == 0:
        return ss, y, ydot
    n = max_latency + 1
    i_w = jnp.remainder(k, n)
    buf_y, buf_ydot = ss.buf_y.at[i_w].set(y), ss.buf_ydot.at[i_w].set(ydot)
    lag = jnp.where(on, jnp.clip(sp.latency, 0, max_latency), 0)
    i_r = jnp.remainder(k - lag, n)
    return ss._replace(buf_y=buf_y, buf_ydot=buf_ydot), buf_y[i_r], buf_ydot[i_r]


def rate_limit(
    ss: SenseState, sp: SensingParams, k: ArrayLike, t: ArrayLike, u: jax.Array, dt: ArrayLike
) -> tuple[SenseState, jax.Array, jax.Array]:
    """(state, u applied, limited [n_ch] bool): |u - u_prev| <= rate_limit dt from the second
    step on (the first output passes as commanded)."""
    du = u - ss.u_prev
    step = sp.rate_limit * dt
    over = (t >= sp.t_on) & (k > 0) & (jnp.abs(du) > step)
    u_a = jnp.where(over, ss.u_prev + jnp.sign(du) * step, u)
    return (ss._replace(u_prev=u_a, n_limited=ss.n_limited + over.astype(jnp.int32)), u_a, over)


__all__ = ["SensingParams", "SenseState", "neutral", "init", "measure", "rate_limit"]
