"""Run metrics on recorded traces, jittable and vmappable (sweeps compute them in the batch).

Rise and settling time follow MATLAB `stepinfo` on the whole response: levels are
fractions of the way from `y_init` to `y_final`, crossing times are interpolated
linearly between samples, settling is measured from `t[0]`, and undefined values
are NaN. `summarize` fixes `y_init`, `y_final` and the settling target from the
reference (docs/experiments.md gives the rule and why).

Failed runs never read as good ones: a run whose plant diverged (the loop froze it)
has NaN for every error and time metric, and `diverged_at` says when it froze; a run
whose RMSE exceeds `BLOWUP_FACTOR` times the reference's scale is `blown_up`.
"""

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from gcjax import references
from gcjax.loop import Trace


#: a channel is "blown up" when its RMSE exceeds this multiple of its reference's scale,
#: max(max r - min r, max |r|) over the run (channels whose reference is 0 throughout are
#: never blown up by this rule); every diverged run counts as blown up
BLOWUP_FACTOR = 10.0
#: the metrics that are NaN for a diverged run
DIVERGED_NAN = ("rmse", "rmse_late", "rise_time", "settling_time", "t10", "t90", "max_abs_u")
#: s: `rmse_late` is the RMSE after this time (what a learner reaches once it has learned)
LATE_AFTER = 20.0


def frozen_since(t: jax.Array, y: jax.Array) -> jax.Array:
    """Time of the first recorded sample from which `y` [T, n_ch] stays at its final
    value: where the loop froze a diverged plant, to within one recording stride."""
    same = jnp.all(y == y[-1:], axis=-1)
    changed = ~same
    last = jnp.where(jnp.any(changed), y.shape[0] - 1 - jnp.argmax(changed[::-1]), -1)
    return t[jnp.minimum(last + 1, y.shape[0] - 1)]


def blown_up(rmse_value: ArrayLike, r: ArrayLike, axis: int = 0) -> jax.Array:
    """RMSE above `BLOWUP_FACTOR` x the reference's scale (NaN RMSE: False)."""
    scale = jnp.maximum(
        jnp.max(r, axis=axis) - jnp.min(r, axis=axis), jnp.max(jnp.abs(r), axis=axis)
    )
    return (scale > 0) & (rmse_value > BLOWUP_FACTOR * scale)


def rmse(r: ArrayLike, y: ArrayLike, mask: ArrayLike | None = None) -> jax.Array:
    """Root mean square of `r - y` over the trace, or over the samples where `mask` is True
    (NaN if the mask selects nothing)."""
    e2 = jnp.square(r - y)
    if mask is None:
        return jnp.sqrt(jnp.mean(e2))
    m = jnp.asarray(mask, bool)
    n = jnp.sum(m)
    total = jnp.sum(jnp.where(m, e2, 0.0))
    return jnp.where(n > 0, jnp.sqrt(total / jnp.maximum(n, 1)), jnp.nan)


def _first_crossing(t, y, level, direction):
    """First time `y` reaches `level` going in `direction` (+1/-1), interpolated; NaN if never."""
    reached = direction * (y - level) >= 0
    i = jnp.argmax(reached)
    j = jnp.maximum(i - 1, 0)
    dy = y[i] - y[j]
    ok = (i > 0) & (dy != 0)
    frac = jnp.where(ok, (level - y[j]) / jnp.where(ok, dy, 1.0), 1.0)
    t_cross = t[j] + jnp.clip(frac, 0.0, 1.0) * (t[i] - t[j])
    return jnp.where(jnp.any(reached), t_cross, jnp.nan)


