"""`python -m sweeps bench`: throughput, compile time and memory, against the NumPy reference.

Workloads (the matrix is `matrix(quick)`; docs/performance.md says which and why):
  update          the G-controller `update` alone, vmapped over a batch, in one `lax.scan`
                  over a scripted error signal (shared by every trajectory, scaled per
                  trajectory so no two are alike);
  fwmav_averaged, fwmav_resolved, hexacopter_loops
                  the closed loop `loop.build_simulate` on the paper's references and gust
                  (configs/paper_PLANT.toml when present), tiled to the batch size;
  reference       the list-based NumPy `RefController` (gcjax/numpy_reference.py) on the
                  same scripted signal (update) or in the same closed loop, stepped by a plain
                  Python loop whose environment is ONE jitted single-trajectory step (reference
                  signal, sensor noise, actuator, wind, RK4 plant step): that is exactly what
                  the baseline includes, dispatch and host transfers too;
  grad            jax.grad of the batch-mean closed-loop RMSE w.r.t. `alpha_init` through
                  `build_simulate(checkpoint=True)`, as a multiple of the same forward run;
  numba           the Numba port of the reference (sweeps/numba_peer.py, the `bench` extra),
                  float64: one trajectory (as the reference row) and the `update` batch
                  (same signal, scales and steps as the JAX row) with `prange` at 1 and 2
                  threads; skipped where numba is not installed.

Throughput is trajectory-steps per second (batch x steps / median wall time). FLOPs are
XLA's cost analysis of the compiled program, which counts a loop body once: one step
(plus the one-off init). Peak memory is XLA's buffer assignment for the program.
"""
import copy
import math
import os
import statistics
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import gcjax
from gcjax import loop
from gcjax._types import Obs
from plants_jax import integrate
from plants_jax import wind as wind_model

GROUPS = ("update", "fwmav_averaged", "fwmav_resolved", "hexacopter_loops", "reference", "grad",
          "numba")
NUMBA_THREADS = (1, 2)
NUMBA_SERIAL_COPIES = 64    # the single-trajectory row runs this many copies back to back
DT_UPDATE = 0.02            # s, the paper's control step for the scripted-signal workloads
REF_RUN = "sq01_a4"         # fwmav scenario the NumPy closed loop flies (no gust)


class Workload(NamedTuple):
    group: str
    batch: int = 1
    capacity: int = 16
    g_mode: str = "global"
    steps: int = 0          # control steps; 0 = chosen from the batch size


# --------------------------------------------------------------------- the matrix
def matrix(quick=False, batches=None):
    """The workloads: batch sweep at capacity 16 / global, capacity x G mode at 1,024,
    and the references at every (capacity, G mode) that a JAX workload uses."""
    W = Workload
    if quick:
        bs = batches or (1, 256)
        rows = [W("update", b) for b in bs] + [W("update", bs[-1], g_mode="local")]
        rows += [W("fwmav_averaged", b) for b in bs] + [W("hexacopter_loops", bs[0])]
        rows += [W("fwmav_resolved", bs[0])]
        rows += [W("reference", 0, 16, "global"), W("reference", 0, 16, "local")]
        rows += [W("grad", 4), W("numba", bs[-1], 16, "global")]
        return rows
    bs = batches or (1, 16, 256, 1024, 4096)
    big = 1024 if 1024 in bs else bs[-1]
    rows = [W("update", b) for b in bs]
    rows += [W("update", big, c, m) for c in (8, 16, 32) for m in ("global", "local")
             if (c, m) != (16, "global")]
    rows += [W("update", bs[0], 16, "local")]
    rows += [W("fwmav_averaged", b) for b in bs]
    rows += [W("fwmav_averaged", big, 16, "local"), W("fwmav_averaged", big, 32, "global")]
    small = tuple(b for b in bs if b in (1, 256, 1024)) or bs[:1]
    rows += [W("fwmav_resolved", b) for b in small]
    rows += [W("hexacopter_loops", b) for b in small]
    rows += [W("reference", 0, c, m) for c in (8, 16, 32) for m in ("global", "local")]
    rows += [W("grad", 16)]
    rows += [W("numba", big, c, m) for c in (8, 16, 32) for m in ("global", "local")]
    return rows


