"""Reference trajectories: one branch-free `reference(t, p) -> (r, rdot)` for every kind
(and `reference_derivs(t, p) -> (r, rdot, rddot)`; rddot is 0 except for sines).

A `RefParams` holds every kind's parameters plus an integer `kind` code; all kinds
are evaluated and one is selected with `jnp.where`, so a stacked batch can mix kinds
under one `vmap`. Conventions (see docs/experiments.md):

- step:   r = offset + a1 u(t - t1) + a2 u(t - t2), with u(x) = 1 for x >= 0
          (the step has happened at its own instant); rdot = 0 (also at the jumps).
- square: pulse generator between offset and offset + amp, 50 % duty (`duty`),
          high first: r = offset + amp [frac(f (t - t0)) < duty]; rdot = 0.
- saw:    rising ramp from offset to offset + amp each period, then a drop:
          r = offset + amp frac(f (t - t0)); rdot = amp f.
- sine:   r = offset + amp sin(phi(t)) + amp2 sin(2 pi freq2 (t - t0))
          + amp3 sin(2 pi freq3 (t - t0)), phi = 2 pi (f tau + chirp_rate tau^2 / 2),
          tau = t - t0: a sine, a linear chirp (chirp_rate in Hz/s) or a sum of
          sines, with exact rdot and rddot.
- pwl:    piecewise-linear through (knots_t, knots_r) (+ offset), held constant
          outside the knots; rdot = the segment's slope (0 outside).
"""

import math
from collections.abc import Iterable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from gcjax.validate import fail, finite, in_range, known_fields, positive, shape

KIND_STEP, KIND_SQUARE, KIND_SAW, KIND_SINE, KIND_PWL = range(5)
KINDS = {
    "step": KIND_STEP,
    "square": KIND_SQUARE,
    "saw": KIND_SAW,
    "sine": KIND_SINE,
    "pwl": KIND_PWL,
}
N_KNOTS = 8  # static length of the piecewise-linear knot arrays (shorter ones are padded)
DEG = math.pi / 180.0


class RefParams(NamedTuple):
    """Parameters of one reference (every field a scalar array except the [N_KNOTS] knots)."""

    kind: jax.Array  # int32 code, see KINDS
    offset: jax.Array  # added to every kind
    amp: jax.Array  # square / saw / sine amplitude
    freq: jax.Array  # Hz, square / saw / sine
    duty: jax.Array  # square-wave fraction of the period spent high
    t0: jax.Array  # phase delay of the periodic kinds, s
    t1: jax.Array  # first step time, s
    a1: jax.Array  # first step size
    t2: jax.Array  # second step time, s
    a2: jax.Array  # second step size
    knots_t: jax.Array  # [N_KNOTS] strictly increasing times, s
    knots_r: jax.Array  # [N_KNOTS] values at the knots
    chirp_rate: jax.Array = 0.0  # sine: frequency slope, Hz/s
    amp2: jax.Array = 0.0  # sine: second component
    freq2: jax.Array = 1.0
    amp3: jax.Array = 0.0  # sine: third component
    freq3: jax.Array = 1.0


_DEFAULTS = dict(
    kind=KIND_STEP,
    offset=0.0,
    amp=0.0,
    freq=1.0,
    duty=0.5,
    t0=0.0,
    t1=0.0,
    a1=0.0,
    t2=0.0,
    a2=0.0,
    knots_t=tuple(float(x) for x in np.linspace(0.0, 100.0, N_KNOTS)),
    knots_r=(0.0,) * N_KNOTS,
    chirp_rate=0.0,
    amp2=0.0,
    freq2=1.0,
    amp3=0.0,
    freq3=1.0,
)


#: the scalar fields, each checked to be one value
_SCALARS = (
    "offset",
    "amp",
    "freq",
    "duty",
    "t0",
    "t1",
    "a1",
    "t2",
    "a2",
    "chirp_rate",
    "amp2",
    "freq2",
    "amp3",
    "freq3",
)


