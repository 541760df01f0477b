"""Wind as air velocity in the world frame (z up): steady + 1-cosine gust + Dryden turbulence.

One model covers "no wind", a discrete gust, turbulence and any mix of them, so a
batch can mix kinds under `vmap`: a zero gust amplitude switches the gust off,
`w20 = 0` switches the turbulence off. Everything is a float array in `WindParams`;
nothing branches on a traced value.

    p = make_params(...) / none() / gust(...) / dryden(...)     # validated on the host
    ws = init(key, p)                                            # PRNG key + filter states
    ws, v_air = step(ws, t, dt, p)                               # v_air (3,), world frame

`step` returns the wind at time `t` (to be held over `[t, t + dt)`) and advances the
turbulence filters to `t + dt` with an exact discretisation, so the turbulence
statistics do not depend on `dt`. Derivation and parameters: docs/wind.md.
"""

import math
from collections.abc import Iterable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from gcjax import validate as v

FT = 0.3048  # m per ft
KNOT = 1852.0 / 3600.0  # m/s per knot
MAX_ALTITUDE = 1000.0 * FT  # top of the MIL-F-8785C low-altitude model, m
# MIL-F-8785C wind speed at 20 ft for the three turbulence levels, knots.
W20_KNOTS = {"light": 15.0, "moderate": 30.0, "severe": 45.0}

_SQRT3 = math.sqrt(3.0)
# Output row of the unit second-order Dryden filter, y = c1 x1 + c2 x2 (see `_so_step`).
_C1, _C2 = _SQRT3, 1.0 - _SQRT3
# Cholesky factor of its stationary state covariance [[1/2, 1/4], [1/4, 1/4]].
_P_CHOL = ((1.0 / math.sqrt(2.0), 0.0), (math.sqrt(2.0) / 4.0, 1.0 / (2.0 * math.sqrt(2.0))))
_N_SERIES = 18  # terms of the small-argument series in `_exp_moments`


class WindParams(NamedTuple):
    """Wind parameters (float arrays; SI units; world frame x, y horizontal, z up)."""

    mean: jax.Array  # (3,) steady wind, m/s
    gust_amplitude: jax.Array  # peak speed of the 1-cosine gust, m/s (0: no gust)
    gust_direction: jax.Array  # (3,) unit vector the gust air moves along
    gust_start: jax.Array  # onset time, s
    gust_ramp_up: jax.Array  # rise time from 0 to the peak, s
    gust_hold: jax.Array  # time at the peak, s
    gust_ramp_down: jax.Array  # fall time from the peak to 0, s
    w20: jax.Array  # mean wind speed at 20 ft that sets the Dryden σ, m/s (0: none)
    altitude: jax.Array  # height above ground for the Dryden scales, m
    airspeed: jax.Array  # speed at which the frozen turbulence sweeps past, m/s
    heading: jax.Array  # direction of the turbulence u axis, rad from world x toward y


class WindState(NamedTuple):
    """PRNG key and Dryden filter states (unit-variance form; scaled by σ at the output)."""

    key: jax.Array
    xu: jax.Array  # () first-order u channel
    xv: jax.Array  # (2,) second-order v channel
    xw: jax.Array  # (2,) second-order w channel


_DEFAULTS = dict(
    mean=(0.0, 0.0, 0.0),
    gust_amplitude=0.0,
    gust_direction=(1.0, 0.0, 0.0),
    gust_start=2.0,
    gust_ramp_up=1.0,
    gust_hold=2.0,
    gust_ramp_down=1.0,
    w20=0.0,
    altitude=10.0,
    airspeed=5.0,
    heading=0.0,
)
_VECTOR_FIELDS = ("mean", "gust_direction")


def _check_field(name, value):
    if name == "mean":
        arr = v.finite(name, value)
    elif name == "gust_direction":
        arr = v.finite(name, value)
        if arr.ndim >= 1 and arr.shape[-1] == 3:
            norm = np.linalg.norm(arr, axis=-1, keepdims=True)
            if np.any(norm == 0):
                v.fail(name, value, "a non-zero vector")
            arr = arr / norm
    elif name in ("gust_ramp_up", "gust_ramp_down", "airspeed"):
        arr = v.positive(name, value)
    elif name == "altitude":
        arr = v.in_range(name, value, 0.0, MAX_ALTITUDE, lo_open=True)
    elif name == "heading":
        arr = v.finite(name, value)
    else:  # gust_amplitude, gust_start, gust_hold, w20
        arr = v.nonnegative(name, value)
    if name in _VECTOR_FIELDS and (arr.ndim < 1 or arr.shape[-1] != 3):
        v.fail(name, value, f"of shape (3,) or (..., 3) (got shape {arr.shape})")
    return arr


