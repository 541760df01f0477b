"""The runs no controller can follow: periodic references faster than the plant's
acceleration range allows, marked in the paper job's tables with their RMSE floor
(gcjax.tracking_floor) so a high RMSE there is not read as a controller's fault.
"""

from collections.abc import Mapping, Sequence
from typing import Any

import jax.numpy as jnp
import numpy as np

from gcjax import references, tracking_floor
import plants_jax
from sweeps import build, plant_kinds


def unreachable_rows(
    plant: plants_jax.Plant,
    pp: Any,
    dt: float,
    run_names: Sequence[str],
    run_refs: Sequence[Mapping[str, str]],
    periods: float = 2,
) -> dict[str, dict[str, Any]]:
    """{run: floor} for periodic references (>= 0.5 Hz) the first channel cannot follow:
    their RMSE floor under the plant's acceleration range (gcjax.tracking_floor), over
    `periods` periods, exceeds 5 % of the reference's excursion. Plants of one loop only
    (the range is the first channel's with every actuator at a limit)."""
    if len(plant.channels) != 1:
        return {}
    lo, hi = build.acceleration_range(plant, pp, dt)
    out = {}
    for name, refs in zip(run_names, run_refs):
        p = plant_kinds.reference(refs[plant.channels[0]])
        f = float(p.freq)
        if (
            int(p.kind) not in (references.KIND_SQUARE, references.KIND_SAW, references.KIND_SINE)
            or f < 0.5
        ):
            continue
        t = dt * np.arange(int(round(periods / f / dt)))
        r = np.asarray(references.reference(jnp.asarray(t), p)[0])
        floor, _ = tracking_floor.rmse_floor(r, dt, lo, hi)
        if floor > 0.05 * max(np.ptp(r), 1e-12):
            out[name] = {
                "rmse_floor": round(floor, 4),
                "acc_range": [round(lo, 2), round(hi, 2)],
                "peak_acc_needed": "unbounded"
                if int(p.kind) != references.KIND_SINE
                else round(float(p.amp) * (2 * np.pi * f) ** 2, 1),
            }
    return out
