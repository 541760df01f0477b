"""The ablation's offline tuning (`sweeps/ablation.py`): every tuned law of the chosen
variants through the same procedure and budget (`sweeps/lawtune.py`) on the training
runs, the hindsight oracle per held-out reference, and `OUT/tuned.json`, which keeps each
law as it finishes so that a resumed study does not tune it again.
"""

import time
from pathlib import Path
from typing import Any, Callable

import jax.numpy as jnp
import numpy as np

from gcjax import sliding_law
from sweeps import controller_kinds, execution, files, lawtune
from sweeps.ablation_setup import BASELINES, LEARN, SEEDED, scenarios
from sweeps.config import ConfigError

#: the file of the tuned laws in a study's folder
TUNED = "tuned.json"


class Kept:
    """The tuned laws of this study in `OUT/tuned.json`, written as each law finishes: a
    resumed study takes a kept law's values instead of tuning it again."""

    def __init__(self, out: Path, study_id: str, resume: bool):
        self.path, self.study_id = out / TUNED, study_id
        old = {}
        if resume and self.path.exists():
            try:
                old = files.read_json_checked(self.path, TUNED)
            except ConfigError:
                execution.note(
                    f"{TUNED} in {out}: damaged (not a JSON object); tuning every law again"
                )
        laws = old.get("laws") if old.get("study_id") == study_id else None
        self.laws = {k: v for k, v in laws.items() if _intact(v)} if isinstance(laws, dict) else {}
        if self.laws:
            execution.progress.note(str(out), len(self.laws), None, "tuned laws")

    def get(self, name: str) -> dict[str, Any] | None:
        return self.laws.get(name)

    def put(self, name: str, entry: dict[str, Any]) -> None:
        self.laws[name] = entry
        files.atomic_write_json(self.path, {"study_id": self.study_id, "laws": self.laws})
        execution.progress.note(str(self.path.parent), len(self.laws), None, "tuned laws")


def _intact(entry):
    """A kept law's entry has its values, its evaluations and its time."""
    return (
        isinstance(entry, dict)
        and isinstance(entry.get("best"), list)
        and isinstance(entry.get("evaluations"), int)
        and isinstance(entry.get("wall_s"), (int, float))
    )


def _tune_law(p, cost_fn, base, axes, scenarios, name, info, say, kept):
    """One law through `lawtune.tune` (or its values from `kept`); its tuned params, its
    record in `info`."""
    if kept.get(name) is None:
        t0 = time.perf_counter()
        best, cost, n = lawtune.tune(
            cost_fn,
            base,
            axes,
            scenarios,
            points=p["points"],
            rounds=p["rounds"],
            shrink=p["shrink"],
            say=say,
            name=name,
            starts=p["starts"],
        )
        kept.put(
            name,
            {
                "axes": [f"{a.field}[{a.index}]" if a.index is not None else a.field for a in axes],
                "best": np.asarray(best).tolist(),
                "train_cost": np.asarray(cost).tolist(),
                "evaluations": n,
                "wall_s": round(time.perf_counter() - t0, 2),
            },
        )
    info[name] = kept.get(name)
    return lawtune.set_values(base, axes, jnp.asarray(np.asarray(info[name]["best"])))


