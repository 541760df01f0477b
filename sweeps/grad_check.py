"""The finite-difference check beside `python -m sweeps grad`'s gradient.

Central differences at h and h/2 from the compiled forward cost, and the status of each
entry: "ok", "MISMATCH", or why the comparison says nothing (the rule structure moved
within ±h, or the cost is not smooth there).
"""

from typing import TYPE_CHECKING, Any

import jax.numpy as jnp
import numpy as np

from sweeps import execution

if TYPE_CHECKING:  # sweeps.grad imports this module
    from sweeps.grad_eval import Evaluator


def fd_steps(theta0: np.ndarray, scales: np.ndarray, rel: float) -> np.ndarray:
    eps = np.finfo(np.asarray(jnp.asarray(0.0)).dtype).eps
    rel = rel or eps ** (1.0 / 3.0)
    return rel * scales


def fd_check(
    ev: "Evaluator", theta0: np.ndarray, h: np.ndarray, quiet: bool
) -> tuple[list[dict[str, Any]], float]:
    """Central differences at h and h/2 for every entry, from the compiled forward.

    Returns per-entry dicts (fd, fd_half, h, structure_same: the discrete structure of
    every run equal at θ ± h to the base run's) and the base cost.
    """
    at = ev.forward

    def same(a, b):
        return all(np.array_equal(a[k], b[k]) for k in a)

    from tqdm import tqdm

    base_cost, base_sig = at(theta0)
    out = []
    for j in tqdm(
        range(len(theta0)), desc="fd", unit="param", disable=quiet or not execution.is_writer()
    ):
        vals, sigs = [], []
        for step in (h[j], h[j] / 2):
            for sign in (1.0, -1.0):
                t = theta0.copy()
                t[j] += sign * step
                c, sig = at(t)
                vals.append(c)
                sigs.append(sig)
        out.append(
            {
                "fd": float((vals[0] - vals[1]) / (2 * h[j])),
                "fd_half": float((vals[2] - vals[3]) / h[j]),
                "h": float(h[j]),
                "structure_same": bool(same(base_sig, sigs[0]) and same(base_sig, sigs[1])),
            }
        )
    return out, base_cost


def classify(
    g: float, fd: float, fd_half: float, structure_same: bool, tol: float, g_scale: float
) -> tuple[float, str]:
    """(relative error, status) of one entry's gradient against its central difference."""
    denom = max(abs(g), abs(fd), 1e-3 * g_scale, 1e-300)
    rel = abs(g - fd) / denom
    consistent = abs(fd - fd_half) <= 10 * tol * max(abs(fd), abs(fd_half), 1e-3 * g_scale)
    if not structure_same:
        status = "structure changed within ±h"
    elif not consistent:
        status = "non-smooth (FD at h and h/2 disagree)"
    elif rel <= tol:
        status = "ok"
    else:
        status = "MISMATCH"
    return rel, status