def default_steps(group, batch, quick):
    """Control steps per run: long enough to time, bounded so a big batch stays short."""
    if group == "update":
        lo, hi, budget = (100, 500, 2 ** 16) if quick else (250, 4000, 2 ** 19)
    elif group == "fwmav_resolved":
        lo, hi, budget = (50, 250, 2 ** 14) if quick else (125, 1250, 2 ** 18)
    else:
        lo, hi, budget = (50, 250, 2 ** 14) if quick else (100, 1000, 2 ** 17)
    return int(min(hi, max(lo, budget // max(batch, 1))))


# ------------------------------------------------------------------ measurement
def machine_peak():
    """Float32 peak FLOP/s estimate: cores x SIMD lanes x 2 (FMA) x clock, from /proc/cpuinfo.

    Assumes one FMA pipe per core at the widest vector width the flags advertise; a core
    with two 512-bit FMA pipes has twice this.
    """
    flags, mhz = set(), []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            if key.strip() == "flags" and not flags:
                flags = set(val.split())
            elif key.strip() == "cpu MHz":
                mhz.append(float(val))
    except OSError:
        pass
    lanes = 16 if "avx512f" in flags else 8 if "avx" in flags else 4
    fma = 2 if "fma" in flags else 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    clock = statistics.mean(mhz) * 1e6 if mhz else float("nan")
    return {"cores": cores, "simd_lanes_f32": lanes, "flops_per_lane_cycle": fma,
            "clock_hz": clock, "peak_flops_f32": cores * lanes * fma * clock,
            "peak_flops_f64": cores * lanes * fma * clock / 2}


def _cost(compiled):
    """(flops, bytes accessed) of a compiled program; NaN where XLA gives none."""
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return float(ca.get("flops", math.nan)), float(ca.get("bytes accessed", math.nan))
    except Exception:  # noqa: BLE001 - cost analysis is optional on some backends
        return math.nan, math.nan


def _memory(compiled):
    """Peak bytes of the program's buffers (arguments + outputs + temporaries - aliases)."""
    try:
        m = compiled.memory_analysis()
        peak = getattr(m, "peak_memory_in_bytes", 0) or 0
        total = (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                 - m.alias_size_in_bytes)
        return int(max(peak, total))
    except Exception:  # noqa: BLE001
        return None


def _load():
    return round(os.getloadavg()[0], 2)


def shard_batch(args, batched):
    """Place the `batched` args (leading batch axis) split over every device, the rest
    replicated: `jax.jit` then runs one SPMD program, each device on its own slice.
    A batch the devices do not divide stays on the default device."""
    devices = jax.devices()
    size = jax.tree_util.tree_leaves([a for a, b in zip(args, batched) if b])[0].shape[0]
    if len(devices) == 1 or size % len(devices):
        return args
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(devices), ("batch",))
    split, rep = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    return tuple(jax.device_put(a, split if b else rep) for a, b in zip(args, batched))


def measure(fn, args, repeats):
    """Compile `jax.jit(fn)` for `args`, run it once, then `repeats` timed runs.

    Returns (result, dict of compile_s, compile_cpu_s, run_s (median), runs_s, flops,
    bytes, peak_bytes).
    """
    w0, c0 = time.perf_counter(), time.process_time()
    compiled = jax.jit(fn).lower(*args).compile()
    w1, c1 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(compiled(*args))
    run_s, runs, cpu_s = _median_time(lambda: jax.block_until_ready(compiled(*args)), repeats)
    flops, nbytes = _cost(compiled)
    return out, dict(compile_s=w1 - w0, compile_cpu_s=c1 - c0, run_s=run_s, runs_s=runs,
                     run_cpu_s=cpu_s, flops=flops, bytes=nbytes, peak_bytes=_memory(compiled))


def _median_time(fn, repeats):
    """(median wall s, every wall s, median process CPU s) of `repeats` calls of `fn`.

    The CPU time counts every thread of the process (XLA may use a second core)."""
    runs, cpu = [], []
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        runs.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(runs), runs, statistics.median(cpu)


# ------------------------------------------------------------------ the setups
def scripted_signal(steps, dt=DT_UPDATE):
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
LOOP_GROUPS = {"fwmav_averaged": ("paper_fwmav_pid_seeded.toml", {}),
               "fwmav_resolved": ("paper_fwmav_pid_seeded.toml",
                                  {"fidelity": "resolved", "dt": 0.0}),
               "hexacopter_loops": ("paper_hexacopter.toml", {})}
#: the config whose g.params the update and gradient groups use
UPDATE_CONFIG = LOOP_GROUPS["fwmav_averaged"][0]


def paper_config(name):
    """The bench's packaged paper config `name`, checked against the paper job's schema."""
    from sweeps import paper
    from sweeps.config import load, packaged

    return load(paper.SCHEMA, packaged(name), [])


def g_params_overrides():
    return dict(paper_config(UPDATE_CONFIG)["g"]["params"])


class Setup(NamedTuple):
    plant: object
    pp: object
    dt: float
    gcfg: dict
    runs: list          # [(run_refs, with_gust)]
    gust: dict


def loop_setup(group):
    """Plant, params, step and the paper's scenario list for a closed-loop group."""
    from sweeps import build, paper

    name, overrides = LOOP_GROUPS[group]
    cfg = paper_config(name)
    exp = {**cfg["experiment"], **overrides}
    plant, pp, dt = build.build_plant(exp, cfg["plant"])
    refs = [paper.parse_run(n, plant.channels) for n in cfg["paper"]["runs"]]
    runs = [(r, bool(g)) for g in cfg["paper"]["gust"] for r in refs]
    return Setup(plant, pp, dt, cfg["g"], runs, cfg["gust"])


def g_for(setup, capacity, g_mode):
    from sweeps import build

    gcfg = copy.deepcopy(setup.gcfg)
    gcfg["spec"].update(capacity=capacity, g_mode=g_mode)
    return build.build_g(gcfg, setup.plant, setup.dt)


def tiled_scenarios(setup, batch):
    """The setup's scenarios repeated to `batch`, each with its own PRNG key."""
    from sweeps import build

    base = build.scenarios(setup.plant, setup.runs, setup.gust)
    idx = np.arange(batch) % len(setup.runs)
    sc = jax.tree_util.tree_map(lambda x: x[idx], base)
    return sc._replace(key=jax.random.split(jax.random.PRNGKey(0), batch))


def _tree_batch(tree, batch):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), tree)


