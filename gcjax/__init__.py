"""gcjax: the evolving neuro-fuzzy sliding-mode G-controller (Ferdaus et al.) in JAX.

Public API (optax-style): `GSpec` (static structure), `make_params` -> `GParams`
(float hyperparameters), `g_controller(spec)` -> `Controller(init, update)` over a
padded `GState`; `Obs`/`make_obs` is one loop channel's observation.
"""

from gcjax._params import DEFAULTS as G_DEFAULTS
from gcjax._params import GParams, make_params
from gcjax._spec import FEATURES, GSpec
from gcjax._state import GState
from gcjax._types import INFO_KEYS, Controller, Obs, make_obs
from gcjax.g_controller import g_controller

__all__ = [
    "GSpec",
    "make_params",
    "GParams",
    "GState",
    "g_controller",
    "Obs",
    "make_obs",
    "Controller",
    "INFO_KEYS",
    "FEATURES",
    "G_DEFAULTS",
]