def tune_all(
    p: dict[str, Any], say: Callable[..., Any], kept: Kept
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Tuned params of the chosen variants' laws, on the training runs under the tuning's
    conditions (the oracle: per held-out reference), each law kept in `kept` as it is done. Returns
    ({variant: params}, {variant: record})."""
    want, info = set(p["variants"]), {}

    def law(cost_fn, base, axes, name):
        return _tune_law(p, cost_fn, base, axes, p["train_sc"], name, info, say, kept)

    out = _tune_baselines(p, want, law)
    fixed_cost, axes_a = _tune_sliding(p, want, law, out)
    _tune_learners(p, want, law, out)
    if "oracle" in want:
        out["oracle"], info["oracle"] = _tune_oracle(p, fixed_cost, axes_a, kept)
        say(
            f"  tune oracle: {len(out['oracle'])} held-out references in "
            f"{info['oracle']['wall_s']} s"
        )
    return out, info


def _cost(p, ctrl):
    """`lawtune.make_cost` of `ctrl` on the plant over the tuning's horizon."""
    return lawtune.make_cost(p["plant"], ctrl, p["pp"], p["tune_steps"], p["dt"])


def _tune_baselines(p, want, law):
    """{baseline: tuned params}: the registry's gains of each, over tune.pid_range."""
    out = {}
    for name in (n for n in BASELINES if n in want):
        ctrl, base = p["baselines"][name]
        axes = [
            lawtune.Axis(f, None, *p["ranges"]["pid_range"])
            for f in controller_kinds.REGISTRY[name].gains
        ]
        out[name] = law(_cost(p, ctrl)(axes), base, axes, name)
    return out


def _tune_sliding(p, want, law, out):
    """The fixed law and the fixed feedforward + feedback law into `out`; returns the fixed
    law's cost (None where no variant needs it) and its axes, the oracle's."""
    rng = p["ranges"]
    sl_cost = _cost(p, sliding_law.sliding_controller())
    axes_a = [lawtune.Axis("alpha", j, *rng["alpha_range"]) for j in range(3)]
    fixed_cost = sl_cost(axes_a) if want & {"fixed_law", "fixed_ff_fb", "oracle", *SEEDED} else None
    if want & {"fixed_law", "fixed_ff_fb", *SEEDED}:
        out["fixed_law"] = law(fixed_cost, p["sliding"], axes_a, "fixed_law")
    if "fixed_ff_fb" in want:  # feedback centred on the fixed law's optimum
        alpha = np.asarray(out["fixed_law"].alpha)  # [n_ch, 3]
        axes = [
            lawtune.Axis("alpha", j, tuple(alpha[:, j]), rng["alpha_range"][1] / 2)
            for j in range(3)
        ] + [lawtune.Axis("k_ff", j, *rng["ff_range"]) for j in range(2)]
        out["fixed_ff_fb"] = law(sl_cost(axes), p["sliding"], axes, "fixed_ff_fb")
    return fixed_cost, axes_a


def _tune_learners(p, want, law, out):
    """The learner's variants into `out`: g_full and g_paper_laws their rates (or g_full its
    leak), the seeded ones their rates from the fixed law's α; the frozen ones take
    g_full's."""
    rng = p["ranges"]
    for name in ("g_full", "g_paper_laws"):  # the print's laws have no ν: γ alone
        if name in want or (name == "g_full" and want & set(LEARN)):
            field = p["learner_field"] if name == "g_full" else "gamma"
            axes_g = [lawtune.Axis(field, j, *rng[f"{field}_range"]) for j in range(3)]
            ctrl, base = p["variants_g"][name]
            out[name] = law(_cost(p, ctrl)(axes_g), base, axes_g, name)
    for name in (n for n in SEEDED if n in want):
        ctrl, base = p["variants_g"][name]
        axes_g = [lawtune.Axis("gamma", j, *rng["gamma_range"]) for j in range(3)]
        out[name] = law(
            _cost(p, ctrl)(axes_g), seeded(base, out["fixed_law"].alpha, SEEDED[name]), axes_g, name
        )
    for name in want & set(LEARN):
        out[name] = out["g_full"]


def seeded(params: Any, alpha: Any, floor: float = 1.0) -> Any:
    """The learner's params started from a fixed law's gains `alpha` [n_ch, 3] and
    floored at `floor` times them (`alpha_max` raised where that α lies above it)."""
    alpha = jnp.asarray(alpha, params.alpha_init.dtype)
    return params._replace(
        alpha_init=alpha, alpha_min=floor * alpha, alpha_max=jnp.maximum(params.alpha_max, alpha)
    )


def _tune_oracle(p, fixed_cost, axes, kept):
    """The fixed law tuned on each held-out reference itself (under the tuning's
    conditions): hindsight. Each reference's values are kept in `kept` as "oracle REF"."""
    oracle, n_total, wall = {}, 0, 0.0
    for ref in p["sets"]["heldout"]:
        name = f"oracle {ref}"
        if kept.get(name) is None:
            t0 = time.perf_counter()
            one = scenarios(
                p["plant"],
                [("heldout", ref, c) for c in p["tune_conds"]],
                p["gust"],
                p["turb"],
                p["seed"],
            )
            best, _, n = lawtune.tune(
                fixed_cost,
                p["sliding"],
                axes,
                one,
                points=p["points"],
                rounds=p["rounds"],
                shrink=p["shrink"],
                starts=p["starts"],
            )
            kept.put(
                name,
                {
                    "best": np.asarray(best).tolist(),
                    "evaluations": n,
                    "wall_s": time.perf_counter() - t0,
                },
            )
        entry = kept.get(name)
        oracle[ref] = lawtune.set_values(p["sliding"], axes, jnp.asarray(np.asarray(entry["best"])))
        n_total, wall = n_total + entry["evaluations"], wall + entry["wall_s"]
    return oracle, {
        "per_reference": {r: np.asarray(v.alpha).tolist() for r, v in oracle.items()},
        "evaluations": n_total,
        "wall_s": round(wall, 2),
    }