# ------------------------------------------------------------------ workloads
def bench_update(w, steps, repeats):
    """The controller update alone: vmap over the batch of a scan over the signal."""
    spec = gcjax.GSpec(capacity=w.capacity, g_mode=w.g_mode)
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
        return jnp.sum(st.active, dtype=jnp.int32), acc

    fn = jax.vmap(one, in_axes=(0, 0, None))
    args = shard_batch((_tree_batch(params, w.batch), scale, xs), (True, True, False))
    (rules, _), m = measure(fn, args, repeats)
    m["rules_final_mean"] = float(np.mean(np.asarray(rules)))
    return m


def bench_loop(w, steps, repeats):
    """The closed loop, jit(vmap(simulate)) over the tiled scenarios, params shared."""
    setup = loop_setup(w.group)
    ctrl, cp = g_for(setup, w.capacity, w.g_mode)
    sim = loop.build_simulate(setup.plant, ctrl, horizon_steps=steps, dt=setup.dt)
    sc = tiled_scenarios(setup, w.batch)
    fn = jax.vmap(sim, in_axes=(None, None, 0))
    trace, m = measure(fn, shard_batch((setup.pp, cp, sc), (False, False, True)), repeats)
    m["rules_final_mean"] = float(np.mean(np.asarray(trace.n_rules[:, -1])))
    m["diverged"] = int(np.sum(np.asarray(trace.diverged)))
    return m


def bench_grad(w, steps, repeats):
    """d(mean RMSE)/d(alpha_init) through a checkpointed simulate vs the forward run."""
    setup = loop_setup("fwmav_averaged")
    ctrl, cp = g_for(setup, w.capacity, w.g_mode)
    every = max(1, int(round(math.sqrt(steps))))
    while steps % every:
        every -= 1
    sim = loop.build_simulate(setup.plant, ctrl, horizon_steps=steps, dt=setup.dt,
                              record_every=every, checkpoint=True)
    sc = tiled_scenarios(setup, w.batch)

    def cost(alpha, cp, sc):
        tr = jax.vmap(sim, in_axes=(None, None, 0))(setup.pp, cp._replace(alpha_init=alpha), sc)
        return jnp.mean(loop.rmse(tr))

    args = (cp.alpha_init, cp, sc)
    _, fwd = measure(cost, args, repeats)
    grad, m = measure(jax.grad(cost), args, repeats)
    m.update(forward_run_s=fwd["run_s"], forward_compile_s=fwd["compile_s"],
             forward_peak_bytes=fwd["peak_bytes"], grad_over_forward=m["run_s"] / fwd["run_s"],
             grad_over_forward_cpu=m["run_cpu_s"] / fwd["run_cpu_s"],
             record_every=every, grad_finite=bool(np.all(np.isfinite(np.asarray(grad)))))
    return m


