"""The world side of one closed-loop step (`gcjax.loop`): what the controllers observe
(the reference, the measured output with its sensing events) and the plant's step under
the scenario's plant events, a diverged run's plant frozen.

`gcjax.loop._Loop` adds the controller step, the carry and the scans to this structure.
"""

import dataclasses
from typing import TYPE_CHECKING, Any, Callable

import jax
import jax.numpy as jnp

from gcjax import sensing
from gcjax._types import Controller, Obs

if TYPE_CHECKING:
    from gcjax.loop import Carry, Physics, Scenario


def scenario_parts(sc: "Scenario") -> tuple[Any, Any]:
    """(plant events, sensing events) of a scenario; (None, None) without events."""
    ev = sc.events
    return (None, None) if ev is None else (ev.plant, ev.sensing)


def event_plant(plant: Any) -> Any:
    """The plant under events, whose params are (params, EventInputs) of the step; None
    for a plant without `dynamics_ev`."""
    return (
        None
        if plant.dynamics_ev is None
        else plant._replace(dynamics=lambda s, a, w, p: plant.dynamics_ev(s, a, w, p[0], p[1]))
    )


@dataclasses.dataclass(frozen=True, eq=False)
class LoopWorld:
    """The static structure of one built loop and the world side of its step."""

    plant: Any
    ev_plant: Any  # the plant whose params are (params, EventInputs); or None
    controller: Controller
    physics: "Physics"
    ref_fn: Callable
    dt: float
    n_sub: int
    record_every: int
    checkpoint: bool
    diverge_bound: float
    max_latency: int
    n_ch: int

    def _event_model(self):
        if self.physics.events is None:
            raise ValueError(
                "physics.events = None: a scenario with plant events needs a "
                "physics with an event model (plants_jax.physics has one)"
            )
        return self.physics.events

    def _plant_at(self, pp, t, pev):
        """(plant, params) of the dynamics at time t (pp: the run's randomised params)."""
        if pev is None:
            return self.plant, pp
        if self.ev_plant is None:
            raise ValueError(
                f"plant {self.plant.name!r} has no payload or actuator-fault "
                f"model (Plant.dynamics_ev); its scenario events must be "
                f"sensing only"
            )
        return self.ev_plant, (pp, self._event_model().at(t, pev))

    def _run_params(self, pp, sc):
        """The run's plant params: randomised (once, outside the time loop) with events."""
        pev = scenario_parts(sc)[0]
        return pp if pev is None else self._event_model().randomised(pp, pev)

    def _observe(self, c: "Carry", pp, sc: "Scenario", t, sev):
        """(sensing state, key, Obs, true output y) of step k: the reference and the
        measured output."""
        ref = jax.vmap(self.ref_fn, in_axes=(None, 0))(t, sc.ref)
        r, rdot = ref[0], ref[1]
        rddot = ref[2] if len(ref) > 2 else jnp.zeros_like(r)
        y, ydot = self.plant.outputs(c.plant, pp)
        key, k_noise = jax.random.split(c.key)
        y_meas = y + sc.noise_std * jax.random.normal(k_noise, y.shape, c.sum_e2.dtype)
        ydot_meas, sense = ydot, c.sense
        if sev is not None:
            sense, y_meas, ydot_meas = sensing.measure(
                sense, sev, c.k, t, y_meas, ydot, k_noise, self.max_latency
            )
        obs = Obs(
            e=r - y_meas,
            edot=rdot - ydot_meas,
            y=y_meas,
            r=r,
            saturated=c.saturated,
            rdot=rdot,
            rddot=rddot,
        )
        return sense, key, obs, y

    def _integrate(self, c: "Carry", pp, sc: "Scenario", t, act, pev):
        """(wind state, next plant state, diverged): a diverged run's plant is frozen so
        nothing non-finite spreads (also into gradients)."""
        dyn_plant, dyn_params = self._plant_at(pp, t, pev)
        wstate, w = self.physics.disturbance.step(c.wind, t, self.dt, sc.wind)
        new_plant = self.physics.integrator(
            dyn_plant, c.plant, act, w, dyn_params, self.dt, self.n_sub
        )
        leaves = jax.tree_util.tree_leaves(new_plant)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
        big = jnp.any(jnp.stack([jnp.any(jnp.abs(x) > self.diverge_bound) for x in leaves]))
        diverged = c.diverged | ~finite | big
        new_plant = jax.tree_util.tree_map(
            lambda a, b: jnp.where(diverged, a, b), c.plant, new_plant
        )
        return wstate, new_plant, diverged