def _pad_knots(kt, kr):
    """Validate knots (2..N_KNOTS, strictly increasing) and pad to N_KNOTS by holding the
    last value."""
    kt = finite("knots_t", kt).reshape(-1)
    kr = finite("knots_r", kr).reshape(-1)
    if not 2 <= kt.size <= N_KNOTS:
        fail("knots_t", kt, f"2 to {N_KNOTS} knots")
    if kr.size != kt.size:
        fail("knots_r", kr, f"as many values as knots_t ({kt.size})")
    if np.any(np.diff(kt) <= 0):
        fail("knots_t", kt, "strictly increasing")
    n_pad = N_KNOTS - kt.size
    kt = np.concatenate([kt, kt[-1] + np.arange(1, n_pad + 1, dtype=float)])
    kr = np.concatenate([kr, np.full(n_pad, kr[-1])])
    return kt, kr


def _preset_fields(name, presets):
    """Every field of the reference `name` (a preset id of `presets` or a bare kind), before
    overrides."""
    table = dict(presets or {})
    if name in table:
        fields = {**_DEFAULTS, **table[name]}
    elif name in KINDS:
        fields = {**_DEFAULTS, "kind": KINDS[name]}
    else:
        kinds = ", ".join(KINDS)
        fail(
            "name",
            name,
            f"a reference id ({', '.join(table)}) or a kind ({kinds})"
            if table
            else f"a kind ({kinds}), or a preset id with its table (presets=)",
        )
    return fields


def make_reference(
    name: str, presets: Mapping[str, Mapping[str, Any]] | None = None, **overrides: Any
) -> RefParams:
    """A validated `RefParams`: a bare kind name ("step", "square", "saw", "sine", "pwl") or
    an id of `presets` (id -> fields with `kind` by name: a plant's own, beside it, e.g.
    `plants_jax.altitude_references.REFERENCES`, `plants_jax.hexacopter.REFERENCES`), with
    field overrides."""
    fields = _preset_fields(name, presets)
    known_fields("RefParams", RefParams._fields, overrides)
    fields.update(overrides)
    kind = fields["kind"]
    kind = KINDS[kind] if isinstance(kind, str) and kind in KINDS else kind
    if (
        isinstance(kind, bool)
        or not isinstance(kind, (int, np.integer))
        or kind not in KINDS.values()
    ):
        fail("kind", kind, f"one of {', '.join(KINDS)} or its code 0..{len(KINDS) - 1}")
    scalars = {}
    for key in _SCALARS:
        scalars[key] = shape(key, fields[key], ())
    for key in ("freq", "freq2", "freq3"):
        positive(key, scalars[key])
    in_range("duty", scalars["duty"], 0.0, 1.0, lo_open=True, hi_open=True)
    kt, kr = _pad_knots(fields["knots_t"], fields["knots_r"])
    fdt = jnp.asarray(0.0).dtype
    vals = {k: jnp.asarray(v, fdt) for k, v in scalars.items()}
    return RefParams(
        kind=jnp.asarray(int(kind), jnp.int32),
        knots_t=jnp.asarray(kt, fdt),
        knots_r=jnp.asarray(kr, fdt),
        **vals,
    )


def stack_references(
    params: Iterable[RefParams | str], presets: Mapping[str, Mapping[str, Any]] | None = None
) -> RefParams:
    """Stack `RefParams` (or preset ids, see `make_reference`) along a new leading axis,
    for `vmap`."""
    params = [make_reference(p, presets) if isinstance(p, str) else p for p in params]
    if not params:
        fail("params", [], "a non-empty list of RefParams or ids")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *params)


def scale_reference(p: RefParams, factor: ArrayLike) -> RefParams:
    """Multiply every level (offset, amp, step sizes, knot values) by `factor`; times unchanged."""
    return p._replace(
        offset=p.offset * factor,
        amp=p.amp * factor,
        a1=p.a1 * factor,
        a2=p.a2 * factor,
        knots_r=p.knots_r * factor,
        amp2=p.amp2 * factor,
        amp3=p.amp3 * factor,
    )


