"""Plant-side scenario events: randomised plant params at t = 0, a payload change and an
actuator fault at a time (docs/scenarios.md).

`PlantEvents` is a pytree of arrays (vmappable per run, so a batch mixes every event
class in one compile). `randomised(params, ev)` is the run's plant (`params x ev.scale`,
leaf by leaf, from t = 0); `at(t, ev)` the `EventInputs` its `Plant.dynamics_ev` takes at
control time t (each actuator's authority, the payload on board). The
neutral values (scale 1, event times +inf, payload 0, gains 1) are exact: x * 1.0,
where(t >= inf, ...) and additions of 0.0 return the nominal values bit for bit.
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from plants_jax._interface import Plant


class PlantEvents(NamedTuple):
    scale: Any  # plant-params pytree of factors on every field (ones: nominal)
    payload_t: jax.Array  # s: the payload is on board from the first step with t >= payload_t
    payload_mass: jax.Array  # kg added at payload_t (0: none)
    payload_pos: jax.Array  # (3,) m, its body-frame position (fwmav: the body frame of cg_x,
    # cp_x; hexacopter: from the frame centre O)
    fault_t: jax.Array  # s: the fault acts from the first step with t >= fault_t
    fault_gain: jax.Array  # (n_act,) each actuator's authority after fault_t (1: intact)


class EventInputs(NamedTuple):
    """What the dynamics sees during one control step (from `at`)."""

    gain: jax.Array  # (n_act,) actuator authority
    payload_mass: jax.Array  # kg on board (0 before the event)
    payload_pos: jax.Array  # (3,) m


def supports(plant: Plant) -> bool:
    """Whether the plant has a payload and actuator-fault model (`Plant.events`)."""
    return plant.dynamics_ev is not None and plant.events is not None


def neutral(plant: Plant, params: Any) -> PlantEvents:
    """Events that change nothing (host arrays in the params' dtype)."""
    if not supports(plant):
        raise ValueError(
            f"plant {plant.name!r}: no payload or actuator-fault model (Plant.events is None)"
        )
    dtype = np.asarray(jax.tree_util.tree_leaves(params)[0]).dtype
    inf = np.asarray(np.inf, dtype)
    return PlantEvents(
        jax.tree_util.tree_map(lambda x: np.ones(np.shape(x), dtype), params),
        inf,
        np.asarray(0.0, dtype),
        np.zeros((3,), dtype),
        inf,
        np.ones((plant.events.n_actuators,), dtype),
    )


def randomised(params: Any, ev: PlantEvents) -> Any:
    """The params the run starts with: every leaf times its factor."""
    return jax.tree_util.tree_map(
        lambda p, s: p * jnp.asarray(s, jnp.asarray(p).dtype), params, ev.scale
    )


def at(t: ArrayLike, ev: PlantEvents) -> EventInputs:
    """The EventInputs in force at control time t (traced; branch-free). The randomised
    params (`randomised`) are made once per run, outside the time loop: loop-invariant like
    the nominal params, so XLA compiles what depends on them alike (bit-identity at scale 1)."""
    dtype = jnp.asarray(ev.payload_mass).dtype
    mass = jnp.where(t >= ev.payload_t, ev.payload_mass, jnp.zeros((), dtype))
    gain = jnp.where(t >= ev.fault_t, ev.fault_gain, jnp.ones_like(ev.fault_gain))
    return EventInputs(gain, mass, jnp.asarray(ev.payload_pos))


def triangle_defect(inertia: ArrayLike) -> float:
    """max over the axes of (I_c - I_a - I_b) / I_c (<= 0: the triangle inequalities hold)."""
    i = np.asarray(inertia, float)
    return float(max((i[c] - i[a] - i[b]) / i[c] for a, b, c in ((0, 1, 2), (0, 2, 1), (1, 2, 0))))


def principal_inertia(plant: Plant, params: Any) -> np.ndarray:
    """(3,) principal inertia of the airframe the randomisation may change."""
    return np.asarray(plant.events.principal_inertia(params), float)


__all__ = [
    "PlantEvents",
    "EventInputs",
    "supports",
    "neutral",
    "randomised",
    "at",
    "triangle_defect",
    "principal_inertia",
]