def settling_time(t: jax.Array, err: jax.Array, band: ArrayLike) -> jax.Array:
    """Time from `t[0]` after which `err` stays <= `band` to the end (interpolated entry).

    0 if it never leaves the band; NaN if it is outside at the last sample (never settles)
    or `band` is not positive. A non-finite `err` counts as outside.
    """
    out = ~(err <= band)
    n = err.shape[0]
    last = n - 1 - jnp.argmax(out[::-1])
    nxt = jnp.minimum(last + 1, n - 1)
    de = err[last] - err[nxt]
    ok = de > 0
    frac = jnp.where(ok, (err[last] - band) / jnp.where(ok, de, 1.0), 1.0)
    frac = jnp.where(jnp.isfinite(frac), jnp.clip(frac, 0.0, 1.0), 1.0)
    t_in = jnp.where(jnp.any(out), t[last] + frac * (t[nxt] - t[last]), t[0])
    return jnp.where(out[-1] | ~(band > 0), jnp.nan, t_in - t[0])


def step_info(
    t: ArrayLike,
    y: ArrayLike,
    y_init: ArrayLike,
    y_final: ArrayLike,
    settle_ref: ArrayLike | None = None,
    settle_frac: ArrayLike = 0.02,
    rise_limits: tuple[float, float] = (0.1, 0.9),
) -> dict[str, jax.Array]:
    """MATLAB-`stepinfo`-style rise and settling times of a response `y[T]` at times `t[T]`.

    rise_time: first crossing of `y_init + hi Δ` minus first crossing of `y_init + lo Δ`,
      Δ = y_final - y_init (crossings in the direction of Δ); NaN if the high level is
      never reached or Δ = 0.
    settling_time: from t[0] until |y - settle_ref| stays within settle_frac |Δ|;
      `settle_ref` defaults to `y_final` (MATLAB); it may be a [T] trace (track a signal).
    t10, t90: the two crossing times, from t[0].
    """
    t = jnp.asarray(t)
    y = jnp.asarray(y)
    delta = y_final - y_init
    direction = jnp.sign(delta)
    lo, hi = rise_limits
    t_lo = _first_crossing(t, y, y_init + lo * delta, direction)
    t_hi = _first_crossing(t, y, y_init + hi * delta, direction)
    defined = delta != 0
    rise = jnp.where(defined & ~jnp.isnan(t_hi), t_hi - t_lo, jnp.nan)
    target = y_final if settle_ref is None else settle_ref
    settle = settling_time(t, jnp.abs(y - target), settle_frac * jnp.abs(delta))
    nan = jnp.asarray(jnp.nan, rise.dtype)
    return {
        "rise_time": rise,
        "settling_time": jnp.where(defined, settle, nan),
        "t10": jnp.where(defined, t_lo - t[0], nan),
        "t90": jnp.where(defined, t_hi - t[0], nan),
    }


def rules_at(t: jax.Array, n_rules: jax.Array, times: ArrayLike | Sequence[float]) -> jax.Array:
    """Rule count at each of `times` (the last sample at or before it; the first sample
    before t[0])."""
    idx = jnp.searchsorted(t, jnp.asarray(times, t.dtype), side="right") - 1
    return n_rules[jnp.clip(idx, 0, t.shape[0] - 1)]