def make_params(**overrides: Any) -> WindParams:
    """Defaults (no wind) with `overrides`, validated; one-line ValueError naming the field.

    Fields may carry a common leading batch shape (scalars `(B,)`, vectors `(B, 3)`;
    broadcast against each other) to build a batch for `vmap` in one call.
    `gust_direction` is normalised to a unit vector here.
    """
    v.known_fields("WindParams", tuple(_DEFAULTS), overrides)
    raw = {**_DEFAULTS, **overrides}
    arrs = {k: _check_field(k, raw[k]) for k in _DEFAULTS}
    batch_shapes = {k: a.shape[:-1] if k in _VECTOR_FIELDS else a.shape for k, a in arrs.items()}
    try:
        batch = np.broadcast_shapes(*batch_shapes.values())
    except ValueError:
        detail = ", ".join(f"{k} {s}" for k, s in batch_shapes.items() if s)
        raise ValueError(f"make_params batch shapes = {detail}: must broadcast together") from None
    dtype = jnp.asarray(0.0).dtype
    out = {}
    for k, a in arrs.items():
        full = batch + (3,) if k in _VECTOR_FIELDS else batch
        out[k] = jnp.asarray(np.broadcast_to(a, full), dtype)
    return WindParams(**out)


def none(**overrides: Any) -> WindParams:
    """No wind (all disturbances off)."""
    return make_params(**overrides)


def gust(
    amplitude: ArrayLike = 40.0,
    direction: ArrayLike | tuple[float, ...] = (1.0, 0.0, 0.0),
    start: ArrayLike = 2.0,
    ramp_up: ArrayLike = 1.0,
    hold: ArrayLike = 2.0,
    ramp_down: ArrayLike | None = None,
    **overrides: Any,
) -> WindParams:
    """A 1-cosine gust; defaults are the paper's case: peak 40 m/s along world x after 2 s.

    The gust starts at `start`, reaches the peak after `ramp_up`, holds it for `hold`
    and falls back to 0 in `ramp_down` (default: `ramp_up`).
    """
    ramp_down = ramp_up if ramp_down is None else ramp_down
    return make_params(
        gust_amplitude=amplitude,
        gust_direction=direction,
        gust_start=start,
        gust_ramp_up=ramp_up,
        gust_hold=hold,
        gust_ramp_down=ramp_down,
        **overrides,
    )


def dryden(
    level: str = "light",
    w20: ArrayLike | None = None,
    altitude: ArrayLike = 10.0,
    airspeed: ArrayLike | None = None,
    heading: ArrayLike = 0.0,
    **overrides: Any,
) -> WindParams:
    """MIL-F-8785C low-altitude Dryden turbulence.

    level: "light" / "moderate" / "severe" (W20 = 15 / 30 / 45 knots), ignored when
    `w20` (m/s) is given. airspeed: the speed at which the frozen turbulence field
    moves past the vehicle; default W20 (a hovering vehicle in the mean wind).
    """
    if w20 is None:
        v.choice("level", level, tuple(W20_KNOTS))
        w20 = W20_KNOTS[level] * KNOT
    if airspeed is None:
        w20_arr = v.nonnegative("w20", w20)
        if np.any(w20_arr == 0):
            v.fail("airspeed", airspeed, "given (> 0) when w20 = 0")
        airspeed = w20_arr
    return make_params(w20=w20, altitude=altitude, airspeed=airspeed, heading=heading, **overrides)


def stack(params_seq: Iterable[WindParams]) -> WindParams:
    """Stack WindParams of equal shapes along a new leading axis (e.g. to mix kinds under vmap)."""
    params_seq = list(params_seq)
    if not params_seq:
        v.fail("params_seq", [], "a non-empty sequence of WindParams")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *params_seq)


# --- gust -------------------------------------------------------------------------------


def _ramp(x):
    """(1 - cos(π x)) / 2 for x clipped to [0, 1]: 0 below, 1 above."""
    return 0.5 * (1.0 - jnp.cos(jnp.pi * jnp.clip(x, 0.0, 1.0)))


def gust_factor(t: ArrayLike, p: WindParams) -> jax.Array:
    """1-cosine gust profile in [0, 1] at time t (JSBSim's CosineGustProfile, time-based)."""
    tau = t - p.gust_start
    t_end = p.gust_ramp_up + p.gust_hold + p.gust_ramp_down
    # The rise and the fall never overlap (hold >= 0), so their product is the profile.
    return _ramp(tau / p.gust_ramp_up) * _ramp((t_end - tau) / p.gust_ramp_down)


# --- Dryden -----------------------------------------------------------------------------


def dryden_scales(p: WindParams) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """MIL-F-8785C low altitude: (σ_u = σ_v, σ_w, L_u = L_v, L_w), m/s and m."""
    h_ft = p.altitude / FT
    base = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * p.w20
    sigma_u = sigma_w / base**0.4
    length_u = p.altitude / base**1.2
    return sigma_u, sigma_w, length_u, p.altitude


