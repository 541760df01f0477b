"""The ablation study's inputs (`sweeps/ablation.py`): its variants, the checks of its
config (reference sets disjoint, names known, horizons that divide), the learner built
as configured, under the paper's laws and with each learning part frozen, and the
scenario batch of (set, reference, condition) runs. Nothing here compiles.
"""

from collections.abc import Sequence
from typing import Any

import numpy as np

from gcjax import loop, sliding_law
from plants_jax import Plant
from plants_jax import wind as wind_model
from sweeps import build, controller_kinds, lawtune
from sweeps.config import ConfigError, check_choice

CONDITIONS = ("none", "gust", "dryden")
#: the registry's tuned baselines: its built kinds that do not learn (each one a variant)
BASELINES = tuple(n for n in controller_kinds.BUILT if not controller_kinds.REGISTRY[n].learns)
LEARNER = next(n for n in controller_kinds.BUILT if controller_kinds.REGISTRY[n].learns)
#: variant -> (family: learner | sliding | baseline, what), in table order
VARIANTS = {
    "g_full": (
        "learner",
        "the learner: γ tuned, every part learning, from the paper's initial state",
    ),
    "g_paper_laws": (
        "learner",
        "the print's laws (consequents on z, G without leak, |u_ARC| "
        "ramp without leak, no pruning), γ tuned the same way",
    ),
    "g_seeded": (
        "learner",
        "g_full started from fixed_law's tuned α and never below it "
        "(α_init = α_min = that α), γ tuned the same way",
    ),
    "g_seeded_gradient": (
        "learner",
        "g_seeded under the sign-carrying α law (alpha_law = "
        '"gradient"), floored at a tenth of fixed_law\'s α',
    ),
    "g_frozen_consequents": ("learner", "g_full with ω and G frozen"),
    "g_frozen_alpha": ("learner", "g_full with α frozen at α_init"),
    "g_frozen_structure": ("learner", "g_full with no rule after the first"),
    "g_all_frozen": ("learner", "g_full with nothing learning: u_ARC at α_init"),
    "fixed_law": ("sliding", "u_ARC alone, α tuned offline"),
    "fixed_ff_fb": ("sliding", "u_ARC + fixed feedforward in ṙ, r̈: α and k_ff tuned offline"),
    **{
        n: (
            "baseline",
            f"the {controller_kinds.REGISTRY[n].label} baseline, "
            f"{', '.join(controller_kinds.REGISTRY[n].gains)} tuned offline",
        )
        for n in BASELINES
    },
    "oracle": ("sliding", "u_ARC with α tuned on each held-out reference itself (hindsight)"),
}
#: what "g_paper_laws" drops from the learner's params: the print has no leaks, no ERS
#: utility and no ω decay (and its runs grew rules only: prune off)
PAPER_DROP = ("x_scale", "g_leak", "nu", "omega_sat_leak", "omega_leak", "prune_utility")
LEARN = {
    "g_frozen_consequents": ("alpha", "structure"),
    "g_frozen_alpha": ("consequents", "structure"),
    "g_frozen_structure": ("consequents", "alpha"),
    "g_all_frozen": (),
}
#: the learners started from fixed_law's tuned α: variant -> their α floor, a share of it
SEEDED = {"g_seeded": 1.0, "g_seeded_gradient": 0.1}


def _range(t, key):
    if len(t[key]) != 2 or not 0 < t[key][0] < t[key][1]:
        raise ConfigError(f"config key tune.{key} = {t[key]!r}: must be [lo, hi] with 0 < lo < hi")
    return lawtune.log_center(*t[key])


def _check_sets(ab, channels):
    """The training and held-out runs: each a reference id (the first channel's) or
    "ch=id;ch=id", every id valid, no id of a channel in both sets."""
    sets = {"train": list(ab["train"]), "heldout": list(ab["heldout"])}
    used = {}
    for name, runs in sets.items():
        if not runs:
            raise ConfigError(f"config key ablation.{name} = []: must name at least one reference")
        used[name] = set()
        for i, r in enumerate(runs):
            if not isinstance(r, str):
                build.check_reference_id(r, f"ablation.{name}[{i}]")
            for ch, ref in build.parse_run(r, channels, key=f"ablation.{name}[{i}]").items():
                build.check_reference_id(ref, f"ablation.{name}[{i}]")
                used[name].add((ch, ref))
    shared = sorted(used["train"] & used["heldout"])
    if shared:
        raise ConfigError(
            f"config key ablation.heldout: {shared[0][1]!r} is also a training "
            f"reference (the sets must be disjoint)"
        )
    return sets


