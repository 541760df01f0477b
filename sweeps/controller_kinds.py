"""The controller kinds the experiments know, as data: one entry per controller.

An entry names the kind's config section, its labels, how it is built from the config
(or fitted to another kind's flights), how one channel's params are checked on the host,
and the projection box of its tunable fields. Nothing outside this module chooses by a
controller's name (tests/test_kinds.py greps for that).
"""

import math
from types import MappingProxyType
from collections.abc import Iterable
from typing import Any, Callable, Mapping, NamedTuple

import gcjax
from gcjax import loop, pid, ts_fuzzy
from sweeps import build
from sweeps.config import ConfigError, check_choice

_INF = math.inf


class ControllerKind(NamedTuple):
    name: str  # its config section and its name in the studies
    column: str  # its key in the paper job's results and tables
    label: str  # in tables and plots
    schema: Mapping  # its config section's schema (sweeps.config)
    #: (cfg, plant, dt) -> (controller, params stacked over channels); None: fitted
    build: Callable | None = None
    #: cfg -> (fields of one channel -> params): the host check of a swept point
    params_check: Callable | None = None
    #: the kind whose flights it is fitted to, and how: (cfg, traces, dt, n_ch) ->
    #: (controller, params stacked over channels, [fit RMSE per channel])
    fitted_on: str = ""
    fit: Callable | None = None
    #: cfg -> (controller, params type): what a fitted kind's saved params load into
    restore: Callable | None = None
    #: cfg -> None: host checks of its table (need_train: it must name training data)
    check: Callable = lambda cfg, need_train=False: None
    learns: bool = False  # has the rule counters (n_grown, n_pruned, ...) in its state
    #: the gains an offline tuning (tune-pid, the ablation's baselines) searches over
    gains: tuple = ()
    #: tunable field -> (lo, hi, lo_open, hi_open), the projection box of a grad study
    bounds: Mapping = MappingProxyType({})
    #: field -> (field of its lower bound, field of its upper bound) in the same params
    coupled_bounds: Mapping = MappingProxyType({})


def _g_check(cfg):
    spec = build.g_spec(cfg["g"])
    return lambda fields: gcjax.make_params(spec, **fields)


def _pid_check(cfg):
    return lambda fields: pid.make_pid_params(**{k: float(x) for k, x in fields.items()})


def _ts_fit(cfg, traces, dt, n_ch):
    per_ch, fits, ctrl = [], [], None
    for ch in range(n_ch):
        ctrl, p, err = build.fit_ts_from_traces(cfg["ts"], traces, dt, channel=ch)
        per_ch.append(p)
        fits.append(err)
    return ctrl, loop.stack(per_ch), fits


def _ts_restore(cfg):
    t = cfg["ts"]
    ctrl = ts_fuzzy.ts_controller(n_rules=t["n_rules"], n_inputs=len(t["inputs"]))
    return ctrl, ts_fuzzy.TSParams


G_BOUNDS = MappingProxyType(
    {
        "rho_a": (0.0, 1.0, True, False),
        "rho_b": (0.0, 1.0, True, True),
        "g": (0.0, 1.0, False, False),
        "k_fs": (0.0, _INF, True, False),
        "volume_power": (0.0, _INF, True, False),
        "prune_min_count": (0.0, _INF, False, False),
        "k_win": (1.0, _INF, True, False),
        "eps": (0.0, 1.0, True, True),
        "sigma_min": (0.0, _INF, True, False),
        "k_e": (0.0, _INF, False, False),
        "merge_threshold": (0.0, 1.0, True, False),
        "g0": (0.0, _INF, True, False),
        "gamma": (0.0, _INF, False, False),
        "nu": (0.0, _INF, False, False),
        "u_arc_max": (0.0, _INF, True, False),
        "z_scale": (0.0, _INF, True, False),
    }
)


def _build_pid(cfg, plant, dt):
    return build.build_pid(cfg["pid"], plant, dt)


def _build_g(cfg, plant, dt):
    return build.build_g(cfg["g"], plant, dt)


def _ts_check(cfg, need_train=False):
    build.check_ts(cfg["ts"], need_train)


#: in the order the paper job runs them (a fitted kind after the one it is fitted on)
REGISTRY = MappingProxyType(
    {
        k.name: k
        for k in (
            ControllerKind(
                "pid",
                "pid",
                "PID",
                build.PID_SCHEMA,
                _build_pid,
                _pid_check,
                gains=("kp", "ki", "kd"),
                bounds=MappingProxyType(
                    {"tau_d": (0.0, _INF, False, False), "u_max": (0.0, _INF, True, False)}
                ),
            ),
            ControllerKind(
                "ts",
                "ts_fuzzy",
                "TS fuzzy",
                build.TS_SCHEMA,
                fitted_on="pid",
                fit=_ts_fit,
                restore=_ts_restore,
                check=_ts_check,
            ),
            ControllerKind(
                "g",
                "g_controller",
                "G-controller",
                build.G_SCHEMA,
                _build_g,
                _g_check,
                learns=True,
                bounds=G_BOUNDS,
                coupled_bounds=MappingProxyType({"alpha_init": ("alpha_min", "alpha_max")}),
            ),
        )
    }
)
#: the kinds built from their own config section (a study may sweep their params)
BUILT = tuple(n for n, k in REGISTRY.items() if k.build is not None)
BY_COLUMN = MappingProxyType({k.column: k for k in REGISTRY.values()})


def built(name: str, key: str) -> ControllerKind:
    """The entry of a kind built from its config section (one a study can sweep)."""
    return REGISTRY[check_choice(key, name, BUILT)]


def check_names(names: Any, key: str) -> list[str]:
    """A non-empty list of distinct registered names."""
    if (
        not isinstance(names, list)
        or not names
        or any(c not in REGISTRY for c in names)
        or len(set(names)) != len(names)
    ):
        raise ConfigError(
            f"config key {key} = {names!r}: must be a list of distinct names "
            f"from {', '.join(REGISTRY)}"
        )
    return names


def needs(names: Iterable[str]) -> list[str]:
    """The built kinds the named ones fly on: themselves, or the kind they are fitted on."""
    out = []
    for n in names:
        k = REGISTRY[n]
        need = k.fitted_on or n
        if need not in out:
            out.append(need)
    return [n for n in BUILT if n in out]


def fit_info(fitted: Mapping[str, Any]) -> dict[str, Any]:
    """{fitted kind: its fit info, or None where it did not run} for a summary."""
    return {n: fitted.get(n) for n, k in REGISTRY.items() if k.fitted_on}


__all__ = [
    "ControllerKind",
    "REGISTRY",
    "BUILT",
    "BY_COLUMN",
    "built",
    "check_names",
    "needs",
    "fit_info",
]
