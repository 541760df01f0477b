"""Scripted, seeded input sequences for the G-controller agreement tests.

Each `Scenario` holds a static spec (GSpec fields), a full parameter set and
open-loop inputs (e, ė, saturated, y, r) of 2,400 steps. Together they drive
every vigilance case, growth, overflow at a small capacity, pruning (also with
every rule a candidate) and merging;
`coverage` counts those on the NumPy reference so tests can assert it.
"""

from typing import NamedTuple

import numpy as np

from gcjax.numpy_reference import DEFAULTS, RefController

T = 2400
DT = 1e-3


class Scenario(NamedTuple):
    name: str
    spec: dict  # GSpec / RefController keywords: capacity, features, ...
    params: dict  # every parameter, explicitly
    inputs: dict  # e, edot, saturated, y, r: arrays of length T
    expect: tuple  # coverage keys that must be > 0


def _sat_windows(T, windows):
    sat = np.zeros(T, bool)
    for start, stop in windows:
        sat[start:stop] = True
    return sat


def levels(seed, T=T, dwell=120, amp=1.0, noise=0.02):
    """Piecewise-constant error levels with noise; ė is a noisy rate."""
    rng = np.random.default_rng(seed)
    steps = -(-T // dwell)
    e = np.repeat(rng.uniform(-amp, amp, steps), dwell)[:T]
    e = e + noise * rng.standard_normal(T)
    edot = np.repeat(rng.uniform(-amp, amp, steps), dwell)[:T] * 0.5
    edot = edot + noise * rng.standard_normal(T)
    return e, edot


def chirp(seed, T=T, f0=0.5, f1=4.0, amp=1.0, noise=0.01):
    """A linear chirp in e with its exact rate, plus noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    dur = T * DT
    phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / dur * t**2)
    freq = 2 * np.pi * (f0 + (f1 - f0) / dur * t)
    e = amp * np.sin(phase) + noise * rng.standard_normal(T)
    edot = amp * freq * np.cos(phase) + noise * rng.standard_normal(T)
    return e, edot


def converging(seed, T=T, start=0.8, end=0.05, period=40, noise=0.01):
    """Alternate between two clusters at ±gap(t) that close up over time."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)
    gap = start + (end - start) * np.minimum(t / (0.7 * T), 1.0)
    sign = np.where((t // period) % 2 == 0, 1.0, -1.0)
    e = sign * gap + noise * rng.standard_normal(T)
    edot = 0.2 * sign * gap + noise * rng.standard_normal(T)
    return e, edot


def _params(**overrides):
    p = {**DEFAULTS, **overrides}
    unknown = set(overrides) - set(DEFAULTS)
    assert not unknown, unknown
    return p


def scenarios():
    """The scripted scenarios (deterministic)."""
    out = []

    e, edot = levels(seed=1)
    out.append(
        Scenario(
            "levels",
            dict(
                capacity=8,
                features=("e", "edot"),
                g_mode="global",
                prune=False,
                merge=False,
                width_init="kfs",
            ),
            _params(
                rho_a=0.9,
                rho_b=0.05,
                g=0.3,
                k_fs=20.0,
                g0=10.0,
                z_scale=(1.0, 0.5),
                gamma=(2.0, 0.5, 0.1),
                alpha_max=(5.0, 1.0, 1.0),
                u_arc_max=2.0,
            ),
            dict(
                e=e,
                edot=edot,
                saturated=_sat_windows(T, [(300, 420), (1500, 1560)]),
                y=np.zeros(T),
                r=np.zeros(T),
            ),
            ("case1", "case2", "case3", "case4", "grown"),
        )
    )

    e, edot = chirp(seed=2)
    y = 0.3 * np.sin(np.arange(T) * DT * 2 * np.pi * 0.7)
    out.append(
        Scenario(
            "overflow",
            dict(
                capacity=3,
                features=("e", "edot", "int_e"),
                g_mode="global",
                prune=False,
                merge=False,
                width_init="distance",
            ),
            _params(
                rho_a=0.9,
                rho_b=0.05,
                g=0.2,
                k_fs=10.0,
                g0=5.0,
                z_scale=(1.0, 10.0, 0.5),
                gamma=(1.0, 0.1, 0.5),
                u_arc_max=1.0,
                sigma_min=0.05,
            ),
            dict(e=e, edot=edot, saturated=_sat_windows(T, [(800, 1000)]), y=y, r=y + e),
            ("case2", "case3", "grown", "overflow"),
        )
    )

    e, edot = levels(seed=3, dwell=200)
    y = np.cumsum(e) * DT
    out.append(
        Scenario(
            "prune",
            dict(
                capacity=6,
                features=("e", "edot", "y"),
                g_mode="global",
                prune=True,
                merge=False,
                width_init="kfs",
            ),
            _params(
                rho_a=0.9,
                rho_b=0.05,
                g=0.2,
                k_fs=20.0,
                g0=20.0,
                z_scale=(1.0, 0.5, 1.0),
                k_e=5e-3,
                prune_min_count=20.0,
                volume_power=0.5,
                gamma=(2.0, 0.5, 0.0),
                u_arc_max=2.0,
            ),
            dict(e=e, edot=edot, saturated=_sat_windows(T, [(1000, 1100)]), y=y, r=y + e),
            ("grown", "pruned"),
        )
    )

    prune = out[-1]
    out.append(
        prune._replace(
            name="prune_all",
            params={**prune.params, "k_e": 1.0, "prune_min_count": 1.0},
            expect=("grown", "pruned", "prune_kept"),
        )
    )

    e, edot = converging(seed=4, noise=0.05)
    r = 0.5 * np.ones(T)
    out.append(
        Scenario(
            "merge",
            dict(
                capacity=6,
                features=("e", "edot", "r"),
                g_mode="global",
                prune=True,
                merge=True,
                width_init="distance",
            ),
            _params(
                rho_a=0.9,
                rho_b=0.05,
                g=0.2,
                k_fs=10.0,
                g0=10.0,
                z_scale=(1.0, 1.0, 1.0),
                merge_threshold=0.8,
                k_e=1e-4,
                prune_min_count=50.0,
                sigma_min=0.05,
                u_arc_max=2.0,
            ),
            dict(
                e=e, edot=edot, saturated=_sat_windows(T, [(200, 260), (2000, 2100)]), y=r - e, r=r
            ),
            ("grown", "merged", "merge_into_partner"),
        )
    )
    return out


def run_reference(scn, g_mode=None):
    """Run the reference over a scenario; returns (controller, u, info arrays)."""
    spec = dict(scn.spec)
    if g_mode is not None:
        spec["g_mode"] = g_mode
    ctrl = RefController(**spec, **scn.params)
    inp = scn.inputs
    u, info = ctrl.run(inp["e"], inp["edot"], inp["saturated"], inp["y"], inp["r"])
    return ctrl, u, info


def coverage(ctrl, info):
    """Counts of each vigilance case and of the structural events of one run."""
    cases = np.bincount(info["case"], minlength=5)
    return dict(
        case0=int(cases[0]),
        case1=int(cases[1]),
        case2=int(cases[2]),
        case3=int(cases[3]),
        case4=int(cases[4]),
        grown=ctrl.n_grown,
        overflow=ctrl.n_overflow,
        pruned=ctrl.n_pruned,
        merged=ctrl.n_merged,
        repairs=ctrl.n_repairs,
        prune_kept=ctrl.n_prune_kept,
        merge_into_partner=ctrl.n_merge_into_partner,
        final_rules=len(ctrl.rules),
        max_rules=int(info["n_rules"].max()),
    )


if __name__ == "__main__":
    for scn in scenarios():
        for mode in ("global", "local"):
            ctrl, u, info = run_reference(scn, mode)
            print(f"{scn.name:9s} {mode:6s}", coverage(ctrl, info))