def _reference_module():
    """The list-based NumPy reference controller (gcjax.numpy_reference)."""
    from gcjax import numpy_reference
    return numpy_reference


def _ref_kwargs(spec_kw, params):
    """RefController keywords from a GSpec-like dict and one channel's GParams (the fields
    the reference has: `numpy_reference.DEFAULTS`)."""
    from gcjax.numpy_reference import DEFAULTS

    vals = {k: np.asarray(v, dtype=float) for k, v in params._asdict().items() if k in DEFAULTS}
    return {**spec_kw, **{k: (v if v.ndim else float(v)) for k, v in vals.items()}}


def bench_reference_update(w, steps, repeats, warmup):
    """RefController.step over the scripted signal: `warmup` untimed steps, then `steps`."""
    ref = _reference_module()
    spec = gcjax.GSpec(capacity=w.capacity, g_mode=w.g_mode)
    params = gcjax.make_params(spec, **{**g_params_overrides(), "dt": DT_UPDATE})
    kw = _ref_kwargs(dict(capacity=w.capacity, features=spec.features, g_mode=w.g_mode), params)
    e, edot, sat = scripted_signal(warmup + steps)
    ctrl = ref.RefController(**kw)
    for k in range(warmup):
        ctrl.step(e[k], edot[k], 0.0, 0.0, sat[k])
    rules = []

    def timed():
        c = copy.deepcopy(ctrl)
        for k in range(warmup, warmup + steps):
            c.step(e[k], edot[k], 0.0, 0.0, sat[k])
        rules.append(len(c.rules))

    run_s, runs, cpu_s = _median_time(timed, repeats)
    return dict(run_s=run_s, runs_s=runs, run_cpu_s=cpu_s, rules_final_mean=float(rules[-1]),
                rules_after_warmup=len(ctrl.rules), warmup_steps=warmup)


def _numba_peer():
    """sweeps.numba_peer with numba, or None where numba is not installed."""
    from sweeps import numba_peer
    return numba_peer if numba_peer.numba is not None else None