def run_channels(plant: Plant, runs: Sequence[tuple[str, str, str]]) -> list[list[int]]:
    """Per run, the indices of the channels its reference names (the ones it is scored on;
    the others hold 0 or follow another channel's reference)."""
    return [
        [plant.channels.index(ch) for ch in build.parse_run(ref, plant.channels)]
        for _, ref, _ in runs
    ]


def check_conditions(key: str, value: Sequence[str]) -> list[str]:
    """`value` as a list of distinct names from CONDITIONS, at least one."""
    conds = list(value)
    if not conds or len(set(conds)) != len(conds) or not set(conds) <= set(CONDITIONS):
        raise ConfigError(
            f"config key {key} = {conds!r}: distinct names from "
            f"{', '.join(CONDITIONS)}, at least one"
        )
    return conds


def _check_names(ab):
    """The conditions and variants (distinct known names) and the turbulence level."""
    conds = check_conditions("ablation.conditions", ab["conditions"])
    check_choice("ablation.turbulence", ab["turbulence"], tuple(wind_model.W20_KNOTS))
    variants = list(ab["variants"]) or list(VARIANTS)
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or len(set(variants)) != len(variants):
        raise ConfigError(
            f"config key ablation.variants = {ab['variants']!r}: distinct names "
            f"from {', '.join(VARIANTS)} ([] = all)"
        )
    return conds, [v for v in VARIANTS if v in variants]


def _check_tune(t):
    """The offline tuning's budget and search ranges."""
    for key in ("points", "rounds", "quick_points", "quick_rounds", "starts", "quick_starts"):
        build._int_at_least(f"tune.{key}", t[key], 1)
    check_conditions("tune.conditions", t["conditions"])
    if not t["shrink"] >= 1:
        raise ConfigError(f"config key tune.shrink = {t['shrink']!r}: must be >= 1")
    check_choice("tune.learner", t["learner"], ("gamma", "nu"))
    ranges = {
        k: _range(t, k) for k in ("pid_range", "alpha_range", "ff_range", "gamma_range", "nu_range")
    }
    if len(t["x_scale"]) != 2 or not all(x > 0 for x in t["x_scale"]):
        raise ConfigError(f"config key tune.x_scale = {t['x_scale']!r}: must be 2 numbers > 0")
    return ranges


def _horizons(exp, ab, t, dt, quick):
    """(steps, tuning steps, window steps, late_after in s), checked against each other."""
    at = {**exp, "record_every": 1}
    hkey = "experiment.quick_horizon" if quick else "experiment.horizon"
    steps = build.horizon_steps(at, dt, exp["quick_horizon"] if quick else None, key=hkey)
    tune_steps = steps if quick else build.horizon_steps(at, dt, t["horizon"], key="tune.horizon")
    window = build.horizon_steps(at, dt, ab["window"], key="ablation.window")
    if steps % window:
        raise ConfigError(
            f"config key ablation.window = {ab['window']!r}: must divide the "
            f"horizon ({steps * dt:g} s)"
        )
    late_after = min(ab["late_after"], 0.5 * steps * dt) if quick else ab["late_after"]
    if not 0 <= late_after < steps * dt:
        raise ConfigError(
            f"config key ablation.late_after = {ab['late_after']!r}: must be in [0, horizon)"
        )
    return steps, tune_steps, window, late_after


def _without_ours(values):
    """Params (shared or one channel's) without what the print does not have."""
    return {k: v for k, v in values.items() if k not in PAPER_DROP}


def _learner_variants(cfg, plant, dt):
    """The learner as configured, under the paper's own laws, and with each part frozen."""
    learner = controller_kinds.REGISTRY[LEARNER]
    gcfg = cfg[LEARNER]
    variants_g = {"g_full": learner.build(cfg, plant, dt)}
    variants_g["g_seeded"] = variants_g["g_full"]  # its α floor is set once fixed_law is tuned
    variants_g["g_seeded_gradient"] = learner.build(
        {**cfg, LEARNER: {**gcfg, "spec": {**gcfg["spec"], "alpha_law": "gradient"}}}, plant, dt
    )
    paper_cfg = {
        **gcfg,
        "spec": {
            **gcfg["spec"],
            "consequent_inputs": [],
            "g_law": "paper",
            "alpha_law": "paper",
            "alpha_leak": "sigma",
            "prune": False,
        },
        "params": _without_ours(gcfg["params"]),
        "channels": {ch: _without_ours(v) for ch, v in gcfg["channels"].items()},
    }
    variants_g["g_paper_laws"] = learner.build({**cfg, LEARNER: paper_cfg}, plant, dt)
    for name, learn in LEARN.items():
        variants_g[name] = learner.build(
            {**cfg, LEARNER: {**gcfg, "spec": {**gcfg["spec"], "learn": list(learn)}}}, plant, dt
        )
    return variants_g


