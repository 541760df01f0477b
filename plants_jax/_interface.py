"""The uniform plant interface every plant factory returns."""

from typing import Any, Callable, NamedTuple

import jax


class EventModel(NamedTuple):
    """What the scenario events (`plants_jax.events`) need to know of a plant with
    `dynamics_ev`: its actuators, its airframe inertia, the randomisation's extra names."""

    n_actuators: int  # actuators a fault can weaken
    actuator_names: str  # how they are numbered (for messages and docs)
    principal_inertia: Callable[[Any], Any]  # params -> (3,) principal inertia
    aliases: tuple = ()  # ((name, (field or (field, index), ...)), ...)


class Plant(NamedTuple):
    """A plant: static structure plus pure functions over its params and state.

    dynamics(state, actuator, wind, params) -> state_dot (same pytree as state);
    `wind` is the air velocity in the world frame, shape (3,).
    actuator(u, params) -> (actuator, saturated): u has one entry per channel.
    outputs(state, params) -> (y, ydot), one entry per channel.
    dynamics_ev(state, actuator, wind, params, ex) -> state_dot: the dynamics under the
    scenario events of one step (`plants_jax.events.EventInputs`: actuator authority,
    payload); None where the plant has no payload or fault model. `events` describes that
    model (`EventModel`), None with it.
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
    events: EventModel | None = None
