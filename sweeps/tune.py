"""`python -m sweeps tune-pid`: the PID baseline's gains, found offline by a vmapped grid.

Procedure (recorded in the paper configs' `pid.found_by`): `sweeps/lawtune.py`, the one
procedure every tuned law uses. A log grid over (kp, ki, kd) is flown on the training
references under `tune.conditions` (default: no wind) as one vmapped batch; the cost is
each loop's mean RMSE over those runs (a diverged or non-finite run costs +inf); the grid
is refined `rounds - 1` times around the best point, each time shrinking the log-span by
`shrink`, from `tune.starts` starting points in distinct basins (default 1). Several loops
(the hexacopter's) are tuned jointly: each loop's grid is flown with the other loops at
their current best gains.
"""

import argparse
from typing import Any, Callable

from gcjax import loop
from plants_jax import Plant, wind
from sweeps import ablation_setup, build, controller_kinds, lawtune, paper, plant_kinds
from sweeps.config import ConfigError, check_choice, load
from sweeps.study import Study

SCHEMA = paper.SCHEMA


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plant", choices=plant_kinds.with_config("paper"), default="fwmav")
    p.add_argument("--config", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--quiet", action="store_true")


def check_tune(tcfg: dict[str, Any]) -> None:
    """The tune table: references, horizon, grid points, rounds, span and shrink."""
    refs = tcfg["references"]
    if not refs:
        raise ConfigError("config key tune.references = []: must name at least one reference")
    for k in ("points", "rounds"):
        if tcfg[k] < 1:
            raise ConfigError(f"config key tune.{k} = {tcfg[k]!r}: must be an integer >= 1")
    span = tcfg["span"]
    if len(span) != 2 or not 0 < span[0] < span[1]:
        raise ConfigError(f"config key tune.span = {span!r}: must be [lo, hi] with 0 < lo < hi")
    if not tcfg["shrink"] >= 1:
        raise ConfigError(
            f"config key tune.shrink = {tcfg['shrink']!r}: must be >= 1 (the "
            f"log-span is divided by it each round)"
        )
    build._int_at_least("tune.starts", tcfg["starts"], 1)
    ablation_setup.check_conditions("tune.conditions", tcfg["conditions"])
    check_choice("tune.turbulence", tcfg["turbulence"], tuple(wind.W20_KNOTS))


def tune_setup(cfg: dict[str, Any]) -> tuple[Plant, Any, float, int, loop.Scenario]:
    """(plant, params, dt, steps, scenarios) of the checked [tune] table: each of its
    references under each of its conditions (no wind, the gust, Dryden turbulence) over
    its horizon (shared by tune-pid and tune-gamma)."""
    exp, tcfg = cfg["experiment"], cfg["tune"]
    check_tune(tcfg)
    plant, pp, dt = build.build_plant(exp, cfg["plant"])
    steps = build.horizon_steps({**exp, "record_every": 1}, dt, tcfg["horizon"], key="tune.horizon")
    for i, run in enumerate(tcfg["references"]):
        for ref in build.parse_run(run, plant.channels).values():
            build.check_reference_id(ref, f"tune.references[{i}]")
    runs = [("train", r, c) for r in tcfg["references"] for c in tcfg["conditions"]]
    turb = wind.dryden(level=tcfg["turbulence"])
    return (
        plant,
        pp,
        dt,
        steps,
        ablation_setup.scenarios(plant, runs, cfg["gust"], turb, exp["seed"]),
    )


def pid_axes(tcfg: dict[str, Any]) -> list[lawtune.Axis]:
    """The PID's gains (kp, ki, kd: `ControllerKind.gains`) on the log range `tune.span`."""
    return [
        lawtune.Axis(f, None, *lawtune.log_center(*tcfg["span"]))
        for f in controller_kinds.REGISTRY["pid"].gains
    ]


def prepare(cfg: dict[str, Any]) -> tuple[Any, ...]:
    """Every check and host-side input of a tuning run: `tune_setup` and the PID built."""
    plant, pp, dt, steps, sc = tune_setup(cfg)
    return (plant, pp, dt, steps, sc, *build.build_pid(cfg["pid"], plant, dt))


def tune(
    cfg: dict[str, Any], say: Callable[..., Any] = print, prepared: tuple[Any, ...] | None = None
) -> tuple[dict[str, tuple[float, ...]], dict[str, float], int]:
    """Tuned {channel: (kp, ki, kd)}, {channel: cost at them} and the runs flown."""
    tcfg = cfg["tune"]
    plant, pp, dt, steps, sc, ctrl, base = prepared or prepare(cfg)
    axes = pid_axes(tcfg)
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
        name="pid",
        starts=int(tcfg["starts"]),
    )
    chans = plant.channels
    return (
        {ch: tuple(float(x) for x in best[c]) for c, ch in enumerate(chans)},
        {ch: float(best_cost[c]) for c, ch in enumerate(chans)},
        n,
    )


def open_tuning(
    args: argparse.Namespace,
    prepare: Callable[[dict[str, Any]], Any],
    check_flags: Callable[[], None] = lambda: None,
) -> tuple[dict[str, Any], Any]:
    """(config, `prepare(config)`) of a tuning command: `--config` or the plant's paper
    config with `--set`, then the command's own flags (`check_flags`), then the config
    checked against `--plant` (shared by tune-pid and tune-gamma)."""
    cfg = load(SCHEMA, args.config or paper.default_config(args.plant), args.set)
    check_flags()
    build.check_plant_matches(cfg, args.plant)
    return cfg, prepare(cfg)


def _open(args: argparse.Namespace) -> tuple[dict[str, Any], tuple[Any, ...]]:
    return open_tuning(args, prepare)


def _execute(
    opened: tuple[dict[str, Any], tuple[Any, ...]], args: argparse.Namespace
) -> tuple[dict[str, tuple[float, ...]], dict[str, float], int]:
    cfg, prepared = opened
    return tune(cfg, (lambda *a: None) if args.quiet else print, prepared)


def _report(
    opened: tuple[dict[str, Any], tuple[Any, ...]], found: tuple[Any, ...], args: argparse.Namespace
) -> None:
    best, costs, n = found
    t = opened[0]["tune"]
    joint = ", loops tuned jointly" if len(best) > 1 else ""
    print(
        f"# found by: python -m sweeps tune-pid --plant {args.plant} (vmapped log grid "
        f"{t['points']}^3 over {t['span']}, {t['rounds']} rounds, shrink {t['shrink']}"
        f"{joint}, {t['starts']} start(s); cost = mean RMSE over "
        f"{', '.join(t['references'])}, {t['horizon']} s, under "
        f"{', '.join(t['conditions'])}; {n} evaluations)"
    )
    for ch, (kp, ki, kd) in best.items():
        print(f"[pid.channels.{ch}]  # mean RMSE {costs[ch]:.4g}")
        print(f"kp = {kp:.6g}\nki = {ki:.6g}\nkd = {kd:.6g}")


STUDY = Study(add_arguments, _open, _execute, _report, SCHEMA)