def bench_numba(w, steps, repeats, warmup, ref_steps, say=print):
    """The Numba peer: (single-trajectory row, [prange rows at NUMBA_THREADS]).

    Single trajectory: the reference's workload (warm-up, then `ref_steps` timed steps
    from the warmed state), NUMBA_SERIAL_COPIES copies run back to back in one call.
    Batch: the JAX `update` row's workload (from init, `steps` steps, B = w.batch)."""
    nbp = _numba_peer()
    spec = gcjax.GSpec(capacity=w.capacity, g_mode=w.g_mode)
    params = gcjax.make_params(spec, **{**g_params_overrides(), "dt": DT_UPDATE})
    kw = _ref_kwargs(dict(capacity=w.capacity, features=spec.features, g_mode=w.g_mode), params)
    import numba

    # compile (or load from numba's cache) every kernel, timed
    w0, c0 = time.perf_counter(), time.process_time()
    tiny = nbp.NumbaController(**kw, batch=2)
    tiny.run(*scripted_signal(2), parallel=False)
    tiny.run(*scripted_signal(2), parallel=True)
    compile_s, compile_cpu_s = time.perf_counter() - w0, time.process_time() - c0

    e, edot, sat = scripted_signal(warmup + ref_steps)
    one = nbp.NumbaController(**kw, batch=1)
    one.run(e[:warmup], edot[:warmup], sat[:warmup])
    rules_warm = one.n_rules()

    def timed(make, fn):
        runs, cpu, out = [], [], None
        for _ in range(max(1, repeats)):
            c = make()                                  # fresh state, untimed
            t0, p0 = time.perf_counter(), time.process_time()
            fn(c)
            runs.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - p0)
            out = c
        return statistics.median(runs), runs, statistics.median(cpu), out

    def copies():
        c = nbp.NumbaController(**kw, batch=NUMBA_SERIAL_COPIES)
        for name in ("C", "P", "N", "W", "G", "GL", "A", "S", "K"):
            getattr(c, name)[:] = getattr(one, name)[0]
        return c

    numba.set_num_threads(1)
    run_s, runs, cpu_s, c = timed(copies, lambda c: c.run(e[warmup:], edot[warmup:],
                                                          sat[warmup:]))
    k = NUMBA_SERIAL_COPIES
    serial = dict(run_s=run_s / k, runs_s=[x / k for x in runs], run_cpu_s=cpu_s / k,
                  rules_final_mean=float(c.K[:, 0].mean()), rules_after_warmup=rules_warm,
                  warmup_steps=warmup, threads=1, copies=k, compile_s=compile_s,
                  compile_cpu_s=compile_cpu_s, numba_version=numba.__version__)

    e, edot, sat = scripted_signal(steps)
    scale = 1.0 + 0.1 * np.arange(w.batch) / max(w.batch, 1)
    batch_rows = []
    for threads in NUMBA_THREADS:
        if threads > numba.config.NUMBA_NUM_THREADS:
            say(f"numba: {threads} threads not available (NUMBA_NUM_THREADS="
                f"{numba.config.NUMBA_NUM_THREADS}), row left out")
            continue
        numba.set_num_threads(threads)
        run_s, runs, cpu_s, c = timed(
            lambda: nbp.NumbaController(**kw, batch=w.batch),
            lambda c: c.run(e, edot, sat, scale, parallel=True))
        batch_rows.append(dict(run_s=run_s, runs_s=runs, run_cpu_s=cpu_s, threads=threads,
                               rules_final_mean=float(c.K[:, 0].mean())))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    return serial, batch_rows


class _Env(NamedTuple):
    plant: object
    wind: object
    key: jax.Array
    k: jax.Array


def make_env(setup, scenario):
    """One jitted single-trajectory step of everything but the controller:
    `env(c, u) -> (c', obs')`, obs = [e, edot, y, r, saturated] per channel."""
    plant, pp, dt = setup.plant, setup.pp, setup.dt
    ref_fn = loop.default_reference()

    def observe(c, sat):
        dtype = jnp.asarray(c.plant.t).dtype
        t = c.k.astype(dtype) * dt
        r, rdot = jax.vmap(ref_fn, in_axes=(None, 0))(t, scenario.ref)[:2]
        y, ydot = plant.outputs(c.plant, pp)
        key, kn = jax.random.split(c.key)
        y_meas = y + scenario.noise_std * jax.random.normal(kn, y.shape, dtype)
        obs = jnp.stack([r - y_meas, rdot - ydot, y_meas, r, sat.astype(dtype)])
        return c._replace(key=key), obs, t

    def init():
        key, k_wind = jax.random.split(scenario.key)
        c = _Env(plant.init_state(pp), wind_model.init(k_wind, scenario.wind), key,
                 jnp.asarray(0, jnp.int32))
        c, obs, _ = observe(c, jnp.zeros((len(plant.channels),), bool))
        return c, obs

    def env(c, u):
        dtype = jnp.asarray(c.plant.t).dtype
        t = c.k.astype(dtype) * dt
        act, sat = plant.actuator(jnp.asarray(u, dtype), pp)
        wstate, wv = wind_model.step(c.wind, t, dt, scenario.wind)
        new = integrate.step(plant, c.plant, act, wv, pp, dt)
        c, obs, _ = observe(_Env(new, wstate, c.key, c.k + 1), sat)
        return c, obs

    return jax.jit(init), jax.jit(env)


