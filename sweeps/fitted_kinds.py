"""The fitted controller kinds of the wind studies (Monte Carlo, the scenario suite): a
fitted kind (the TS baseline) fitted on a windless batch of the kind it is fitted on, its
params kept in the output folder so that a resumed study flies the same rules.
"""

import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import Controller, loop
from plants_jax import wind as wind_model
from sweeps import controller_kinds, execution, studies


def _fitted_params_path(out_dir, name):
    return os.path.join(out_dir, f"{name}_params.npz")


def train_fitted(
    cfg: dict[str, Any], name: str, base_setup: studies.Setup, out_dir: Path | str
) -> tuple[Controller, Any, dict[str, Any]]:
    """(controller, params stacked over channels, fit info) of a fitted kind (the TS
    baseline): loaded from the output folder when a previous (interrupted) run fitted them,
    else fitted on a batch of the kind it is fitted on (`base_setup`) flying the kind's
    `train_references` without wind."""
    kind = controller_kinds.REGISTRY[name]
    tcfg = cfg[name]
    ctrl, params_type = kind.restore(cfg)
    path = _fitted_params_path(out_dir, name)
    if os.path.exists(path):
        try:
            z = execution.load_npz(path)
            params = params_type(**{f: jnp.asarray(z[f]) for f in params_type._fields})
            ctrl.init(jax.tree_util.tree_map(lambda x: x[0], params))  # shapes fit
            return ctrl, params, {"loaded": path, "fit_rmse": z["fit_rmse"].tolist()}
        except Exception:  # noqa: BLE001 - BadZipFile, a missing field, a wrong shape
            execution.note(f"{path}: damaged (unreadable); fitting the {kind.label} baseline again")
    t0 = time.perf_counter()
    refs = studies.check_references(tcfg["train_references"], f"{name}.train_references")
    sim = studies.simulator(base_setup, record_every=1)
    ref = studies.stack_host(
        [studies.reference_params(base_setup, r, f"{name}.train_references ({r})") for r in refs]
    )
    n = len(refs)
    dtype = jnp.asarray(0.0).dtype
    sc = loop.Scenario(
        ref,
        wind_model.stack([wind_model.none()] * n),
        jnp.asarray(studies.keys(cfg["experiment"]["seed"], n)),
        jnp.zeros((n, len(base_setup.channels)), dtype),
    )
    traces = jax.jit(jax.vmap(sim, in_axes=(None, None, 0)))(
        base_setup.plant_params, base_setup.ctrl_params, sc
    )
    _, params, fit = kind.fit(cfg, traces, base_setup.dt, len(base_setup.channels))
    if execution.is_writer():
        execution.atomic_savez(
            path,
            {
                **{f: np.asarray(getattr(params, f)) for f in params._fields},
                "fit_rmse": np.asarray(fit),
            },
        )
    return (
        ctrl,
        params,
        {"train_references": refs, "fit_rmse": fit, "train_s": time.perf_counter() - t0},
    )
