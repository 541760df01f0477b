"""Value and gradient of a closed-loop cost in forward or reverse mode.

Reverse mode (`jax.value_and_grad`) costs a few forward runs whatever the number of
parameters, and through a checkpointed loop (`build_simulate(checkpoint=True)`) one more
to recompute each block. Forward mode (one `jax.jvp` per parameter, the tangents
vmapped so the primal run is shared) costs the primal run plus a tangent pass of
1.2-1.5 forward runs per parameter, and its memory does not grow with the horizon at
all. For the handful of sliding gains a study differentiates (three `alpha_init`
entries of the flapping MAV: 4.8-5.1x one forward run against 7.5-7.9x reverse,
docs/performance.md) forward mode is the cheaper one; `auto` takes it up to
`FORWARD_MAX` parameters.
"""

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from gcjax.validate import choice

MODES = ("auto", "forward", "reverse")
#: `auto` differentiates in forward mode up to this many scalar parameters
FORWARD_MAX = 4


def pick(mode: str, n_params: int) -> str:
    """`forward` or `reverse`: `mode` itself, or for `auto` forward up to FORWARD_MAX."""
    choice("mode", mode, MODES)
    if mode == "auto":
        return "forward" if n_params <= FORWARD_MAX else "reverse"
    return mode


def value_and_grad(
    fun: Callable[..., Any], mode: str = "auto", has_aux: bool = False
) -> Callable[..., Any]:
    """Like `jax.value_and_grad(fun, has_aux=has_aux)` (first argument, a pytree of float
    arrays, scalar output), computed in `mode`: "reverse", "forward", or "auto" (forward
    up to FORWARD_MAX scalar entries of the first argument, decided at trace time)."""
    choice("mode", mode, MODES)

    def wrapped(theta, *args):
        flat, unravel = ravel_pytree(theta)
        if pick(mode, flat.size) == "reverse":
            return jax.value_and_grad(fun, has_aux=has_aux)(theta, *args)

        def f(x):
            return fun(unravel(x), *args)

        def along(t):
            return jax.jvp(f, (flat,), (t,), has_aux=has_aux)

        basis = jnp.eye(flat.size, dtype=flat.dtype)
        if has_aux:
            value, slopes, aux = jax.vmap(along, out_axes=(None, 0, None))(basis)
            return (value, aux), unravel(slopes)
        value, slopes = jax.vmap(along, out_axes=(None, 0))(basis)
        return value, unravel(slopes)

    return wrapped


__all__ = ["MODES", "FORWARD_MAX", "pick", "value_and_grad"]
