"""Types shared by every controller: the observation and the init/update pair."""

from typing import Any, Callable, NamedTuple

import jax
from jax.typing import ArrayLike


class Obs(NamedTuple):
    """One loop channel's observation, in physical units.

    `saturated` says whether the actuator was at a limit at the last step; the
    controllers use it for conditional integration (anti-windup). `rdot` and
    `rddot` (the reference's first and second derivatives) are optional: None reads
    as 0, so a controller that does not use them needs no change in its callers.
    """

    e: jax.Array
    edot: jax.Array
    y: jax.Array
    r: jax.Array
    saturated: jax.Array
    rdot: Any = None
    rddot: Any = None


def make_obs(
    e: ArrayLike,
    edot: ArrayLike,
    y: ArrayLike = 0.0,
    r: ArrayLike = 0.0,
    saturated: ArrayLike = False,
    rdot: ArrayLike = 0.0,
    rddot: ArrayLike = 0.0,
) -> Obs:
    """An `Obs` from plain numbers or arrays (y, r, rdot, rddot default to 0, not
    saturated), every field of the default float dtype (an int `e` is not kept)."""
    import jax.numpy as jnp

    dtype = jnp.result_type(float)
    e = jnp.asarray(e, dtype)
    return Obs(
        e,
        *(jnp.asarray(x, dtype) for x in (edot, y, r)),
        jnp.asarray(saturated, bool),
        jnp.asarray(rdot, dtype),
        jnp.asarray(rddot, dtype),
    )


class Controller(NamedTuple):
    """A controller as two pure functions (optax's shape).

    init(params) -> state
    update(state, obs, params) -> (state, u, info)
    """

    init: Callable[[Any], Any]
    update: Callable[[Any, Obs, Any], tuple]


INFO_KEYS = ("u_arc", "u_g", "n_rules", "case", "grew", "pruned", "merged", "rising")