def bench_reference_loop(group, w, steps, repeats, warmup):
    """RefController per channel + the jitted environment step, one trajectory."""
    ref = _reference_module()
    setup = loop_setup(group)
    pick = next((i for i, (r, g) in enumerate(setup.runs) if REF_RUN in r.values() and not g), 0)
    sc = jax.tree_util.tree_map(lambda x: x[pick], tiled_scenarios(setup, len(setup.runs)))
    _, cp = g_for(setup, w.capacity, w.g_mode)
    spec_kw = dict(capacity=w.capacity, features=tuple(setup.gcfg["spec"]["features"]),
                   g_mode=w.g_mode)
    n_ch = len(setup.plant.channels)
    ch_params = [jax.tree_util.tree_map(lambda x: x[c], cp) for c in range(n_ch)]
    init, env = make_env(setup, sc)
    dtype = np.dtype(jnp.asarray(0.0).dtype)
    c0, obs0 = init()
    env(c0, np.zeros((n_ch,), dtype))                       # compile
    ctrls = [ref.RefController(**_ref_kwargs(spec_kw, p)) for p in ch_params]

    def run_steps(ctrls, c, obs, n):
        u = np.zeros((n_ch,), dtype)
        for _ in range(n):
            o = np.asarray(obs)
            for j, ctrl in enumerate(ctrls):
                u[j] = ctrl.step(o[0, j], o[1, j], o[2, j], o[3, j], o[4, j] > 0.5)[0]
            c, obs = env(c, u)
        return c, obs

    c_w, obs_w = run_steps(ctrls, c0, obs0, warmup)
    rules = []

    def timed():
        cs = copy.deepcopy(ctrls)
        run_steps(cs, c_w, obs_w, steps)
        rules.append(float(np.mean([len(c.rules) for c in cs])))

    run_s, runs, cpu_s = _median_time(timed, repeats)

    def env_only():
        c, obs = c_w, obs_w
        u = np.zeros((n_ch,), dtype)
        for _ in range(steps):
            np.asarray(obs)
            c, obs = env(c, u)

    env_s, _, _ = _median_time(env_only, repeats)
    return dict(run_s=run_s, runs_s=runs, run_cpu_s=cpu_s, rules_final_mean=rules[-1],
                warmup_steps=warmup,
                env_only_steps_per_s=steps / env_s, scenario=setup.runs[pick][0])


# ------------------------------------------------------------------ the run
def _row(w, steps, m, peak):
    dtype = "float64" if w.group in ("reference", "numba") else str(jnp.asarray(0.0).dtype)
    batch = max(w.batch, 1)
    tps = batch * steps / m["run_s"]
    row = dict(group=w.group, batch=w.batch, capacity=w.capacity, g_mode=w.g_mode,
               devices=(jax.device_count() if w.group in ("update", *LOOP_GROUPS)
                        and w.batch % jax.device_count() == 0 else 1),
               steps=steps, dtype=dtype, traj_steps_per_s=tps,
               cpu_traj_steps_per_s=batch * steps / m["run_cpu_s"],
               best_traj_steps_per_s=batch * steps / min(m["runs_s"]),
               us_per_traj_step=1e6 / tps, load_1m=_load(), **m)
    flops = m.get("flops")
    if flops is not None and np.isfinite(flops):
        per = flops * row["devices"] / batch        # XLA costs one device's share
        pk = peak["peak_flops_f64" if dtype == "float64" else "peak_flops_f32"]
        row.update(flops_per_traj_step=per, achieved_flops=per * tps,
                   fraction_of_peak=per * tps / pk)
    if m.get("bytes") is not None and np.isfinite(m.get("bytes", math.nan)):
        row["bytes_per_traj_step"] = m["bytes"] * row["devices"] / batch
    return row


def run_matrix(workloads, quick, repeats, steps_override=None, say=print):
    peak = machine_peak()
    rows = []
    for w in workloads:
        t0 = time.perf_counter()
        load0 = _load()
        if w.group == "numba":
            if _numba_peer() is None:
                say("numba: not installed (pip install -e '.[bench]'), Numba rows left out")
                continue
            steps = steps_override or w.steps or default_steps("update", w.batch, quick)
            ref_steps = steps_override or (300 if quick else 1000)
            serial, batch_rows = bench_numba(w, steps, repeats, 100 if quick else 500,
                                             ref_steps, say)
            rows.append({**_row(w._replace(batch=0), ref_steps, serial, peak),
                         "workload": "update", "threads": 1, "parallel": False})
            for m in batch_rows:
                rows[-1]["load_1m_before"] = load0
                say(_line(rows[-1]))
                rows.append({**_row(w, steps, m, peak), "workload": "update", "parallel": True})
        elif w.group == "reference":
            steps = steps_override or (300 if quick else 1000)
            m = bench_reference_update(w, steps, repeats, warmup=100 if quick else 500)
            rows.append({**_row(w, steps, m, peak), "workload": "update"})
            if (w.capacity, w.g_mode) == (16, "global"):
                loops = ["fwmav_averaged"] if quick else list(LOOP_GROUPS)
                for g in loops:
                    st = steps_override or (100 if quick else 300)
                    m = bench_reference_loop(g, w, st, repeats, warmup=50 if quick else 200)
                    rows.append({**_row(w, st, m, peak), "workload": g})
        else:
            steps = steps_override or w.steps or default_steps(w.group, w.batch, quick)
            fn = {"update": bench_update, "grad": bench_grad}.get(w.group, bench_loop)
            if w.group == "grad":
                steps = steps_override or (100 if quick else 400)
            rows.append(_row(w, steps, fn(w, steps, repeats), peak))
        rows[-1]["load_1m_before"] = load0
        say(_line(rows[-1]) + f"  [{time.perf_counter() - t0:.1f} s]")
    _ratios(rows)
    return rows, peak


