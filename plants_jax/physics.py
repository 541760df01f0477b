"""The world the closed loop (`gcjax.loop.build_simulate(..., physics=...)`) flies a plant
in: this package's wind model as the disturbance, RK4 with the wind and actuator held over
the step as the integrator, and the payload / actuator-fault / randomisation events.

A module that has the three names `gcjax.loop.Physics` asks for; pass another
`gcjax.loop.Physics` to fly the same plants in another world.
"""

from plants_jax import events, wind
from plants_jax.integrate import step as integrator

disturbance = wind

__all__ = ["disturbance", "events", "integrator"]
