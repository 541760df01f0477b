"""Pure JAX UAV plants, wind models and integrators."""

from plants_jax._interface import EventModel, Plant
from plants_jax import physics
from plants_jax.integrate import rk4_step, step

__all__ = ["EventModel", "Plant", "physics", "rk4_step", "step"]
