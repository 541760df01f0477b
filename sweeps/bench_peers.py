"""The bench's peers, timed on the workloads of sweeps/bench_workloads.py: the list-based
NumPy `RefController` (gcjax/numpy_reference.py) on the scripted signal and in a closed
loop whose environment is one jitted single-trajectory step (`make_env`), and the Numba
port (sweeps/numba_peer.py, the `bench` extra), one trajectory and a `prange` batch."""

import copy
import statistics
import time
from types import ModuleType
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

import gcjax
from gcjax import loop
from plants_jax import integrate
from plants_jax import wind as wind_model
from sweeps.bench_timing import median_time
from sweeps.bench_workloads import (
    DT_UPDATE,
    Setup,
    Workload,
    g_for,
    g_params_overrides,
    loop_setup,
    scripted_signal,
    tiled_scenarios,
)

NUMBA_THREADS = (1, 2)
NUMBA_SERIAL_COPIES = 64  # the single-trajectory row runs this many copies back to back
REF_RUN = "sq01_a4"  # fwmav scenario the NumPy closed loop flies (no gust)


# ------------------------------------------------------------- the NumPy reference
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


def bench_reference_update(w: Workload, steps: int, repeats: int, warmup: int) -> dict[str, Any]:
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

    run_s, runs, cpu_s = median_time(timed, repeats)
    return dict(
        run_s=run_s,
        runs_s=runs,
        run_cpu_s=cpu_s,
        rules_final_mean=float(rules[-1]),
        rules_after_warmup=len(ctrl.rules),
        warmup_steps=warmup,
    )


# ------------------------------------------------------------------ the Numba peer
def numba_module() -> ModuleType | None:
    """sweeps.numba_peer where numba is installed, else None."""
    from sweeps import numba_peer

    return numba_peer if numba_peer.numba is not None else None


def _fresh_time(make, fn, repeats):
    """(median wall s, every wall s, median CPU s, last state) of `repeats` runs of `fn`,
    each on a fresh state from `make()` built untimed."""
    runs, cpu, out = [], [], None
    for _ in range(max(1, repeats)):
        c = make()  # fresh state, untimed
        t0, p0 = time.perf_counter(), time.process_time()
        fn(c)
        runs.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - p0)
        out = c
    return statistics.median(runs), runs, statistics.median(cpu), out


def _numba_compile(nbp, kw):
    """Compile (or load from numba's cache) every kernel: (wall s, CPU s)."""
    w0, c0 = time.perf_counter(), time.process_time()
    tiny = nbp.NumbaController(**kw, batch=2)
    tiny.run(*scripted_signal(2), parallel=False)
    tiny.run(*scripted_signal(2), parallel=True)
    return time.perf_counter() - w0, time.process_time() - c0


def _numba_serial(nbp, kw, repeats, warmup, ref_steps):
    """The reference's workload on one thread: warm-up, then `ref_steps` timed steps from
    the warmed state, NUMBA_SERIAL_COPIES copies back to back in one call, per copy."""
    import numba

    e, edot, sat = scripted_signal(warmup + ref_steps)
    one = nbp.NumbaController(**kw, batch=1)
    one.run(e[:warmup], edot[:warmup], sat[:warmup])
    rules_warm = one.n_rules()

    def copies():
        c = nbp.NumbaController(**kw, batch=NUMBA_SERIAL_COPIES)
        for name in ("C", "P", "N", "W", "G", "GL", "A", "S", "K"):
            getattr(c, name)[:] = getattr(one, name)[0]
        return c

    numba.set_num_threads(1)
    run_s, runs, cpu_s, c = _fresh_time(
        copies, lambda c: c.run(e[warmup:], edot[warmup:], sat[warmup:]), repeats
    )
    k = NUMBA_SERIAL_COPIES
    return dict(
        run_s=run_s / k,
        runs_s=[x / k for x in runs],
        run_cpu_s=cpu_s / k,
        rules_final_mean=float(c.K[:, 0].mean()),
        rules_after_warmup=rules_warm,
        warmup_steps=warmup,
        threads=1,
        copies=k,
    )