def _ratios(rows):
    """ours / reference in trajectory-steps per second, at matching workload, capacity, mode;
    ours / the Numba peer at the same batch, capacity and mode (wall and per CPU-s)."""
    ref = {(r["workload"], r["capacity"], r["g_mode"]): r["traj_steps_per_s"]
           for r in rows if r["group"] == "reference"}
    for r in rows:
        if r["group"] == "reference":
            continue
        group = r.get("workload") if r["group"] == "numba" else r["group"]
        key = (group if r["group"] != "grad" else None, r["capacity"], r["g_mode"])
        if key in ref:
            r["vs_reference"] = r["traj_steps_per_s"] / ref[key]
    peer = {(r["batch"], r["capacity"], r["g_mode"], r["threads"]): r
            for r in rows if r["group"] == "numba" and r.get("parallel")}
    for r in rows:
        for t in NUMBA_THREADS:
            p = peer.get((r["batch"], r["capacity"], r["g_mode"], t))
            if r["group"] == "update" and p is not None:
                r[f"vs_numba_{t}t"] = r["traj_steps_per_s"] / p["traj_steps_per_s"]
                r[f"vs_numba_{t}t_cpu"] = r["cpu_traj_steps_per_s"] / p["cpu_traj_steps_per_s"]
    one = {(r["group"], r["capacity"], r["g_mode"]): r["traj_steps_per_s"]
           for r in rows if r["batch"] == 1 and r["group"] not in ("reference", "numba")}
    for r in rows:
        key = (r["group"], r["capacity"], r["g_mode"])
        if key in one and r["group"] not in ("reference", "numba"):
            r["vs_batch1"] = r["traj_steps_per_s"] / one[key]


def _fmt(x, spec):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def _name(r):
    if r["group"] == "reference":
        return f"NumPy ref: {r['workload']}"
    if r["group"] == "numba":
        how = f"prange {r['threads']} thr" if r.get("parallel") else "1 trajectory"
        return f"Numba: {r['workload']}, {how}"
    if r["group"] == "grad":
        return f"grad (x{r['grad_over_forward']:.2f} forward)"
    return r["group"]


def _line(r):
    name = _name(r)
    return (f"{name:26s} B={r['batch']:<5d} R={r['capacity']:<3d} {r['g_mode']:6s} "
            f"T={r['steps']:<5d} {_fmt(r['traj_steps_per_s'], ',.0f'):>12s} steps/s  "
            f"compile {_fmt(r.get('compile_s'), '.2f')} s  load {r['load_1m']}")


HEADER = ("| workload | B | R | G | T | traj-steps/s | per CPU-s | µs/traj-step | vs NumPy ref "
          "| vs Numba 2 thr (per CPU-s) | vs Numba 1 thr (per CPU-s) | vs B=1 "
          "| compile s (cpu s) | peak MiB | GFLOP/s | % peak | load |")


