"""Devices and compiles of a study: `jax.distributed` set-up, the batch mesh of every
visible device, global arrays from host rows, padding a batch to whole chunks, trace
counts and one-compile checks."""

import argparse
import os
import time
from collections.abc import Sequence
from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import Mesh, Sharding
from jax.stages import Compiled
from jax.typing import ArrayLike

from sweeps.config import ConfigError


# --------------------------------------------------------------------------- devices


def add_distributed_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("multi-host (docs/scaling.md)")
    g.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize before anything runs",
    )
    g.add_argument(
        "--coordinator",
        default=None,
        help="coordinator host:port (default: $JAX_COORDINATOR_ADDRESS, or auto-detect)",
    )
    g.add_argument(
        "--num-processes",
        type=int,
        default=None,
        help="number of processes (default: $JAX_NUM_PROCESSES, or auto-detect)",
    )
    g.add_argument(
        "--process-id",
        type=int,
        default=None,
        help="this process's id (default: $JAX_PROCESS_ID, or auto-detect)",
    )


def _env_int(name):
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return None
    try:
        return int(raw)
    except ValueError:
        raise ConfigError(f"environment {name} = {raw!r}: must be an integer") from None


def initialize_distributed(args: argparse.Namespace) -> None:
    """`jax.distributed.initialize` from flags, then the usual environment variables; what is
    still unset is left to JAX's cluster auto-detection (SLURM, Open MPI, ...)."""
    if not getattr(args, "distributed", False):
        return
    kw = {}
    coord = args.coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    nproc = args.num_processes if args.num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    pid = args.process_id if args.process_id is not None else _env_int("JAX_PROCESS_ID")
    if coord:
        kw["coordinator_address"] = coord
    if nproc is not None:
        kw["num_processes"] = nproc
    if pid is not None:
        kw["process_id"] = pid
    jax.distributed.initialize(**kw)


def is_writer() -> bool:
    """Only process 0 writes files (every process computes)."""
    return jax.process_index() == 0


def batch_mesh() -> Mesh:
    """A 1-D mesh with axis "batch" over every device of every process."""
    return Mesh(np.asarray(jax.devices()), ("batch",))


def to_global(x: ArrayLike, sharding: Sharding) -> jax.Array:
    """A host array (the same on every process) as a global array with `sharding`."""
    x = np.asarray(x)
    if jax.process_count() == 1:
        return jax.device_put(x, sharding)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def to_host(tree: Any) -> Any:
    """Fetch a (possibly multi-process) result to host numpy on every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree_util.tree_map(
            np.asarray, multihost_utils.process_allgather(tree, tiled=True)
        )
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


# --------------------------------------------------------------------------- tracing


class TraceCounter:
    """Counts how often a function is traced (each trace is one compile of a jitted fn)."""

    def __init__(self):
        self.count = 0

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        def traced(*args):
            self.count += 1
            return fn(*args)

        return traced

    def check(self, name: str, limit: int = 1) -> None:
        if self.count > limit:
            raise RuntimeError(f"{name} was traced {self.count} times (at most {limit} allowed)")


def compile_once(
    fn: Callable[..., Any],
    example_args: Sequence[Any],
    in_shardings: Sharding | tuple[Sharding, ...] | None,
    out_shardings: Sharding | tuple[Sharding, ...] | None,
    name: str = "fn",
) -> tuple[Compiled, TraceCounter, float]:
    """Trace and compile `fn` ahead of time for `example_args` (arrays or ShapeDtypeStructs).

    Returns (compiled, counter, seconds). The compiled object never retraces; the
    counter proves it (its count is 1 after this call).
    """
    counter = TraceCounter()
    jitted = jax.jit(counter.wrap(fn), in_shardings=in_shardings, out_shardings=out_shardings)
    t0 = time.perf_counter()
    compiled = jitted.lower(*example_args).compile()
    seconds = time.perf_counter() - t0
    counter.check(name)
    return compiled, counter, seconds


def memory_bytes(compiled: Compiled) -> dict:
    """XLA's memory analysis of a compiled function, bytes (per device): arguments,
    outputs, temporaries; empty where the backend does not report it."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return {}
    if m is None:
        return {}
    return {
        "argument": int(m.argument_size_in_bytes),
        "output": int(m.output_size_in_bytes),
        "temp": int(m.temp_size_in_bytes),
    }


def abstract(tree: Any, sharding: Sharding) -> Any:
    """ShapeDtypeStructs of `tree`'s leaves with `sharding`."""
    return jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype, sharding=sharding), tree
    )


# --------------------------------------------------------------------------- chunks


def rows(tree: Any, start: int, stop: int) -> Any:
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[start:stop], tree)


def pad_rows(tree: Any, n: int) -> Any:
    """Pad the leading axis to `n` rows by repeating the last row (valid values, dropped later)."""

    def pad(x):
        x = np.asarray(x)
        extra = n - x.shape[0]
        if extra <= 0:
            return x
        return np.concatenate([x, np.repeat(x[-1:], extra, axis=0)], axis=0)

    return jax.tree_util.tree_map(pad, tree)


def n_rows_of(tree: Any) -> int:
    sizes = {np.shape(x)[0] for x in jax.tree_util.tree_leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"batch leaves have different leading sizes {sorted(sizes)}")
    return sizes.pop()
