"""One offline tuning procedure for every law the learning study compares.

The PID's procedure (`sweeps/tune.py`) made generic over a controller's params: a
log grid over d named entries (`Axis`) around a centre, flown on the training runs
as one vmapped batch; the cost is each channel's mean RMSE over the runs (a diverged
or non-finite run costs +inf); `rounds` refinements around the best point, the
log-span divided by `shrink` each time. The budget is the same for every law: about
`points**3` runs per round (per-axis points = round(points**(3/d)), at least 2).
"""
import itertools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import loop


class Axis(NamedTuple):
    """One tuned entry: params field, index into its last axis (None: a scalar field),
    the centre of the first grid and the half-span in decades."""

    field: str
    index: int | None
    center: float
    span: float


def axis_points(points: int, d: int) -> int:
    """Per-axis grid points for d axes under the budget of `points`**3 per round."""
    return max(2, int(round(points ** (3.0 / d))))


def set_values(params, axes, values):
    """`params` (stacked over channels) with `values[..., j]` written at axis j."""
    for j, ax in enumerate(axes):
        leaf = getattr(params, ax.field)
        v = values[..., j].astype(leaf.dtype)
        leaf = leaf.at[..., ax.index].set(v) if ax.index is not None else v
        params = params._replace(**{ax.field: leaf})
    return params


def make_cost(plant, controller, pp, steps, dt, n_sub=1):
    """jit(cost(base_params, values[G, n_ch, d], scenarios) -> [G, n_ch]) for `axes` set
    later through `set_values` (the axes are static: one compile per law)."""
    sim = loop.build_simulate(plant, controller, horizon_steps=steps, dt=dt, n_sub=n_sub,
                              record_every=steps)

    def build(axes):
        def one(base, values, sc):
            cp = set_values(base, axes, values)
            tr = jax.vmap(lambda s: sim(pp, cp, s))(sc)
            r = loop.rmse(tr)
            r = jnp.where(tr.diverged[:, None] | ~jnp.isfinite(r), jnp.inf, r)
            return jnp.mean(r, axis=0)
        return jax.jit(jax.vmap(one, in_axes=(None, 0, None)))
    return build


def tune(cost_fn, base, axes, scenarios, points, rounds, shrink, say=None, name=""):
    """Best values [n_ch, d] and their cost [n_ch] (see the module docstring)."""
    n_ch = np.asarray(getattr(base, axes[0].field)).shape[0]
    d = len(axes)
    n = axis_points(points, d)
    center = np.tile(np.array([a.center for a in axes], float), (n_ch, 1))
    span = np.array([a.span for a in axes], float)
    best, best_cost = center.copy(), np.full((n_ch,), np.inf)
    evaluated = 0
    for rnd in range(rounds):
        steps = np.stack([np.logspace(-s, s, n) for s in span])          # [d, n]
        mult = np.array(list(itertools.product(*steps)))                  # [G, d]
        grid = center[None] * mult[:, None, :]                            # [G, n_ch, d]
        costs = np.asarray(cost_fn(base, jnp.asarray(grid), scenarios))  # [G, n_ch]
        evaluated += len(grid)
        for c in range(n_ch):
            i = int(np.argmin(costs[:, c]))
            if costs[i, c] < best_cost[c]:
                best_cost[c], best[c] = costs[i, c], grid[i, c]
        center = best.copy()
        span = span / shrink
        if say:
            say(f"  tune {name}: round {rnd + 1}, {len(grid)} points, best mean RMSE "
                f"{np.round(best_cost, 4).tolist()}")
    return best, best_cost, evaluated


def log_center(lo, hi):
    """(centre, half-span in decades) of the log range [lo, hi]."""
    return math.sqrt(lo * hi), 0.5 * math.log10(hi / lo)