def _pwl(t, kt, kr):
    """Piecewise-linear value and slope, as a sum of clipped ramps (no gather, vmap-safe)."""
    lead = (1,) * t.ndim
    t_lo = jnp.reshape(kt[:-1], lead + (-1,))
    t_hi = jnp.reshape(kt[1:], lead + (-1,))
    slope = jnp.reshape((kr[1:] - kr[:-1]) / (kt[1:] - kt[:-1]), lead + (-1,))
    tt = t[..., None]
    r = kr[0] + jnp.sum(slope * jnp.clip(tt - t_lo, 0.0, t_hi - t_lo), axis=-1)
    rdot = jnp.sum(jnp.where((tt >= t_lo) & (tt < t_hi), slope, 0.0), axis=-1)
    return r, rdot


def reference(t: ArrayLike, p: RefParams) -> tuple[jax.Array, jax.Array]:
    """(r, rdot) at time(s) `t` (any shape) for one `RefParams`; vmap over a stacked batch."""
    r, rdot, _ = reference_derivs(t, p)
    return r, rdot


def _sines(tau, p):
    """(r, rdot, rddot) of the sine kind without its offset: a (chirped) sine plus two
    fixed-frequency components."""
    two_pi = 2.0 * jnp.pi
    phi = two_pi * (p.freq * tau + 0.5 * p.chirp_rate * tau * tau)
    w = two_pi * (p.freq + p.chirp_rate * tau)
    s, c = jnp.sin(phi), jnp.cos(phi)
    r, d, dd = p.amp * s, w * p.amp * c, p.amp * (two_pi * p.chirp_rate * c - w * w * s)
    for a, f in ((p.amp2, p.freq2), (p.amp3, p.freq3)):
        wk = two_pi * f
        sk, ck = jnp.sin(wk * tau), jnp.cos(wk * tau)
        r, d, dd = r + a * sk, d + wk * a * ck, dd - wk * wk * a * sk
    return r, d, dd


def reference_derivs(t: ArrayLike, p: RefParams) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(r, rdot, rddot) at time(s) `t`; rddot is the sine kind's (0 for the others,
    whose jumps have no finite second derivative)."""
    dtype = jnp.result_type(t, p.amp)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.asarray(0.0).dtype
    t = jnp.asarray(t, dtype)
    zero = jnp.zeros_like(t)

    r_step = p.offset + p.a1 * (t >= p.t1) + p.a2 * (t >= p.t2)

    phase = p.freq * (t - p.t0)
    frac = phase - jnp.floor(phase)
    r_square = p.offset + p.amp * (frac < p.duty)
    r_saw = p.offset + p.amp * frac
    r_sine, d_sine, dd_sine = _sines(t - p.t0, p)
    r_sine = p.offset + r_sine
    r_pwl, d_pwl = _pwl(t, p.knots_t, p.knots_r)
    r_pwl = p.offset + r_pwl

    k = p.kind
    r = jnp.where(
        k == KIND_STEP,
        r_step,
        jnp.where(
            k == KIND_SQUARE,
            r_square,
            jnp.where(k == KIND_SAW, r_saw, jnp.where(k == KIND_SINE, r_sine, r_pwl)),
        ),
    )
    rdot = jnp.where(
        (k == KIND_STEP) | (k == KIND_SQUARE),
        zero,
        jnp.where(k == KIND_SAW, zero + p.amp * p.freq, jnp.where(k == KIND_SINE, d_sine, d_pwl)),
    )
    rddot = jnp.where(k == KIND_SINE, dd_sine, zero)
    return r.astype(dtype), rdot.astype(dtype), rddot.astype(dtype)


def excursion_level(p: RefParams) -> jax.Array:
    """The level that defines a non-step reference's Δ (its maximum amplitude):
    offset + amp for square/saw/sine; for pwl, the knot value farthest from the first."""
    far = p.knots_r[jnp.argmax(jnp.abs(p.knots_r - p.knots_r[0]))]
    return jnp.where(p.kind == KIND_PWL, p.offset + far, p.offset + p.amp)