def markdown(rows):
    out = [HEADER, "|" + "---|" * (HEADER.count("|") - 1)]
    for r in rows:
        name = _name(r)
        vs_nb = [f"{_fmt(r.get(f'vs_numba_{t}t'), '.2f')} "
                 f"({_fmt(r.get(f'vs_numba_{t}t_cpu'), '.2f')})"
                 if f"vs_numba_{t}t" in r else "-" for t in (2, 1)]
        comp = (f"{r['compile_s']:.2f} ({r['compile_cpu_s']:.2f})" if "compile_s" in r else "-")
        mib = _fmt(r["peak_bytes"] / 2 ** 20, ".1f") if r.get("peak_bytes") else "-"
        out.append(
            f"| {name} | {r['batch'] or 1} | {r['capacity']} | {r['g_mode']} | {r['steps']} | "
            f"{_fmt(r['traj_steps_per_s'], ',.0f')} | {_fmt(r['cpu_traj_steps_per_s'], ',.0f')} | "
            f"{_fmt(r['us_per_traj_step'], '.2f')} | "
            f"{_fmt(r.get('vs_reference'), '.1f')} | {vs_nb[0]} | {vs_nb[1]} | "
            f"{_fmt(r.get('vs_batch1'), '.2f')} | {comp} | "
            f"{mib} | {_fmt(r.get('achieved_flops', math.nan) / 1e9, '.2f')} | "
            f"{_fmt(100 * r.get('fraction_of_peak', math.nan), '.2f')} | {r['load_1m']} |")
    return "\n".join(out)


def add_arguments(p):
    p.add_argument("--json", default=None, metavar="FILE", help="write the results as JSON")
    p.add_argument("--quick", action="store_true", help="a small subset (smoke run)")
    p.add_argument("--repeats", type=int, default=None, help="timed runs per workload "
                   "(median reported; default 5, 3 with --quick)")
    p.add_argument("--only", default="", help=f"comma list of groups: {', '.join(GROUPS)}")
    p.add_argument("--batches", default="", help="comma list of batch sizes (overrides)")
    p.add_argument("--steps", type=int, default=None, help="control steps of every run")
    p.add_argument("--devices", type=int, default=None, help="split every batch over N host CPU "
                   "devices (XLA_FLAGS=--xla_force_host_platform_device_count=N before JAX "
                   "starts; default: the devices JAX has)")
    p.add_argument("--quiet", action="store_true")


def _int_list(field, text):
    from plants_jax.validate import fail

    try:
        vals = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        fail(field, text, "a comma list of positive integers")
    if any(v < 1 for v in vals):
        fail(field, text, "a comma list of positive integers")
    return vals


def _use_devices(n):
    """Ask XLA for `n` host devices; only possible before the CPU backend starts."""
    from plants_jax.validate import fail

    if n is None:
        return
    if n < 1:
        fail("--devices", n, ">= 1")
    if n > 1:
        flag = f"--xla_force_host_platform_device_count={n}"
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
    if jax.device_count() != n:
        fail("--devices", n, f"the device count JAX started with ({jax.device_count()}); "
             f"set XLA_FLAGS={flag if n > 1 else ''} before JAX starts")


def run(args):
    from plants_jax.validate import fail
    from sweeps import execution

    only = tuple(g.strip() for g in args.only.split(",") if g.strip())
    for g in only:
        if g not in GROUPS:
            fail("--only", args.only, f"a comma list of {', '.join(GROUPS)}")
    batches = _int_list("--batches", args.batches) or None
    if args.steps is not None and args.steps < 2:
        fail("--steps", args.steps, ">= 2")
    if args.repeats is not None and args.repeats < 1:
        fail("--repeats", args.repeats, ">= 1")
    repeats = args.repeats or (3 if args.quick else 5)
    _use_devices(args.devices)
    work = [w for w in matrix(args.quick, batches) if not only or w.group in only]
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    say(f"bench: {len(work)} workloads, {repeats} timed runs each (median), "
        f"dtype {jnp.asarray(0.0).dtype}, load {os.getloadavg()}")
    rows, peak = run_matrix(work, args.quick, repeats, args.steps, say)
    table = markdown(rows)
    say(table)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        execution.atomic_write_json(path, {
            "command": "bench", "started_utc": started, "quick": bool(args.quick),
            "repeats": repeats, "wall_s": round(time.perf_counter() - t0, 3),
            "machine_peak": peak, "load_avg_end": os.getloadavg(), "rows": rows,
            "table_md": table, **execution.run_info()})
        say(f"wrote {path}")
    return 0


__all__ = ["add_arguments", "run", "matrix", "machine_peak", "measure", "scripted_signal",
           "make_env", "Workload"]
