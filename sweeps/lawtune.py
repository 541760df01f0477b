"""One offline tuning procedure for every law the learning study compares.

The PID's procedure (`sweeps/tune.py`) made generic over a controller's params: a
log grid over d named entries (`Axis`) around a centre, flown on the training runs
as one vmapped batch; the cost is each channel's mean RMSE over the runs (a diverged
or non-finite run costs +inf); `rounds` refinements around the best point, the
log-span divided by `shrink` each time. The budget is the same for every law: about
`points**3` runs per round (per-axis points = round(points**(3/d)), at least 2).

With several channels (the hexacopter's loops) the loops are tuned jointly, by block
coordinate descent: each round visits the channels in turn and flies that channel's
grid with every other channel at its current best values, plus the incumbent itself,
so a loop's gains are chosen against its neighbours' chosen gains (a loop's RMSE
depends on the other loops: roll and pitch couple through the moving masses and the
thrust). Each channel keeps the point of lowest own cost; the reported costs are
those of the combination returned. One channel: one grid a round.
"""
import itertools
import math
from collections.abc import Sequence
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import Controller, loop
import plants_jax


class Axis(NamedTuple):
    """One tuned entry: params field, index into its last axis (None: a scalar field),
    the centre of the first grid (one value, or one per channel) and the half-span in
    decades."""

    field: str
    index: int | None
    center: float | Sequence[float]
    span: float


def axis_points(points: int, d: int) -> int:
    """Per-axis grid points for d axes under the budget of `points`**3 per round."""
    return max(2, int(round(points ** (3.0 / d))))


def set_values(params: Any, axes: Sequence[Axis], values: jax.Array) -> Any:
    """`params` (stacked over channels) with `values[..., j]` written at axis j."""
    for j, ax in enumerate(axes):
        leaf = getattr(params, ax.field)
        v = values[..., j].astype(leaf.dtype)
        leaf = leaf.at[..., ax.index].set(v) if ax.index is not None else v
        params = params._replace(**{ax.field: leaf})
    return params


def make_cost(plant: plants_jax.Plant, controller: Controller, pp: Any, steps: int, dt: float,
              n_sub: int = 1) -> Callable[[Sequence[Axis]], Callable[..., jax.Array]]:
    """jit(cost(base_params, values[G, n_ch, d], scenarios) -> [G, n_ch]) for `axes` set
    later through `set_values` (the axes are static: one compile per law)."""
    sim = loop.build_simulate(plant, controller, physics=plants_jax.physics,
                              horizon_steps=steps, dt=dt, n_sub=n_sub,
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


def tune(cost_fn: Callable[..., jax.Array], base: Any, axes: Sequence[Axis], scenarios: Any,
         points: int, rounds: int, shrink: float, say: Callable[..., Any] | None = None,
         name: str = "") -> tuple[np.ndarray, np.ndarray, int]:
    """Best values [n_ch, d], their cost [n_ch] and the number of grid rows flown (see
    the module docstring)."""
    n_ch = np.asarray(getattr(base, axes[0].field)).shape[0]
    d = len(axes)
    n = axis_points(points, d)
    span = np.array([a.span for a in axes], float)
    best = np.stack([np.broadcast_to(np.asarray(a.center, float), (n_ch,)) for a in axes],
                    axis=1)                                               # grid centres
    best_cost = np.full((n_ch,), np.inf)
    evaluated = 0

    def fly(grid):
        nonlocal evaluated
        evaluated += len(grid)
        return np.asarray(cost_fn(base, jnp.asarray(grid), scenarios))   # [G, n_ch]

    for rnd in range(rounds):
        steps = np.stack([np.logspace(-s, s, n) for s in span])          # [d, n]
        mult = np.array(list(itertools.product(*steps)))                  # [G, d]
        if n_ch == 1:
            grid = best[None] * mult[:, None, :]                          # [G, 1, d]
            costs = fly(grid)
            i = int(np.argmin(costs[:, 0]))
            if costs[i, 0] < best_cost[0]:
                best_cost[0], best[0] = costs[i, 0], grid[i, 0]
        else:
            for c in range(n_ch):
                grid = np.repeat(best[None], len(mult) + 1, axis=0)      # [G + 1, n_ch, d]
                grid[:-1, c] = best[c][None] * mult                      # the last: incumbent
                costs = fly(grid)
                i = int(np.argmin(costs[:, c]))
                best[c] = grid[i, c]
                best_cost = costs[i]       # every channel's cost at the new combination
        span = span / shrink
        if say:
            say(f"  tune {name}: round {rnd + 1}, {evaluated} points so far, best mean "
                f"RMSE {np.round(np.asarray(best_cost, float), 4).tolist()}")
    return best, best_cost, evaluated


def log_center(lo: float, hi: float) -> tuple[float, float]:
    """(centre, half-span in decades) of the log range [lo, hi]."""
    return math.sqrt(lo * hi), 0.5 * math.log10(hi / lo)
