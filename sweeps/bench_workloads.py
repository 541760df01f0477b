"""The bench's workloads: the matrix of rows (`matrix`, `default_steps`), the scripted
signal and the paper setups that every peer flies too, and the timed JAX programs
(`bench_update`, `bench_loop`, `bench_grad`), each returning its measurement dict."""

import copy
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import gcjax
from gcjax import autodiff
from gcjax import capacity as capacity_buckets
from gcjax import loop
from gcjax._types import Obs
from sweeps import setups
from sweeps.bench_timing import compile_timed, measure, median_time, shard_batch

DT_UPDATE = 0.02  # s, the paper's control step for the scripted-signal workloads


class Workload(NamedTuple):
    """One row of the matrix: a group at a batch size, capacity and G mode."""

    group: str
    batch: int = 1
    capacity: int = 16
    g_mode: str = "global"
    steps: int = 0  # control steps; 0 = chosen from the batch size
    buckets: bool = False  # update: run in capacity buckets up to `capacity` (gcjax.capacity)


# --------------------------------------------------------------------- the matrix
def matrix(quick: bool = False, batches: Sequence[int] | None = None) -> list[Workload]:
    """The workloads: batch sweep at capacity 16 / global, capacity x G mode at 1,024,
    and the references at every (capacity, G mode) that a JAX workload uses."""
    W = Workload
    if quick:
        bs = batches or (1, 256)
        rows = [W("update", b) for b in bs] + [W("update", bs[-1], g_mode="local")]
        rows += [W("update", bs[-1], buckets=True)]
        rows += [W("fwmav_averaged", b) for b in bs] + [W("hexacopter_loops", bs[0])]
        rows += [W("fwmav_resolved", bs[0])]
        rows += [W("reference", 0, 16, "global"), W("reference", 0, 16, "local")]
        rows += [W("grad", 4), W("numba", bs[-1], 16, "global")]
        return rows
    bs = batches or (1, 16, 256, 1024, 4096)
    big = 1024 if 1024 in bs else bs[-1]
    rows = [W("update", b) for b in bs]
    rows += [
        W("update", big, c, m)
        for c in (8, 16, 32)
        for m in ("global", "local")
        if (c, m) != (16, "global")
    ]
    rows += [W("update", bs[0], 16, "local")]
    rows += [W("update", big, c, m, buckets=True) for c in (16, 32) for m in ("global", "local")]
    rows += [W("fwmav_averaged", b) for b in bs]
    rows += [W("fwmav_averaged", big, 16, "local"), W("fwmav_averaged", big, 32, "global")]
    small = tuple(b for b in bs if b in (1, 256, 1024)) or bs[:1]
    rows += [W("fwmav_resolved", b) for b in small]
    rows += [W("hexacopter_loops", b) for b in small]
    rows += [W("reference", 0, c, m) for c in (8, 16, 32) for m in ("global", "local")]
    rows += [W("grad", 16)]
    rows += [W("numba", big, c, m) for c in (8, 16, 32) for m in ("global", "local")]
    return rows