def _numba_batch(nbp, kw, w, steps, repeats, say):
    """The JAX `update` row's workload (from init, `steps` steps, B = w.batch) with
    `prange` at each of NUMBA_THREADS that numba has: one measurement dict each."""
    import numba

    e, edot, sat = scripted_signal(steps)
    scale = 1.0 + 0.1 * np.arange(w.batch) / max(w.batch, 1)
    batch_rows = []
    for threads in NUMBA_THREADS:
        if threads > numba.config.NUMBA_NUM_THREADS:
            say(
                f"numba: {threads} threads not available (NUMBA_NUM_THREADS="
                f"{numba.config.NUMBA_NUM_THREADS}), row left out"
            )
            continue
        numba.set_num_threads(threads)
        run_s, runs, cpu_s, c = _fresh_time(
            lambda: nbp.NumbaController(**kw, batch=w.batch),
            lambda c: c.run(e, edot, sat, scale, parallel=True),
            repeats,
        )
        batch_rows.append(
            dict(
                run_s=run_s,
                runs_s=runs,
                run_cpu_s=cpu_s,
                threads=threads,
                rules_final_mean=float(c.K[:, 0].mean()),
            )
        )
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    return batch_rows


def bench_numba(
    w: Workload,
    steps: int,
    repeats: int,
    warmup: int,
    ref_steps: int,
    say: Callable[..., Any] = print,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The Numba peer: (single-trajectory row, [prange rows at NUMBA_THREADS]), both
    timed after the kernels are compiled; the compile time goes on the single row."""
    nbp = numba_module()
    spec = gcjax.GSpec(capacity=w.capacity, g_mode=w.g_mode)
    params = gcjax.make_params(spec, **{**g_params_overrides(), "dt": DT_UPDATE})
    kw = _ref_kwargs(dict(capacity=w.capacity, features=spec.features, g_mode=w.g_mode), params)
    import numba

    compile_s, compile_cpu_s = _numba_compile(nbp, kw)
    serial = {
        **_numba_serial(nbp, kw, repeats, warmup, ref_steps),
        "compile_s": compile_s,
        "compile_cpu_s": compile_cpu_s,
        "numba_version": numba.__version__,
    }
    return serial, _numba_batch(nbp, kw, w, steps, repeats, say)


# ------------------------------------------------------- the NumPy closed loop
class _Env(NamedTuple):
    """The environment's carry: plant and wind state, the noise key, the step index."""

    plant: object
    wind: object
    key: jax.Array
    k: jax.Array


def make_env(
    setup: Setup, scenario: loop.Scenario
) -> tuple[Callable[[], tuple[Any, jax.Array]], Callable[[Any, ArrayLike], tuple[Any, jax.Array]]]:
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
        c = _Env(
            plant.init_state(pp),
            wind_model.init(k_wind, scenario.wind),
            key,
            jnp.asarray(0, jnp.int32),
        )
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


def bench_reference_loop(
    group: str, w: Workload, steps: int, repeats: int, warmup: int
) -> dict[str, Any]:
    """RefController per channel + the jitted environment step, one trajectory."""
    ref = _reference_module()
    setup = loop_setup(group)
    pick = next((i for i, (r, g) in enumerate(setup.runs) if REF_RUN in r.values() and not g), 0)
    sc = jax.tree_util.tree_map(lambda x: x[pick], tiled_scenarios(setup, len(setup.runs)))
    _, cp = g_for(setup, w.capacity, w.g_mode)
    spec_kw = dict(
        capacity=w.capacity, features=tuple(setup.gcfg["spec"]["features"]), g_mode=w.g_mode
    )
    n_ch = len(setup.plant.channels)
    ch_params = [jax.tree_util.tree_map(lambda x: x[c], cp) for c in range(n_ch)]
    init, env = make_env(setup, sc)
    dtype = np.dtype(jnp.asarray(0.0).dtype)
    c0, obs0 = init()
    env(c0, np.zeros((n_ch,), dtype))  # compile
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

    run_s, runs, cpu_s = median_time(timed, repeats)

    def env_only():
        c, obs = c_w, obs_w
        u = np.zeros((n_ch,), dtype)
        for _ in range(steps):
            np.asarray(obs)
            c, obs = env(c, u)

    env_s, _, _ = median_time(env_only, repeats)
    return dict(
        run_s=run_s,
        runs_s=runs,
        run_cpu_s=cpu_s,
        rules_final_mean=rules[-1],
        warmup_steps=warmup,
        env_only_steps_per_s=steps / env_s,
        scenario=setup.runs[pick][0],
    )


__all__ = [
    "NUMBA_THREADS",
    "bench_reference_update",
    "numba_module",
    "bench_numba",
    "make_env",
    "bench_reference_loop",
]
