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

The cost surface of a closed loop is rough: two points of the first grid can tie to
the fourth digit and lead to basins whose optima differ by far more. `starts` > 1
refines the best first-round points of distinct basins each on its own and keeps the
best end, so that the answer does not hang on such a tie (docs/learning.md). With
several channels the end of lowest mean cost is the start of a last pass in which
each channel tries every end's values for itself and keeps its own best, kept if it
lowers the mean cost.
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
from sweeps import setups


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


def make_cost(
    plant: plants_jax.Plant, controller: Controller, pp: Any, steps: int, dt: float, n_sub: int = 1
) -> Callable[[Sequence[Axis]], Callable[..., jax.Array]]:
    """jit(cost(base_params, values[G, n_ch, d], scenarios) -> [G, n_ch]) for `axes` set
    later through `set_values` (the axes are static: one compile per law)."""
    sim = setups.flight(
        plant, controller, horizon_steps=steps, dt=dt, n_sub=n_sub, record_every=steps
    )

    def build(axes):
        def one(base, values, sc):
            cp = set_values(base, axes, values)
            tr = jax.vmap(lambda s: sim(pp, cp, s))(sc)
            r = loop.rmse(tr)
            r = jnp.where(tr.diverged[:, None] | ~jnp.isfinite(r), jnp.inf, r)
            return jnp.mean(r, axis=0)

        return jax.jit(jax.vmap(one, in_axes=(None, 0, None)))

    return build


def _separated(costs: np.ndarray, n: int, d: int, keep: int) -> list[int]:
    """Up to `keep` grid rows in order of cost, each at least two grid steps (on some
    axis) from every row taken before it: the best points of distinct basins. Rows of
    infinite cost are never taken, except the best one when every row is infinite."""
    order = [int(i) for i in np.argsort(costs, kind="stable")]
    taken, where = [order[0]], [np.array(np.unravel_index(order[0], (n,) * d))]
    for i in order[1:]:
        if len(taken) == keep or not np.isfinite(costs[i]):
            break
        at = np.array(np.unravel_index(i, (n,) * d))
        if all(np.max(np.abs(at - w)) >= 2 for w in where):
            taken.append(i)
            where.append(at)
    return taken


def _round(fly, best, best_cost, mult, n, keep=1):
    """One round around `best` [n_ch, d]: (new best, its costs [n_ch], starts), where
    starts are up to `keep` (values [n_ch, d], costs) from distinct basins of this round's
    grids, the first one the new best (see `tune`)."""
    n_ch, d = best.shape
    if n_ch == 1:
        grid = best[None] * mult[:, None, :]  # [G, 1, d]
        costs = fly(grid)[:, 0]
        rows = _separated(costs, n, d, keep)
        if not costs[rows[0]] < best_cost[0]:
            return best, best_cost, [(best, best_cost)]
        starts = [(grid[i].copy(), costs[i : i + 1].copy()) for i in rows]
        return starts[0][0], starts[0][1], starts
    best, picks = best.copy(), []
    for c in range(n_ch):
        grid = np.repeat(best[None], len(mult) + 1, axis=0)  # [G + 1, n_ch, d]
        grid[:-1, c] = best[c][None] * mult  # the last: incumbent
        costs = fly(grid)
        i = int(np.argmin(costs[:, c]))
        picks.append([grid[j, c] for j in _separated(costs[:-1, c], n, d, keep)])
        best[c] = grid[i, c]
        best_cost = costs[i]  # every channel's cost at the new combination
    more = max(len(v) for v in picks)
    starts = [(best, best_cost)] + [
        (np.stack([v[min(k, len(v) - 1)] for v in picks]), np.full((n_ch,), np.inf))
        for k in range(1, more)
    ]
    return best, best_cost, starts


def _multipliers(axes, n, rounds, shrink):
    """Each round's grid [G, d] of multipliers of the centre: n log-spaced points an axis
    over ± its span in decades, the span divided by `shrink` after each round."""
    span = np.array([a.span for a in axes], float)
    mults = []
    for _ in range(rounds):
        steps = np.stack([np.logspace(-s, s, n) for s in span])  # [d, n]
        mults.append(np.array(list(itertools.product(*steps))))  # [G, d]
        span = span / shrink
    return mults


def tune(
    cost_fn: Callable[..., jax.Array],
    base: Any,
    axes: Sequence[Axis],
    scenarios: Any,
    points: int,
    rounds: int,
    shrink: float,
    say: Callable[..., Any] | None = None,
    name: str = "",
    starts: int = 1,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Best values [n_ch, d], their cost [n_ch] and the number of grid rows flown (see
    the module docstring). With `starts` > 1 the first round's grid gives up to that many
    starting points in distinct basins (the best point, then each next best at least two
    grid steps from those taken; per channel with several channels, start k taking each
    channel's k-th point); the later rounds refine each start, and the start of lowest
    mean cost over the channels wins: a near-tie in the first round no longer decides
    which basin the tuning ends in."""
    n_ch = np.asarray(getattr(base, axes[0].field)).shape[0]
    d = len(axes)
    n = axis_points(points, d)
    centre = np.stack(
        [np.broadcast_to(np.asarray(a.center, float), (n_ch,)) for a in axes], axis=1
    )  # grid centres
    evaluated = 0

    def fly(grid):
        nonlocal evaluated
        evaluated += len(grid)
        return np.asarray(cost_fn(base, jnp.asarray(grid), scenarios))  # [G, n_ch]

    mults = _multipliers(axes, n, rounds, shrink)

    def report(what, cost):
        if say:
            say(
                f"  tune {name}: {what}, {evaluated} points so far, best mean RMSE "
                f"{np.round(np.asarray(cost, float), 4).tolist()}"
            )

    _, first_cost, found = _round(
        fly, centre, np.full((n_ch,), np.inf), mults[0], n, keep=starts if rounds > 1 else 1
    )
    report("round 1", first_cost)
    ends = []
    for k, (best, best_cost) in enumerate(found):
        for rnd in range(1, rounds):
            best, best_cost, _ = _round(fly, best, best_cost, mults[rnd], n)
            at = f" (start {k + 1} of {len(found)})" if len(found) > 1 else ""
            report(f"round {rnd + 1}{at}", best_cost)
        ends.append((best, best_cost))
    best, best_cost = min(ends, key=lambda e: float(np.mean(e[1])))
    if n_ch > 1 and len(ends) > 1:
        best, best_cost = _merge(fly, best, best_cost, [e[0] for e in ends])
        report("each channel's best end", best_cost)
    return best, best_cost, evaluated


def _merge(fly, best, best_cost, ends):
    """Several channels: each channel in turn tries every start's end values for
    itself, the others at their current best, and keeps the row of lowest own cost
    (one more round of the block coordinate descent, over the ends instead of a grid),
    so that no loop is stuck with a start chosen for the others' sake. The merged
    values are kept only if their mean cost is lower: through the loops' coupling a
    channel's own gain can cost its neighbours more."""
    merged, cost = best.copy(), best_cost
    for c in range(best.shape[0]):
        grid = np.repeat(merged[None], len(ends), axis=0)  # [K, n_ch, d]
        grid[:, c] = np.stack([e[c] for e in ends])
        costs = fly(grid)
        i = int(np.argmin(costs[:, c]))
        merged[c], cost = grid[i, c], costs[i]
    return (merged, cost) if np.mean(cost) < np.mean(best_cost) else (best, best_cost)


def log_center(lo: float, hi: float) -> tuple[float, float]:
    """(centre, half-span in decades) of the log range [lo, hi]."""
    return math.sqrt(lo * hi), 0.5 * math.log10(hi / lo)
