"""Capacity buckets: run at a small rule capacity and move up only on overflow.

The cost of a step follows the capacity R (a global G is [R·n, R·n]), while the rule
count of a run stays far below the capacity one configures to be safe. A run at capacity
C in which no growth was refused (`n_overflow == 0`) is the same run as at any C' > C:
growth takes the lowest free slot, so every rule lives in the first C slots and the
slots above stay canonical (gcjax._state). `pad_state` writes such a state at C'; a run
that overflowed at C is run again at the next bucket (jax-md's allocate / overflow /
reallocate), so only the last bucket can report an overflow, and it is the configured
capacity's own.
"""

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gcjax._params import GParams
from gcjax._spec import GSpec
from gcjax._state import GState, init_state
from gcjax.validate import integer


def ladder(capacity: int, smallest: int = 8) -> tuple[int, ...]:
    """The buckets up to `capacity`: `smallest`, doubling, then `capacity` itself."""
    capacity = integer("capacity", capacity, lo=1)
    smallest = integer("smallest", smallest, lo=1)
    steps, c = [], min(smallest, capacity)
    while c < capacity:
        steps.append(c)
        c *= 2
    return (*steps, capacity)


def pad_state(state: GState, spec: GSpec, params: GParams) -> GState:
    """`state` of a run at a capacity C <= spec.capacity, written at spec.capacity: its C
    slots first, canonical empty slots above (one state; vmap it over a batch)."""
    big = init_state(spec, params)
    C, n = state.active.shape[-1], spec.n
    slots = {
        f: getattr(big, f).at[:C].set(getattr(state, f))
        for f in ("active", "center", "prec", "count", "born", "omega")
    }
    if spec.g_mode == "global":
        G = big.G.at[: C * n, : C * n].set(state.G)
    else:
        G = big.G.at[:C].set(state.G)
    return state._replace(G=G, **slots)


def overflowed(state: GState) -> jax.Array:
    """True where a run refused a growth for want of a free slot (any leading axes)."""
    return jnp.asarray(state.n_overflow) > 0


def run_bucketed(
    run_at: Callable[[int], tuple[Any, Any]], buckets: Sequence[int]
) -> tuple[Any, int, list[int]]:
    """Call `run_at(c)` -> (result, overflow flags) for each bucket c in turn until no
    flag is set or the last bucket is reached.

    Returns (result, the bucket it ran at, the buckets that overflowed and were left).
    A whole batch moves up together: rows of one program share its capacity.
    """
    left = []
    for c in buckets[:-1]:
        out, flags = run_at(c)
        if not np.any(np.asarray(flags)):
            return out, c, left
        left.append(c)
    out, _ = run_at(buckets[-1])
    return out, buckets[-1], left


__all__ = ["ladder", "pad_state", "overflowed", "run_bucketed"]