def default_steps(group: str, batch: int, quick: bool) -> int:
    """Control steps per run: long enough to time, bounded so a big batch stays short."""
    if group == "update":
        lo, hi, budget = (100, 500, 2**16) if quick else (250, 4000, 2**19)
    elif group == "fwmav_resolved":
        lo, hi, budget = (50, 250, 2**14) if quick else (125, 1250, 2**18)
    else:
        lo, hi, budget = (50, 250, 2**14) if quick else (100, 1000, 2**17)
    return int(min(hi, max(lo, budget // max(batch, 1))))


# ------------------------------------------------------------------ the setups
def scripted_signal(steps: int, dt: float = DT_UPDATE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e, edot, saturated) of the update workloads: two sines, saturated every 97th step.

    With the paper's parameters it grows ~7 rules in 60 s (both G modes)."""
    t = np.arange(steps) * dt
    w1, w2 = 2 * np.pi * 0.2, 2 * np.pi * 1.3
    e = 6.0 * np.sin(w1 * t) + 3.0 * np.sin(w2 * t + 0.5)
    edot = 6.0 * w1 * np.cos(w1 * t) + 3.0 * w2 * np.cos(w2 * t + 0.5)
    return e, edot, (np.arange(steps) % 97) == 0


#: the bench's workloads: the print's laws at the PID-seeded start, which every peer
#: (NumPy reference, Numba port) implements, so its numbers stay comparable over time.
#: closed-loop group -> (packaged paper config, experiment overrides)
LOOP_GROUPS = {
    "fwmav_averaged": ("paper_fwmav_pid_seeded.toml", {}),
    "fwmav_resolved": ("paper_fwmav_pid_seeded.toml", {"fidelity": "resolved", "dt": 0.0}),
    "hexacopter_loops": ("paper_hexacopter.toml", {}),
}
#: the config whose g.params the update and gradient groups use
UPDATE_CONFIG = LOOP_GROUPS["fwmav_averaged"][0]


def paper_config(name: str) -> dict[str, Any]:
    """The bench's packaged paper config `name`, checked against the paper job's schema."""
    from sweeps import paper
    from sweeps.config import load, packaged

    return load(paper.SCHEMA, packaged(name), [])


def g_params_overrides() -> dict[str, Any]:
    """The G parameters of UPDATE_CONFIG, for the scripted-signal workloads."""
    return dict(paper_config(UPDATE_CONFIG)["g"]["params"])


class Setup(NamedTuple):
    """A closed-loop group's plant, params, step, G section, scenarios and gust."""

    plant: object
    pp: object
    dt: float
    gcfg: dict
    runs: list  # [(run_refs, with_gust)]
    gust: dict


def loop_setup(group: str) -> Setup:
    """Plant, params, step and the paper's scenario list for a closed-loop group."""
    from sweeps import build

    name, overrides = LOOP_GROUPS[group]
    cfg = paper_config(name)
    exp = {**cfg["experiment"], **overrides}
    plant, pp, dt = build.build_plant(exp, cfg["plant"])
    refs = [build.parse_run(n, plant.channels) for n in cfg["paper"]["runs"]]
    runs = [(r, bool(g)) for g in cfg["paper"]["gust"] for r in refs]
    return Setup(plant, pp, dt, cfg["g"], runs, cfg["gust"])


def g_for(setup: Setup, capacity: int, g_mode: str) -> tuple[gcjax.Controller, gcjax.GParams]:
    """(controller, params stacked over channels) of the setup's G at this capacity, mode."""
    from sweeps import build

    gcfg = copy.deepcopy(setup.gcfg)
    gcfg["spec"].update(capacity=capacity, g_mode=g_mode)
    return build.build_g(gcfg, setup.plant, setup.dt)


def tiled_scenarios(setup: Setup, batch: int) -> loop.Scenario:
    """The setup's scenarios repeated to `batch`, each with its own PRNG key."""
    from sweeps import build

    base = build.scenarios(setup.plant, setup.runs, setup.gust)
    idx = np.arange(batch) % len(setup.runs)
    sc = jax.tree_util.tree_map(lambda x: x[idx], base)
    return sc._replace(key=jax.random.split(jax.random.PRNGKey(0), batch))


def _tree_batch(tree, batch):
    """Every leaf of `tree` broadcast along a new leading batch axis."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), tree)


# ------------------------------------------------------------------ workloads
def _update_program(w: Workload, capacity: int, steps: int) -> tuple[Callable, tuple]:
    """(fn, args) of the update workload at `capacity`: fn -> (final rule count, Σu,
    overflowed) per trajectory."""
    spec = gcjax.GSpec(capacity=capacity, g_mode=w.g_mode)
    ctrl = gcjax.g_controller(spec)
    params = gcjax.make_params(spec, **{**g_params_overrides(), "dt": DT_UPDATE})
    dtype = jnp.asarray(0.0).dtype
    e, edot, sat = scripted_signal(steps)
    xs = (jnp.asarray(e, dtype), jnp.asarray(edot, dtype), jnp.asarray(sat))
    scale = 1.0 + 0.1 * jnp.arange(w.batch, dtype=dtype) / max(w.batch, 1)

    def one(p, s, xs):
        zero = jnp.zeros((), dtype)

        def body(c, x):
            st, acc = c
            st, u, _ = ctrl.update(st, Obs(x[0] * s, x[1] * s, zero, zero, x[2]), p)
            return (st, acc + u), None

        (st, acc), _ = jax.lax.scan(body, (ctrl.init(p), zero), xs)
        return jnp.sum(st.active, dtype=jnp.int32), acc, capacity_buckets.overflowed(st)

    fn = jax.vmap(one, in_axes=(0, 0, None))
    return fn, shard_batch((_tree_batch(params, w.batch), scale, xs), (True, True, False))


def bench_update(w: Workload, steps: int, repeats: int) -> dict[str, Any]:
    """The controller update alone: vmap over the batch of a scan over the signal. With
    `w.buckets`, the batch runs in capacity buckets up to `w.capacity`
    (gcjax.capacity.run_bucketed; the timed call includes any bucket that overflowed)."""
    if not w.buckets:
        (rules, _, _), m = measure(*_update_program(w, w.capacity, steps), repeats)
        return dict(m, rules_final_mean=float(np.mean(np.asarray(rules))))
    programs = {}

    def run_at(c):
        if c not in programs:
            fn, args = _update_program(w, c, steps)
            programs[c] = (*compile_timed(fn, args), args)
        compiled, _, args = programs[c]
        out = jax.block_until_ready(compiled(*args))
        return out, out[2]

    buckets = capacity_buckets.ladder(w.capacity)
    (rules, _, _), ran_at, left = capacity_buckets.run_bucketed(run_at, buckets)
    run_s, runs, cpu_s = median_time(
        lambda: capacity_buckets.run_bucketed(run_at, buckets), repeats
    )
    m = dict(programs[ran_at][1], run_s=run_s, runs_s=runs, run_cpu_s=cpu_s)
    for key in ("compile_s", "compile_cpu_s"):
        m[key] = sum(programs[c][1][key] for c in programs)
    return dict(
        m, rules_final_mean=float(np.mean(np.asarray(rules))), ran_at=ran_at, buckets_left=left
    )


def bench_loop(w: Workload, steps: int, repeats: int) -> dict[str, Any]:
    """The closed loop, jit(vmap(simulate)) over the tiled scenarios, params shared."""
    setup = loop_setup(w.group)
    ctrl, cp = g_for(setup, w.capacity, w.g_mode)
    sim = setups.flight(setup.plant, ctrl, horizon_steps=steps, dt=setup.dt)
    sc = tiled_scenarios(setup, w.batch)
    fn = jax.vmap(sim, in_axes=(None, None, 0))
    trace, m = measure(fn, shard_batch((setup.pp, cp, sc), (False, False, True)), repeats)
    m["rules_final_mean"] = float(np.mean(np.asarray(trace.n_rules[:, -1])))
    m["diverged"] = int(np.sum(np.asarray(trace.diverged)))
    return m


def bench_grad(w: Workload, steps: int, repeats: int) -> dict[str, Any]:
    """d(mean RMSE)/d(alpha_init), in reverse mode through a checkpointed simulate and in
    forward mode (gcjax.autodiff, the loop without checkpoints), each as a multiple of the
    forward run. The row's time is the forward mode's, which `auto` picks for these three
    parameters."""
    setup = loop_setup("fwmav_averaged")
    ctrl, cp = g_for(setup, w.capacity, w.g_mode)
    every = max(1, int(round(math.sqrt(steps))))
    while steps % every:
        every -= 1
    sc = tiled_scenarios(setup, w.batch)

    def cost_of(checkpoint):
        sim = setups.flight(
            setup.plant,
            ctrl,
            horizon_steps=steps,
            dt=setup.dt,
            record_every=every,
            checkpoint=checkpoint,
        )

        def cost(alpha, cp, sc):
            tr = jax.vmap(sim, in_axes=(None, None, 0))(setup.pp, cp._replace(alpha_init=alpha), sc)
            return jnp.mean(loop.rmse(tr))

        return cost

    args, plain = (cp.alpha_init, cp, sc), cost_of(False)
    _, fwd = measure(plain, args, repeats)
    grad, rev = measure(jax.grad(cost_of(True)), args, repeats)
    (_, g_fwd), m = measure(autodiff.value_and_grad(plain, "forward"), args, repeats)
    finite = bool(np.all(np.isfinite(np.asarray(grad))) and np.all(np.isfinite(np.asarray(g_fwd))))
    m.update(
        forward_run_s=fwd["run_s"],
        forward_compile_s=fwd["compile_s"],
        forward_peak_bytes=fwd["peak_bytes"],
        reverse_run_s=rev["run_s"],
        reverse_compile_s=rev["compile_s"],
        reverse_peak_bytes=rev["peak_bytes"],
        grad_over_forward=m["run_s"] / fwd["run_s"],
        grad_over_forward_cpu=m["run_cpu_s"] / fwd["run_cpu_s"],
        reverse_over_forward=rev["run_s"] / fwd["run_s"],
        reverse_over_forward_cpu=rev["run_cpu_s"] / fwd["run_cpu_s"],
        record_every=every,
        grad_finite=finite,
        modes_agree=bool(np.allclose(np.asarray(grad), np.asarray(g_fwd), rtol=1e-3, atol=1e-6)),
    )
    return m


__all__ = [
    "DT_UPDATE",
    "Workload",
    "matrix",
    "default_steps",
    "scripted_signal",
    "LOOP_GROUPS",
    "paper_config",
    "g_params_overrides",
    "Setup",
    "loop_setup",
    "g_for",
    "tiled_scenarios",
    "bench_update",
    "bench_loop",
    "bench_grad",
]