def _ff_scale(g_params, c, default):
    """The fixed feedforward's input scales on channel c: the learner's (its consequents
    on ṙ, r̈ see the same signals), else tune.x_scale."""
    own = np.asarray(g_params.x_scale)[c]
    return tuple(float(x) for x in own) if own.shape == (2,) else tuple(default)


def _sliding(g_params, n_ch, x_scale, dt):
    """The fixed sliding-gain laws' params stacked over the channels: the learner's
    initial α and u_ARC limit, its feedforward input scales (else `x_scale`)."""
    return loop.stack(
        [
            sliding_law.make_sliding_params(
                alpha=np.asarray(g_params.alpha_init)[c],
                u_arc_max=float(np.asarray(g_params.u_arc_max)[c]),
                x_scale=_ff_scale(g_params, c, x_scale),
                dt=dt,
            )
            for c in range(n_ch)
        ]
    )


def _tuning(t, quick):
    """The offline tuning's budget (the quick one with `quick`) and the learner's field
    it searches."""
    return dict(
        points=t["quick_points"] if quick else t["points"],
        rounds=t["quick_rounds"] if quick else t["rounds"],
        shrink=t["shrink"],
        starts=t["quick_starts"] if quick else t["starts"],
        learner_field=t["learner"],
    )


def prepare(cfg: dict[str, Any], quick: bool = False) -> dict[str, Any]:
    """Every check and host-side input of the study (nothing compiles)."""
    exp, ab, t = cfg["experiment"], cfg["ablation"], cfg["tune"]
    plant, pp, dt = build.build_plant(exp, cfg["plant"])
    sets = _check_sets(ab, plant.channels)
    conds, variants = _check_names(ab)
    steps, tune_steps, window, late_after = _horizons(exp, ab, t, dt, quick)
    ranges = _check_tune(t)
    variants_g = _learner_variants(cfg, plant, dt)
    g_params = variants_g["g_full"][1]
    baselines = {n: controller_kinds.REGISTRY[n].build(cfg, plant, dt) for n in BASELINES}
    sl = _sliding(g_params, len(plant.channels), t["x_scale"], dt)
    runs = [(s, r, c) for s in ("train", "heldout") for c in conds for r in sets[s]]
    turb = wind_model.dryden(level=ab["turbulence"])
    sc = scenarios(plant, runs, cfg["gust"], turb, exp["seed"])
    train_sc = scenarios(
        plant,
        [("train", r, c) for c in t["conditions"] for r in sets["train"]],
        cfg["gust"],
        turb,
        exp["seed"],
    )
    return dict(
        plant=plant,
        pp=pp,
        dt=dt,
        gust=cfg["gust"],
        late_after=late_after,
        variants=variants,
        tune_steps=tune_steps,
        steps=steps,
        window=window,
        sets=sets,
        conds=conds,
        runs=runs,
        run_channels=run_channels(plant, runs),
        sc=sc,
        train_sc=train_sc,
        turb=turb,
        ranges=ranges,
        tune_conds=list(t["conditions"]),
        seed=exp["seed"],
        variants_g=variants_g,
        baselines=baselines,
        sliding=sl,
        **_tuning(t, quick),
    )


def scenarios(
    plant: Plant,
    runs: Sequence[tuple[str, str, str]],
    gust_cfg: dict[str, Any],
    turb: wind_model.WindParams,
    seed: int,
) -> loop.Scenario:
    """Scenario batch of (set, reference, condition) runs; run i draws key seed + i."""
    winds = {"none": wind_model.none(), "gust": build.wind_for(gust_cfg, True), "dryden": turb}
    return build.scenario_batch(
        plant, [(build.parse_run(ref, plant.channels), winds[cond]) for _, ref, cond in runs], seed
    )