def step_targets(
    y: jax.Array, r: jax.Array, ref_params: references.RefParams
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(y_init, y_final, settle_ref) for `summarize`'s rise/settling rule.

    Step kinds (const and steps): y_final = the final reference value, settling to it
    (MATLAB). Other kinds: y_final = the reference's extreme level
    (`references.excursion_level`), settling = |r - y| within the band (tracking).
    """
    is_step = ref_params.kind == references.KIND_STEP
    y_init = y[0]
    y_final = jnp.where(is_step, r[-1], references.excursion_level(ref_params)).astype(y.dtype)
    settle_ref = jnp.where(is_step, y_final, r)
    return y_init, y_final, settle_ref


def summarize(
    t: ArrayLike,
    y: ArrayLike,
    r: ArrayLike,
    u: ArrayLike,
    n_rules: ArrayLike,
    ref_params: references.RefParams,
    info: Mapping[str, ArrayLike] | None = None,
    settle_frac: ArrayLike = 0.02,
    rise_limits: tuple[float, float] = (0.1, 0.9),
) -> dict[str, jax.Array]:
    """Scalars of one channel's run: traces t, y, r, u, n_rules of shape [T].

    Keys: rmse, rmse_late (after LATE_AFTER s; the whole run if shorter), rise_time,
    settling_time, t10, t90, max_abs_u, final_rules, max_rules, mean_rules, nonfinite;
    with `info` (dict of [T] traces holding grew/pruned/merged), also n_grown, n_pruned,
    n_merged. Rise/settling are NaN when anything is non-finite.
    """
    y, r, u = jnp.asarray(y), jnp.asarray(r), jnp.asarray(u)
    nonfinite = ~(jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(u)) & jnp.all(jnp.isfinite(r)))
    y_init, y_final, settle_ref = step_targets(y, r, ref_params)
    si = step_info(t, y, y_init, y_final, settle_ref, settle_frac, rise_limits)
    nan = jnp.asarray(jnp.nan, y.dtype)
    t = jnp.asarray(t)
    late = t >= jnp.where(t[-1] >= LATE_AFTER, LATE_AFTER, t[0])  # a shorter run: all of it
    out = {"rmse": rmse(r, y), "rmse_late": rmse(r, y, late)}
    out.update({k: jnp.where(nonfinite, nan, v) for k, v in si.items()})
    n_rules = jnp.asarray(n_rules)
    out.update(
        max_abs_u=jnp.max(jnp.abs(u)),
        final_rules=n_rules[-1].astype(jnp.int32),
        max_rules=jnp.max(n_rules).astype(jnp.int32),
        mean_rules=jnp.mean(n_rules.astype(y.dtype)),
        nonfinite=nonfinite,
    )
    if info is not None:
        for key, name in (("grew", "n_grown"), ("pruned", "n_pruned"), ("merged", "n_merged")):
            if key in info:
                out[name] = jnp.sum(jnp.asarray(info[key]).astype(jnp.int32))
    return out


def summarize_trace(
    trace: Trace, ref_params: references.RefParams, **kw: Any
) -> dict[str, jax.Array]:
    """`summarize` per channel of a loop trace (fields t [T], y, r, u, n_rules [T, n_ch];
    ref_params with a leading [n_ch]); returns a dict of [n_ch] arrays.

    Where the trace carries exact whole-run accumulators (sum_e2, n_steps, max_abs_u,
    diverged), they replace the values computed from the recorded samples. A diverged
    run's error and time metrics (`DIVERGED_NAN`) are NaN, `diverged_at` is the time its
    plant froze (NaN if it did not diverge); `blown_up` flags a failed channel.
    """
    per_ch = jax.vmap(
        lambda y, r, u, nr, p: summarize(trace.t, y, r, u, nr, p, **kw), in_axes=(1, 1, 1, 1, 0)
    )
    out = per_ch(trace.y, trace.r, trace.u, trace.n_rules, ref_params)
    if getattr(trace, "sum_e2", None) is not None and getattr(trace, "n_steps", None) is not None:
        out["rmse"] = jnp.sqrt(trace.sum_e2 / trace.n_steps)
    if getattr(trace, "max_abs_u", None) is not None:
        out["max_abs_u"] = trace.max_abs_u
    out["blown_up"] = blown_up(out["rmse"], trace.r, axis=0)
    if getattr(trace, "diverged", None) is not None:
        div = jnp.asarray(trace.diverged)
        out["nonfinite"] = out["nonfinite"] | div
        for k in DIVERGED_NAN:
            out[k] = jnp.where(div, jnp.asarray(jnp.nan, out[k].dtype), out[k])
        t_div = frozen_since(trace.t, trace.y)
        n_ch = out["rmse"].shape[-1]
        out["diverged_at"] = jnp.broadcast_to(
            jnp.where(div, t_div, jnp.asarray(jnp.nan, t_div.dtype)), (n_ch,)
        )
        out["blown_up"] = out["blown_up"] | div
    return out
