"""`python -m sweeps tune-gamma`: the G-controller's adaptation rates γ, found offline by
the PID's procedure and budget.

The paper job's learner starts from the paper's initial state; what is left to choose
per loop is γ (the α law's rates). This runs `sweeps/lawtune.py` over γ of every loop
(several loops jointly, as the PID's) on the config's `[tune]` references, with the
same grid points, rounds, shrink and horizon as `tune-pid`, no gust, and prints the
`[g.channels.*]` lines to paste into the config.
"""

import argparse
import math
import time
from typing import Any, Callable

import numpy as np

from sweeps import build, lawtune, paper, plant_kinds
from sweeps.config import ConfigError
from sweeps.study import Study
from sweeps.tune import open_tuning, tune_setup

SCHEMA = paper.SCHEMA


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plant", choices=plant_kinds.with_config("paper"), default="fwmav")
    p.add_argument(
        "--config",
        default=None,
        help="TOML config (default: configs/paper_PLANT.toml); its [g] is tuned",
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument(
        "--range",
        nargs=2,
        type=float,
        default=(1e-2, 100.0),
        metavar=("LO", "HI"),
        help="the first grid's γ range, log-spaced (default 1e-2 100)",
    )
    p.add_argument("--quiet", action="store_true")


def check_range(lo: float, hi: float) -> None:
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ConfigError(f"--range = {lo!r} {hi!r}: must be LO HI with 0 < LO < HI")


def prepare(cfg: dict[str, Any]) -> tuple[Any, ...]:
    """Every check and host-side input of a tuning run: `tune_setup` and the learner built."""
    plant, pp, dt, steps, sc = tune_setup(cfg)
    return (plant, pp, dt, steps, sc, *build.build_g(cfg["g"], plant, dt))


def tune(
    cfg: dict[str, Any],
    gamma_range: tuple[float, float],
    say: Callable[..., Any] = print,
    prepared: tuple[Any, ...] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, float], int]:
    """({channel: γ (3,)}, {channel: mean RMSE}, evaluations) on the [tune] references."""
    tcfg = cfg["tune"]
    check_range(*gamma_range)
    plant, pp, dt, steps, sc, ctrl, base = prepared or prepare(cfg)
    axes = [lawtune.Axis("gamma", j, *lawtune.log_center(*gamma_range)) for j in range(3)]
    cost = lawtune.make_cost(plant, ctrl, pp, steps, dt)(axes)
    best, best_cost, n = lawtune.tune(
        cost,
        base,
        axes,
        sc,
        points=int(tcfg["points"]),
        rounds=int(tcfg["rounds"]),
        shrink=tcfg["shrink"],
        say=say,
        name="gamma",
        starts=int(tcfg["starts"]),
    )
    chans = plant.channels
    return (
        {ch: np.asarray(best[c]) for c, ch in enumerate(chans)},
        {ch: float(best_cost[c]) for c, ch in enumerate(chans)},
        n,
    )


def _open(args: argparse.Namespace) -> tuple[dict[str, Any], tuple[Any, ...]]:
    return open_tuning(args, prepare, lambda: check_range(*args.range))


def _execute(
    opened: tuple[dict[str, Any], tuple[Any, ...]], args: argparse.Namespace
) -> tuple[Any, ...]:
    t0 = time.perf_counter()
    cfg, prepared = opened
    best, costs, n = tune(
        cfg, tuple(args.range), (lambda *a: None) if args.quiet else print, prepared
    )
    return best, costs, n, time.perf_counter() - t0


def _report(
    opened: tuple[dict[str, Any], tuple[Any, ...]], found: tuple[Any, ...], args: argparse.Namespace
) -> None:
    best, costs, n, wall = found
    t = opened[0]["tune"]
    print(
        f"# found by: python -m sweeps tune-gamma --plant {args.plant} (sweeps/lawtune.py: "
        f"log grid {t['points']}^3 over gamma in {list(args.range)}, {t['rounds']} rounds, "
        f"shrink {t['shrink']}{', loops tuned jointly' if len(best) > 1 else ''}, "
        f"{t['starts']} start(s); cost = mean RMSE over {', '.join(t['references'])}, "
        f"{t['horizon']} s, under {', '.join(t['conditions'])}; {n} evaluations, "
        f"{wall:.0f} s)"
    )
    for ch, g in best.items():
        print(f"[g.channels.{ch}]  # mean RMSE {costs[ch]:.4g}")
        print(f"gamma = [{', '.join(f'{x:.6g}' for x in g)}]")


STUDY = Study(add_arguments, _open, _execute, _report, SCHEMA)