def _exp_moments(x):
    """g_k(x) = ∫₀¹ s^k e^(-x s) ds for k = 0, 1, 2 and x >= 0, accurate in float32 and 64.

    Series Σ (-x)^n / (n! (n + k + 1)) below x = 1; above, the upward recurrence
    g_k = (k g_(k-1) - e^(-x)) / x, which loses at most a factor 2 per step there.
    """
    small = x < 1.0
    xs = jnp.where(small, x, 0.0)
    term = jnp.ones_like(x)
    s0 = s1 = s2 = jnp.zeros_like(x)
    for n in range(_N_SERIES):
        s0, s1, s2 = s0 + term / (n + 1), s1 + term / (n + 2), s2 + term / (n + 3)
        term = term * (-xs) / (n + 1)
    xl = jnp.where(small, 1.0, x)
    e = jnp.exp(-xl)
    c0 = -jnp.expm1(-xl) / xl
    c1 = (c0 - e) / xl
    c2 = (2.0 * c1 - e) / xl
    return (jnp.where(small, s0, c0), jnp.where(small, s1, c1), jnp.where(small, s2, c2))


def _ou_step(x, eps, eta):
    """Exact step of the unit-variance first-order channel over eps = V dt / L."""
    return jnp.exp(-eps) * x + jnp.sqrt(-jnp.expm1(-2.0 * eps)) * eta


def _so_step(x, eps, eta):
    """Exact step of the unit second-order Dryden channel over eps = V dt / L.

    In time θ = V t / L: x1' = -x1 + w, x2' = -x2 + x1 (w unit white noise), so
    y = √3 x1 + (1 - √3) x2 has transfer function (1 + √3 s)/(1 + s)² and unit
    variance. x ← Φ x + chol(Q) η with Φ = e^(-ε) [[1, 0], [ε, 1]] and
    Q = ∫₀^ε e^(-2τ) [[1, τ], [τ, τ²]] dτ = [[ε g0, ε² g1], [ε² g1, ε³ g2]] at 2ε.
    """
    g0, g1, g2 = _exp_moments(2.0 * eps)
    decay = jnp.exp(-eps)
    x1 = decay * x[0]
    x2 = decay * (eps * x[0] + x[1])
    l11 = jnp.sqrt(eps * g0)
    r = eps * jnp.sqrt(eps)
    l21 = r * g1 / jnp.sqrt(g0)
    l22 = r * jnp.sqrt(jnp.maximum(g2 - g1 * g1 / g0, 0.0))
    return jnp.stack([x1 + l11 * eta[0], x2 + l21 * eta[0] + l22 * eta[1]])


def _so_output(x):
    return _C1 * x[0] + _C2 * x[1]


def _dtype(p):
    return jnp.asarray(p.w20).dtype


def init(key: jax.Array, p: WindParams) -> WindState:
    """Filter states drawn from their stationary distribution, so σ is right from t = 0."""
    k_state, k0 = jax.random.split(key)
    eta = jax.random.normal(k0, (5,), _dtype(p))
    chol = jnp.asarray(_P_CHOL, eta.dtype)
    return WindState(k_state, eta[0], chol @ eta[1:3], chol @ eta[3:5])


def turbulence(ws: WindState, p: WindParams) -> jax.Array:
    """Dryden air velocity (world frame) for the current filter states."""
    sigma_u, sigma_w, _, _ = dryden_scales(p)
    u = sigma_u * ws.xu
    vv = sigma_u * _so_output(ws.xv)
    w = sigma_w * _so_output(ws.xw)
    c, s = jnp.cos(p.heading), jnp.sin(p.heading)
    return jnp.stack([c * u - s * vv, s * u + c * vv, w])


def step(ws: WindState, t: ArrayLike, dt: ArrayLike, p: WindParams) -> tuple[WindState, jax.Array]:
    """Wind air velocity (world frame, (3,)) at time t, and the filters advanced to t + dt.

    The value is meant to be held over [t, t + dt) (sample-and-hold).
    """
    dtype = _dtype(p)
    key, sub = jax.random.split(ws.key)
    eta = jax.random.normal(sub, (5,), dtype)
    _, _, length_u, length_w = dryden_scales(p)
    t = jnp.asarray(t, dtype)
    air = p.mean + (p.gust_amplitude * gust_factor(t, p)) * p.gust_direction + turbulence(ws, p)
    travel = p.airspeed * jnp.asarray(dt, dtype)
    new = WindState(
        key,
        _ou_step(ws.xu, travel / length_u, eta[0]),
        _so_step(ws.xv, travel / length_u, eta[1:3]),
        _so_step(ws.xw, travel / length_w, eta[3:5]),
    )
    return new, air
