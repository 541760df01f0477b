"""`python -m sweeps tune-pid`: the PID baseline's gains, found offline by a vmapped grid.

Procedure (recorded in the paper configs' `pid.found_by`): for each loop channel, a
log-spaced grid over (kp, ki, kd) is flown on the training references (no gust) as
one vmapped batch; the cost is the mean RMSE over the references (a diverged or
non-finite run costs +inf). The grid is then refined `rounds - 1` times around the
best point, each time shrinking the log-span by `shrink`. All channels are tuned at
once with the other channels' PIDs at their configured gains.
"""
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import loop, pid
from sweeps import build, paper
from sweeps.config import ConfigError, load

SCHEMA = paper.SCHEMA


def add_arguments(p):
    p.add_argument("--plant", choices=["fwmav", "hexacopter"], default="fwmav")
    p.add_argument("--config", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--quiet", action="store_true")


def _grid(center, span_log10, points):
    """A points^3 log grid around `center` (kp, ki, kd) spanning ±span_log10 decades."""
    steps = np.logspace(-span_log10, span_log10, points) if points > 1 else np.ones(1)
    axes = [np.asarray(c) * steps for c in center]
    return np.array(list(itertools.product(*axes)))


def check_tune(tcfg):
    """The tune table: references, horizon, grid points, rounds, span and shrink."""
    refs = tcfg["references"]
    if not refs:
        raise ConfigError("config key tune.references = []: must name at least one reference")
    for k in ("points", "rounds"):
        if tcfg[k] < 1:
            raise ConfigError(f"config key tune.{k} = {tcfg[k]!r}: must be an integer >= 1")
    span = tcfg["span"]
    if len(span) != 2 or not 0 < span[0] < span[1]:
        raise ConfigError(f"config key tune.span = {span!r}: must be [lo, hi] with "
                          f"0 < lo < hi")
    if not tcfg["shrink"] >= 1:
        raise ConfigError(f"config key tune.shrink = {tcfg['shrink']!r}: must be >= 1 (the "
                          f"log-span is divided by it each round)")


def tune_setup(cfg):
    """(plant, params, dt, steps, scenarios) of the checked [tune] table: its references
    without gust over its horizon (shared by tune-pid and tune-gamma)."""
    exp, tcfg = cfg["experiment"], cfg["tune"]
    check_tune(tcfg)
    plant, pp, dt = build.build_plant(exp, cfg["plant"])
    steps = build.horizon_steps({**exp, "record_every": 1}, dt, tcfg["horizon"],
                                key="tune.horizon")
    runs = [(paper.parse_run(r, plant.channels), False) for r in tcfg["references"]]
    for i, (refs, _) in enumerate(runs):
        for ref in refs.values():
            build.check_reference_id(ref, f"tune.references[{i}]")
    return plant, pp, dt, steps, build.scenarios(plant, runs, cfg["gust"], exp["seed"])


def tune(cfg, say=print):
    """Tuned {channel: (kp, ki, kd)} and the cost at the optimum."""
    tcfg = cfg["tune"]
    plant, pp, dt, steps, sc = tune_setup(cfg)
    ctrl, base = build.build_pid(cfg["pid"], plant, dt)
    sim = loop.build_simulate(plant, ctrl, horizon_steps=steps, dt=dt)

    def cost(cp):
        tr = jax.vmap(lambda s: sim(pp, cp, s))(sc)
        r = loop.rmse(tr)                                  # [n_runs, n_ch]
        r = jnp.where(tr.diverged[:, None] | ~jnp.isfinite(r), jnp.inf, r)
        return jnp.mean(r, axis=0)                         # per channel

    batched = jax.jit(jax.vmap(cost))
    lo, hi = tcfg["span"]
    center = np.full((3,), np.sqrt(lo * hi))
    span = 0.5 * np.log10(hi / lo)
    n_ch = len(plant.channels)
    best = {ch: (np.asarray(base.kp)[c], np.asarray(base.ki)[c], np.asarray(base.kd)[c])
            for c, ch in enumerate(plant.channels)}
    centers = [center.copy() for _ in range(n_ch)]
    best_cost = np.full((n_ch,), np.inf)
    for rnd in range(int(tcfg["rounds"])):
        grids = [_grid(centers[c], span, int(tcfg["points"])) for c in range(n_ch)]
        g = np.stack(grids, axis=1)                        # [G, n_ch, 3]
        cp = base._replace(kp=jnp.asarray(g[..., 0]), ki=jnp.asarray(g[..., 1]),
                           kd=jnp.asarray(g[..., 2]),
                           **{f: jnp.broadcast_to(getattr(base, f), g.shape[:2])
                              for f in ("dt", "tau_d", "u_max")})
        t0 = time.perf_counter()
        costs = np.asarray(batched(cp))                    # [G, n_ch]
        for c, ch in enumerate(plant.channels):
            i = int(np.argmin(costs[:, c]))
            if costs[i, c] < best_cost[c]:
                best_cost[c] = costs[i, c]
                best[ch] = tuple(float(x) for x in g[i, c])
            centers[c] = np.asarray(best[ch])
        say(f"round {rnd + 1}: {len(g)} points in {time.perf_counter() - t0:.1f} s, "
            f"best mean RMSE {dict(zip(plant.channels, np.round(best_cost, 4).tolist()))}")
        span /= tcfg["shrink"]
    return best, dict(zip(plant.channels, best_cost.tolist()))


def run(args):
    path = args.config or paper.default_config(args.plant)
    cfg = load(SCHEMA, path, args.set)
    say = (lambda *a: None) if args.quiet else print
    best, costs = tune(cfg, say)
    t = cfg["tune"]
    print(f"# found by: python -m sweeps tune-pid --plant {args.plant} (vmapped log grid "
          f"{t['points']}^3 over {t['span']}, {t['rounds']} rounds, shrink {t['shrink']}; "
          f"cost = mean RMSE over {', '.join(t['references'])}, {t['horizon']} s, no gust)")
    for ch, (kp, ki, kd) in best.items():
        print(f"[pid.channels.{ch}]  # mean RMSE {costs[ch]:.4g}")
        print(f"kp = {kp:.6g}\nki = {ki:.6g}\nkd = {kd:.6g}")
    return 0
