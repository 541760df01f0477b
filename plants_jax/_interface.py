"""The uniform plant interface every plant factory returns."""
from typing import Any, Callable, NamedTuple

import jax


class Plant(NamedTuple):
    """A plant: static structure plus pure functions over its params and state.

    dynamics(state, actuator, wind, params) -> state_dot (same pytree as state);
    `wind` is the air velocity in the world frame, shape (3,).
    actuator(u, params) -> (actuator, saturated): u has one entry per channel.
    outputs(state, params) -> (y, ydot), one entry per channel.
    dynamics_ev(state, actuator, wind, params, ex) -> state_dot: the dynamics under the
    scenario events of one step (`plants_jax.events.EventInputs`: actuator authority,
    payload); None where the plant has no payload or fault model.
    """

    name: str
    channels: tuple
    make_params: Callable[..., Any]
    init_state: Callable[[Any], Any]
    dynamics: Callable[[Any, Any, jax.Array, Any], Any]
    actuator: Callable[[jax.Array, Any], tuple]
    outputs: Callable[[Any, Any], tuple]
    normalize: Callable[[Any], Any]
    dt: float
    dynamics_ev: Callable | None = None
