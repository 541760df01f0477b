"""GParams: every float hyperparameter of the G-controller, validated on the host.

All fields are arrays of the default float dtype, so changing a value never
recompiles and a batch of params can be vmapped (prune_min_count included).
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gcjax._spec import GSpec
from gcjax.validate import fail, finite, in_range, known_fields, nonnegative, positive


class GParams(NamedTuple):
    """Hyperparameters (see docs/controller.md, "Hyperparameters", for each one)."""

    rho_a: jax.Array  # vigilance: firing threshold of the winner, (0, 1]
    rho_b: jax.Array  # vigilance: V_max = rho_b · Σ V, (0, 1)
    g: jax.Array  # DS growth threshold, [0, 1]
    k_fs: jax.Array  # Σ⁻¹ = k_fs·I of a new rule (and of a repair)
    volume_power: jax.Array  # p in W = V^p (DS and ERS); 0.5, or k for the print
    prune_min_count: jax.Array  # a rule is not pruned before it has won this many samples
    prune_utility: jax.Array  # ... nor while it wins more than this share of the steps, (0, 1]
    k_win: jax.Array  # case-III shrink factor of Σ⁻¹ per stage, > 1
    eps: jax.Array  # ε-completeness level of width_init="distance", (0, 1)
    sigma_min: jax.Array  # floor of the "distance" width
    k_e: jax.Array  # ERS pruning threshold
    merge_threshold: jax.Array  # similarity needed to merge, (0, 1]
    g0: jax.Array  # G(0) = g0·I; dt·g0 is the consequents' learning rate
    alpha_init: jax.Array  # (3,) sliding gains at t = 0
    gamma: jax.Array  # (3,) learning rates of α
    nu: jax.Array  # (3,) leak of α
    alpha_min: jax.Array  # (3,) lower clip of α, alpha_min[0] > 0
    alpha_max: jax.Array  # (3,) upper clip of α
    u_arc_max: jax.Array  # saturation of u_ARC
    z_scale: jax.Array  # (k,) z = clip(z_raw / z_scale, -1, 1)
    dt: jax.Array  # controller step, s
    x_scale: jax.Array  # (n-1,) consequent inputs x = clip(x_raw / x_scale, -1, 1)
    g_leak: jax.Array  # g_law="leak": rate (1/s) of G's pull back to g0·I
    omega_sat_leak: jax.Array  # rate (1/s) at which ω decays to 0 while the actuator saturates
    omega_leak: jax.Array  # rate (1/s) at which a rule's ω decays to 0 while it does not fire


#: Defaults (starting points; tune per plant in configs/). z_scale defaults to ones(k).
DEFAULTS = dict(
    rho_a=0.9,
    rho_b=0.01,
    g=0.5,
    k_fs=10.0,
    volume_power=0.5,
    prune_min_count=50.0,
    prune_utility=1.0,
    k_win=1.1,
    eps=0.5,
    sigma_min=1e-2,
    k_e=1e-3,
    merge_threshold=0.8,
    g0=10.0,
    alpha_init=(1e-2, 1e-3, 0.0),
    gamma=(1.0, 0.1, 0.0),
    nu=(0.0, 0.0, 0.0),
    alpha_min=(1e-3, 0.0, 0.0),
    alpha_max=(10.0, 1.0, 1.0),
    u_arc_max=10.0,
    z_scale=None,
    dt=1e-3,
    x_scale=None,
    g_leak=0.0,
    omega_sat_leak=0.0,
    omega_leak=0.0,
)
VECTOR3 = ("alpha_init", "gamma", "nu", "alpha_min", "alpha_max")


def _vector(field, value, length):
    """A float vector of `length`; a scalar is broadcast, any other shape refused."""
    arr = finite(field, value)
    if arr.ndim == 0:
        return np.full((length,), float(arr))
    if arr.shape != (length,):
        fail(field, value, f"a scalar or a vector of length {length} (got shape {arr.shape})")
    return arr


def _scalar(field, value):
    arr = finite(field, value)
    if arr.ndim != 0:
        fail(field, value, "a scalar")
    return arr


def _check(v):
    """The ranges of the coerced values, and how they must relate (one line each)."""
    positive("dt", v["dt"])
    in_range("rho_a", v["rho_a"], 0.0, 1.0, lo_open=True)
    in_range("rho_b", v["rho_b"], 0.0, 1.0, lo_open=True, hi_open=True)
    in_range("g", v["g"], 0.0, 1.0)
    positive("k_fs", v["k_fs"])
    positive("volume_power", v["volume_power"])
    nonnegative("prune_min_count", v["prune_min_count"])
    in_range("prune_utility", v["prune_utility"], 0.0, 1.0, lo_open=True)
    in_range("k_win", v["k_win"], 1.0, lo_open=True)
    in_range("eps", v["eps"], 0.0, 1.0, lo_open=True, hi_open=True)
    positive("sigma_min", v["sigma_min"])
    nonnegative("k_e", v["k_e"])
    in_range("merge_threshold", v["merge_threshold"], 0.0, 1.0, lo_open=True)
    positive("g0", v["g0"])
    nonnegative("gamma", v["gamma"])
    nonnegative("nu", v["nu"])
    positive("u_arc_max", v["u_arc_max"])
    positive("z_scale", v["z_scale"])
    positive("x_scale", v["x_scale"])
    nonnegative("g_leak", v["g_leak"])
    for name in ("omega_sat_leak", "omega_leak"):
        nonnegative(name, v[name])
        if not v[name] * v["dt"] <= 1.0:
            fail(name, v[name], f"<= 1/dt = {1.0 / v['dt']:g}")
    if not v["g_leak"] * v["dt"] <= 1.0:
        fail(
            "g_leak",
            v["g_leak"],
            f"<= 1/dt = {1.0 / v['dt']:g} (G stays a convex mix of itself and g0·I)",
        )
    if not v["alpha_min"][0] > 0:
        fail(
            "alpha_min",
            v["alpha_min"],
            "a vector whose first entry is > 0 (alpha1 never reaches 0)",
        )
    if np.any(v["alpha_min"] > v["alpha_max"]):
        fail("alpha_max", v["alpha_max"], f"entrywise >= alpha_min = {v['alpha_min'].tolist()}")
    if np.any(v["alpha_init"] < v["alpha_min"]) or np.any(v["alpha_init"] > v["alpha_max"]):
        fail(
            "alpha_init",
            v["alpha_init"],
            f"entrywise within [alpha_min, alpha_max] = "
            f"[{v['alpha_min'].tolist()}, {v['alpha_max'].tolist()}]",
        )


def make_params(spec: GSpec, **overrides: Any) -> GParams:
    """Default hyperparameters with `overrides`, checked on the host (one-line ValueError)."""
    if not isinstance(spec, GSpec):
        fail("spec", type(spec).__name__, "a GSpec")
    known_fields("GParams", tuple(DEFAULTS), overrides)
    p = {**DEFAULTS, **overrides}
    if p["z_scale"] is None:
        p["z_scale"] = 1.0
    if p["x_scale"] is None:
        p["x_scale"] = 1.0
    k = spec.n_features
    v = {}
    for name in DEFAULTS:
        if name in VECTOR3:
            v[name] = _vector(name, p[name], 3)
        elif name == "z_scale":
            v[name] = _vector(name, p[name], k)
        elif name == "x_scale":
            v[name] = _vector(name, p[name], spec.n - 1)
        else:
            v[name] = _scalar(name, p[name])

    _check(v)
    dtype = jnp.asarray(0.0).dtype
    return GParams(**{name: jnp.asarray(v[name], dtype) for name in DEFAULTS})
