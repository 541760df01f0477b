"""TS fuzzy baseline: fixed rules trained offline on a PID loop's input/output data.

R rules (5, as in the paper), univariate Gaussian memberships per input, product
t-norm, first-order consequents:

    z = clip(z_raw / z_scale, -1, 1),  z_raw = [e, ė] or [e, ė, ∫e]
    w_i = Π_j exp(-(z_j - c_ij)² / (2 σ_ij²)),  λ = w / Σ w  (as a softmax: never 0/0)
    u = Σ_i λ_i (a_i0 + a_i · z)

`fit_ts` trains it: k-means for the premise centres (fixed iterations, quantile
init, deterministic), widths from each cluster's spread, then ridge-regularised least
squares for the consequents (per rule, firing-weighted, by default; or global). With
∫e as an input the controller integrates conditionally (frozen while the actuator is
saturated), like the PID.

A non-finite `e` or `edot` makes the step a hold, as in the PID: the state is kept bit
for bit except `n_bad_obs`, the output is the last output (`u_last`).
"""

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from gcjax._types import Controller, Obs
from gcjax.pid import bad_obs, baseline_info, check_limit, hold
from gcjax.validate import (
    checked_fields,
    choice,
    fail,
    finite,
    integer,
    nonnegative,
    positive,
    shape,
)

FEATURES = ("e", "edot", "int_e")


class TSParams(NamedTuple):
    centers: jax.Array  # [R, k] premise centres (normalised units)
    sigmas: jax.Array  # [R, k] premise widths (normalised units)
    conseq: jax.Array  # [R, k+1] consequents: u_i = conseq[i, 0] + conseq[i, 1:] · z
    z_scale: jax.Array  # [k] physical scale of each input
    dt: jax.Array  # control step, s (the ∫e input)
    u_max: jax.Array  # output clip; inf = none


class TSState(NamedTuple):
    integral: jax.Array  # ∫e (conditional), kept even when not an input
    u_last: jax.Array  # the last output (the safe output of a held step)
    n_bad_obs: jax.Array  # int32: observations held for a non-finite field


def _check_inputs(n_rules, n_inputs):
    n_rules = integer("n_rules", n_rules, lo=1)
    n_inputs = integer("n_inputs", n_inputs, lo=2)
    if n_inputs > 3:
        fail("n_inputs", n_inputs, "2 ([e, edot]) or 3 ([e, edot, int_e])")
    return n_rules, n_inputs


@checked_fields("TSParams")
def make_ts_params(
    n_rules: int = 5,
    n_inputs: int = 2,
    centers: ArrayLike | None = None,
    sigmas: ArrayLike | None = None,
    conseq: ArrayLike | None = None,
    z_scale: ArrayLike | None = None,
    dt: ArrayLike = 1e-3,
    u_max: ArrayLike = math.inf,
) -> TSParams:
    """Validated TS params. Defaults (untrained): centres evenly on the diagonal of
    [-1, 1]^k, widths of half the spacing, zero consequents (u = 0), z_scale = 1."""
    R, k = _check_inputs(n_rules, n_inputs)
    grid = np.linspace(-1.0, 1.0, R) if R > 1 else np.zeros(1)
    if centers is None:
        centers = np.repeat(grid[:, None], k, axis=1)
    if sigmas is None:
        sigmas = np.full((R, k), 1.0 / max(R - 1, 1))
    if conseq is None:
        conseq = np.zeros((R, k + 1))
    if z_scale is None:
        z_scale = np.ones(k)
    centers = shape("centers", centers, (R, k))
    sigmas = shape("sigmas", sigmas, (R, k))
    positive("sigmas", sigmas)
    conseq = shape("conseq", conseq, (R, k + 1))
    z_scale = shape("z_scale", z_scale, (k,))
    positive("z_scale", z_scale)
    dt = positive("dt", dt)
    if np.ndim(dt) != 0:
        fail("dt", dt, "a scalar")
    u_max = check_limit("u_max", u_max)
    fdt = jnp.asarray(0.0).dtype
    return TSParams(
        *(
            jnp.asarray(np.asarray(v, float), fdt)
            for v in (centers, sigmas, conseq, z_scale, float(dt), u_max)
        )
    )


def normalise(z_raw: jax.Array, z_scale: ArrayLike, clip: bool = True) -> jax.Array:
    """One sample's inputs [k] in normalised units."""
    z = z_raw / z_scale
    return jnp.clip(z, -1.0, 1.0) if clip else z


def firing(z: jax.Array, centers: jax.Array, sigmas: jax.Array) -> jax.Array:
    """Normalised firing strengths λ [R] of one normalised input z [k]."""
    d = (z[None, :] - centers) / sigmas
    return jax.nn.softmax(-0.5 * jnp.sum(d * d, axis=-1))


