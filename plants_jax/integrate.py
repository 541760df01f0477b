"""Fixed-step RK4 over pytree states."""

from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from plants_jax._interface import Plant

# Stage i evaluates f at s + A_i h k_(i-1); the step adds (h/6) Σ W_i k_i.
_A = (0.0, 0.5, 0.5, 1.0)
_W = (1.0, 2.0, 2.0, 1.0)


def rk4_step(f: Callable[[Any], Any], state: Any, dt: ArrayLike, n_sub: int = 1) -> Any:
    """Advance `state` by `dt` with `n_sub` RK4 sub-steps of the autonomous `f(state)`.

    The four stages run as one `lax.scan`, so `f` is traced and compiled once instead
    of four times (a quarter of the code, also under `jax.grad`). The arithmetic is the
    textbook step's: stage inputs s + (h/2) k, then s + (h/6)(k1 + 2 k2 + 2 k3 + k4)
    summed left to right.
    """
    h = dt / n_sub
    tmap = jax.tree_util.tree_map

    def stage(s, carry, coef):
        k_prev, acc = carry
        a, w = coef
        k = f(tmap(lambda si, ki: si + (a * h).astype(ki.dtype) * ki, s, k_prev))
        return (k, tmap(lambda ai, ki: ai + w.astype(ki.dtype) * ki, acc, k)), None

    def one(s, _):
        zero = tmap(jnp.zeros_like, s)
        (_, acc), _ = jax.lax.scan(
            lambda c, x: stage(s, c, x), (zero, zero), (jnp.asarray(_A), jnp.asarray(_W))
        )
        return tmap(lambda si, ai: si + (h / 6) * ai, s, acc), None

    if n_sub == 1:
        return one(state, None)[0]
    return jax.lax.scan(one, state, None, length=n_sub)[0]


def step(
    plant: Plant,
    state: Any,
    actuator: Any,
    wind: ArrayLike,
    params: Any,
    dt: ArrayLike,
    n_sub: int = 1,
) -> Any:
    """One plant step: actuator and wind held over `dt`, then `plant.normalize`."""
    wind = jnp.asarray(wind)
    s = rk4_step(lambda x: plant.dynamics(x, actuator, wind, params), state, dt, n_sub)
    return plant.normalize(s)
