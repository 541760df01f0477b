"""The bench's measurements: wall and CPU time of repeated runs, XLA's compile time,
FLOP count and buffer memory of a program, the batch split over devices, and the
machine's peak FLOP/s that the FLOP share is taken against."""

import math
import os
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np


def machine_peak() -> dict[str, int | float]:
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
    return {
        "cores": cores,
        "simd_lanes_f32": lanes,
        "flops_per_lane_cycle": fma,
        "clock_hz": clock,
        "peak_flops_f32": cores * lanes * fma * clock,
        "peak_flops_f64": cores * lanes * fma * clock / 2,
    }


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
        total = (
            m.argument_size_in_bytes
            + m.output_size_in_bytes
            + m.temp_size_in_bytes
            - m.alias_size_in_bytes
        )
        return int(max(peak, total))
    except Exception:  # noqa: BLE001
        return None


def shard_batch(args: tuple[Any, ...], batched: Sequence[bool]) -> tuple[Any, ...]:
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


def compile_timed(fn: Callable[..., Any], args: Sequence[Any]) -> tuple[Any, dict[str, Any]]:
    """`jax.jit(fn)` compiled for `args`: (compiled, dict of compile_s, compile_cpu_s,
    flops, bytes, peak_bytes)."""
    w0, c0 = time.perf_counter(), time.process_time()
    compiled = jax.jit(fn).lower(*args).compile()
    w1, c1 = time.perf_counter(), time.process_time()
    flops, nbytes = _cost(compiled)
    return compiled, dict(
        compile_s=w1 - w0,
        compile_cpu_s=c1 - c0,
        flops=flops,
        bytes=nbytes,
        peak_bytes=_memory(compiled),
    )


def measure(
    fn: Callable[..., Any], args: Sequence[Any], repeats: int
) -> tuple[Any, dict[str, Any]]:
    """Compile `jax.jit(fn)` for `args`, run it once, then `repeats` timed runs.

    Returns (result, dict of compile_s, compile_cpu_s, run_s (median), runs_s, flops,
    bytes, peak_bytes).
    """
    compiled, m = compile_timed(fn, args)
    out = jax.block_until_ready(compiled(*args))
    run_s, runs, cpu_s = median_time(lambda: jax.block_until_ready(compiled(*args)), repeats)
    return out, dict(m, run_s=run_s, runs_s=runs, run_cpu_s=cpu_s)


def median_time(fn: Callable[[], Any], repeats: int) -> tuple[float, list[float], float]:
    """(median wall s, every wall s, median process CPU s) of `repeats` calls of `fn`.

    The CPU time counts every thread of the process (XLA may use a second core)."""
    runs, cpu = [], []
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        runs.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(runs), runs, statistics.median(cpu)


__all__ = ["machine_peak", "shard_batch", "compile_timed", "measure", "median_time"]