def regressor(z: jax.Array, centers: jax.Array, sigmas: jax.Array) -> jax.Array:
    """ψ = vec(λ ⊗ [1, z]) of length R (k+1), so that u = ψ · vec(conseq)."""
    lam = firing(z, centers, sigmas)
    xe = jnp.concatenate([jnp.ones((1,), z.dtype), z])
    return (lam[:, None] * xe[None, :]).reshape(-1)


def ts_output(z_raw: jax.Array, params: TSParams, clip: bool = True) -> jax.Array:
    """Unclipped TS output for one raw input vector z_raw [k]."""
    z = normalise(z_raw, params.z_scale, clip)
    return jnp.dot(regressor(z, params.centers, params.sigmas), params.conseq.reshape(-1))


@partial(jax.jit, static_argnames=("clip",))
def predict(params: TSParams, z_data: ArrayLike, clip: bool = True) -> jax.Array:
    """TS outputs [N] for raw inputs z_data [N, k] (no output clip)."""
    return jax.vmap(ts_output, in_axes=(0, None, None))(jnp.asarray(z_data), params, clip)


def ts_controller(n_rules: int = 5, n_inputs: int = 2, clip: bool = True) -> Controller:
    """The TS fuzzy controller (static: rule count, inputs, input clipping)."""
    R, k = _check_inputs(n_rules, n_inputs)

    def _check(params):
        if params.centers.shape != (R, k) or params.conseq.shape != (R, k + 1):
            fail(
                "TSParams.centers",
                params.centers.shape,
                f"of shape {(R, k)} with conseq {(R, k + 1)} for this controller",
            )

    def init(params: TSParams) -> TSState:
        _check(params)
        zero = jnp.zeros_like(params.dt)
        return TSState(integral=zero, u_last=zero, n_bad_obs=jnp.zeros(jnp.shape(zero), jnp.int32))

    def update(state: TSState, obs: Obs, params: TSParams):
        _check(params)
        bad = bad_obs(obs.e, obs.edot)
        e = jnp.where(bad, 0.0, obs.e)  # a held step computes on zeros
        edot = jnp.where(bad, 0.0, obs.edot)
        integral = jnp.where(obs.saturated, state.integral, state.integral + params.dt * e)
        z_raw = jnp.stack([e, edot, integral][:k]).astype(params.z_scale.dtype)
        u = ts_output(z_raw, params, clip)
        u = jnp.clip(u, -params.u_max, params.u_max)
        new = hold(bad, state, TSState(integral, u, state.n_bad_obs))
        new = new._replace(n_bad_obs=state.n_bad_obs + bad.astype(jnp.int32))
        u = jnp.where(bad, state.u_last, u)
        return new, u, baseline_info(u, R)

    return Controller(init, update)


@partial(jax.jit, static_argnames=("n_rules", "n_iter", "clip", "local"))
def _fit_core(z_raw, u, z_scale, ridge, width_factor, min_width, *, n_rules, n_iter, clip, local):
    zn = jax.vmap(normalise, in_axes=(0, None, None))(z_raw, z_scale, clip)
    n, k = zn.shape
    q = (jnp.arange(n_rules, dtype=zn.dtype) + 0.5) / n_rules
    c0 = jnp.quantile(zn, q, axis=0)  # deterministic init

    def assign(c):
        d2 = jnp.sum(jnp.square(zn[:, None, :] - c[None, :, :]), axis=-1)  # [N, R]
        return jax.nn.one_hot(jnp.argmin(d2, axis=1), n_rules, dtype=zn.dtype)

    def kmeans_step(c, _):
        oh = assign(c)
        cnt = jnp.sum(oh, axis=0)[:, None]
        mean = (oh.T @ zn) / jnp.maximum(cnt, 1.0)
        return jnp.where(cnt > 0, mean, c), None

    centers, _ = jax.lax.scan(kmeans_step, c0, None, length=n_iter)
    oh = assign(centers)
    cnt = jnp.sum(oh, axis=0)[:, None]
    var = (oh.T @ jnp.square(zn - oh @ centers)) / jnp.maximum(cnt, 1.0)
    global_std = jnp.std(zn, axis=0)[None, :]
    std = jnp.where(cnt > 1, jnp.sqrt(var), global_std)
    sigmas = jnp.maximum(width_factor * std, min_width)

    psi = jax.vmap(regressor, in_axes=(0, None, None))(zn, centers, sigmas)  # [N, R(k+1)]
    if local:
        # Each rule's consequent by its own firing-weighted least squares: the rules are
        # local linear models of the data (better behaved in closed loop than a global fit).
        lam = jax.vmap(firing, in_axes=(0, None, None))(zn, centers, sigmas)  # [N, R]
        xe = jnp.concatenate([jnp.ones((n, 1), zn.dtype), zn], axis=1)  # [N, k+1]

        def one_rule(w):
            sw = jnp.sqrt(w)[:, None]
            a = jnp.concatenate([sw * xe, jnp.sqrt(ridge * n) * jnp.eye(k + 1, dtype=xe.dtype)])
            b = jnp.concatenate([sw[:, 0] * u, jnp.zeros((k + 1,), u.dtype)])
            return jnp.linalg.lstsq(a, b)[0]

        theta = jax.vmap(one_rule, in_axes=1)(lam).reshape(-1)
    else:
        m = psi.shape[1]
        # Ridge as an augmented least-squares system (better conditioned than normal equations).
        a = jnp.concatenate([psi, jnp.sqrt(ridge * n) * jnp.eye(m, dtype=psi.dtype)])
        b = jnp.concatenate([u, jnp.zeros((m,), u.dtype)])
        theta = jnp.linalg.lstsq(a, b)[0]
    err = jnp.sqrt(jnp.mean(jnp.square(psi @ theta - u)))
    return centers, sigmas, theta.reshape(n_rules, k + 1), err


def _samples(z_data, u_data, n_rules):
    """(z [N, k], u [N], n_rules) of the training data, checked: at least one sample a rule."""
    z = finite("z_data", z_data)
    if z.ndim != 2 or z.shape[1] not in (2, 3):
        fail("z_data", f"array of shape {z.shape}", "of shape [N, 2] or [N, 3]")
    n = z.shape[0]
    R = integer("n_rules", n_rules, lo=1)
    if n < R:
        fail("z_data", f"array of shape {z.shape}", f"at least n_rules = {R} samples")
    u = shape("u_data", u_data, (n,))
    return z, u, R


def _input_scale(z, z_scale):
    """The checked z_scale [k]; by default each column's max |z| (1 for an all-zero one)."""
    if z_scale is None:
        z_scale = np.max(np.abs(z), axis=0)
        z_scale = np.where(z_scale > 0, z_scale, 1.0)
    return positive("z_scale", shape("z_scale", z_scale, (z.shape[1],)))


def fit_ts(
    z_data: ArrayLike,
    u_data: ArrayLike,
    n_rules: int = 5,
    *,
    z_scale: ArrayLike | None = None,
    n_iter: int = 50,
    ridge: float = 1e-6,
    width_factor: float = 1.0,
    min_width: float = 0.05,
    clip: bool = True,
    consequents: str = "local",
    dt: ArrayLike = 1e-3,
    u_max: ArrayLike = math.inf,
) -> tuple[TSParams, float]:
    """Train a TS controller offline on (z_data [N, k], u_data [N]) -> (TSParams, fit RMSE).

    z_data columns are the controller's raw inputs [e, ė(, ∫e)] in physical units;
    z_scale defaults to each column's max |z| (so the data spans [-1, 1]). ridge is
    per sample (the penalty is ridge·N·|θ|²).
    consequents: "local" (default) fits each rule by its own firing-weighted least
      squares, so every rule is a local linear model; "global" fits all rules jointly
      (lower training error, but the blend can hide locally wrong gains: on the test
      mass plant a 5-rule global fit tracked 4x worse in closed loop than the PID it
      imitates, the local fit as well as the PID).
    Host-side: validates, then runs a jitted core.
    """
    z, u, R = _samples(z_data, u_data, n_rules)
    n, k = z.shape
    n_iter = integer("n_iter", n_iter, lo=0)
    ridge = nonnegative("ridge", ridge)
    width_factor = positive("width_factor", width_factor)
    min_width = positive("min_width", min_width)
    z_scale = _input_scale(z, z_scale)
    fdt = jnp.asarray(0.0).dtype
    centers, sigmas, conseq, err = _fit_core(
        jnp.asarray(z, fdt),
        jnp.asarray(u, fdt),
        jnp.asarray(z_scale, fdt),
        jnp.asarray(float(ridge), fdt),
        jnp.asarray(float(width_factor), fdt),
        jnp.asarray(float(min_width), fdt),
        n_rules=R,
        n_iter=n_iter,
        clip=bool(clip),
        local=choice("consequents", consequents, ("global", "local")) == "local",
    )
    params = make_ts_params(
        R,
        k,
        centers=np.asarray(centers),
        sigmas=np.asarray(sigmas),
        conseq=np.asarray(conseq),
        z_scale=z_scale,
        dt=dt,
        u_max=u_max,
    )
    return params, float(err)
