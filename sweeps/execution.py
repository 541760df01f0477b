"""Execution machinery of the batch studies: chunks, atomic files, resume, progress, sharding.

A study is one flat batch of independent runs (rows). `run_chunks` cuts it into
chunks of a fixed number of rows, runs each through ONE compiled function (the
last chunk is padded, the padding dropped), writes each chunk's results atomically
(temporary file, then `os.replace`) and records it in an index, so a study killed at
any moment resumes where it stopped: a chunk is either in the index with its file
complete, or it is computed again (deterministically, so nothing differs and
nothing is counted twice).

Long horizons are split in time as well (`TimeSplit`, `run_chunks(time_segments=S)`):
each chunk of rows runs S segments of its horizon, and after each one the loop's
carry and the segment's records go to a file and the index, so a kill inside a
chunk loses at most one segment (docs/scaling.md).

The rows of a chunk are placed on a `jax.sharding.Mesh` of every visible device
(`NamedSharding(mesh, P("batch"))`); shared inputs are replicated. Across hosts,
`jax.distributed.initialize` makes the same program run on every process: each host
builds the same inputs from the same config, the global arrays are assembled from
them, and process 0 writes the files (docs/scaling.md).
"""

import math
import time
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from sweeps.chunk_loop import chunk_loop
from sweeps.config import ConfigError

# the pieces a study's execution is made of, importable from here as one namespace
from sweeps.devices import (
    abstract,
    add_distributed_arguments,
    batch_mesh,
    compile_once,
    initialize_distributed,
    is_writer,
    memory_bytes,
    n_rows_of,
    pad_rows,
    rows,
    to_global,
    to_host,
    TraceCounter,
)
from sweeps.files import (
    atomic_savez,
    atomic_write,
    atomic_write_json,
    atomic_write_text,
    fingerprint,
    load_npz,
    note,
    read_json,
    read_json_checked,
    remove_temp_files,
    run_info,
    sha256_file,
    summary,
)
from sweeps.folders import (
    CHUNK_DIR,
    INDEX,
    acquire_lock,
    check_out_dir,
    check_unlocked,
    claim_out_dir,
    progress,
    release_locks,
    stop_on_exists,
)


# --------------------------------------------------------------------------- chunks


class TimeSplit(NamedTuple):
    """A chunk function cut at the closed loop's carry, so a chunk can run its horizon in
    segments. Chunk-level functions (every leaf with the chunk's rows leading):

    start(batch, shared) -> carry
    advance(carry, batch, shared, n_blocks) -> (carry, records [rows, n_blocks, ...])
      (n_blocks static: recorded blocks of the loop run by this call)
    finish(carry, records, batch, shared) -> dict of results (records of the whole horizon)
    n_blocks: recorded blocks of the whole horizon.
    """

    start: Callable
    advance: Callable
    finish: Callable
    n_blocks: int


def whole_run(fn: Callable[[Any, Any], dict[str, Any]]) -> TimeSplit:
    """A chunk function `fn(batch, shared) -> dict` as a `TimeSplit` of one block that
    carries and records nothing and computes `fn` at the finish: the one chunk loop runs
    it like any split (its only time segment is the whole horizon)."""

    def start(batch, shared):
        return ()

    def advance(carry, batch, shared, n_blocks):
        return carry, {}

    def finish(carry, records, batch, shared):
        return fn(batch, shared)

    return TimeSplit(start, advance, finish, 1)


def check_segments(split: TimeSplit, time_segments: int) -> int:
    if (
        isinstance(time_segments, bool)
        or not isinstance(time_segments, int)
        or time_segments < 1
        or split.n_blocks % time_segments
    ):
        raise ConfigError(
            f"time segments = {time_segments!r}: must be a whole divisor of the "
            f"{split.n_blocks} recorded blocks of the horizon"
        )
    return time_segments


def _layout(batch, chunk_size):
    """(rows, devices, rows per device, rows per chunk, chunks) of a batch."""
    n = n_rows_of(batch)
    chunk_size = int(chunk_size)
    if chunk_size < 1:
        raise ConfigError(f"config key execution.chunk_size = {chunk_size}: must be >= 1")
    n_dev = jax.device_count()
    per_device = min(chunk_size, n)
    chunk_rows = per_device * n_dev
    return n, n_dev, per_device, chunk_rows, int(math.ceil(n / chunk_rows))


def run_chunks(
    fn: TimeSplit | Callable[[Any, Any], dict[str, Any]],
    batch: Any,
    *,
    out_dir: str,
    chunk_size: int,
    study_id: str,
    shared: Any = None,
    quiet: bool = False,
    desc: str = "chunks",
    chunk_delay: float = 0.0,
    time_segments: int = 1,
    segment_delay: float = 0.0,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Run `fn(batch_rows, shared) -> dict[str, array]` over `batch` in fixed-size chunks.

    fn: a `TimeSplit` (compiled as its three stages), or a chunk function (run as
      `whole_run(fn)`, one segment). With `time_segments = S > 1` each chunk runs its
      horizon in S segments, every one saved (carry and records) before the next, and a
      resumed chunk continues from its last saved segment. S = 1 runs the same three
      compiled functions: XLA compiles the loop inside one program differently (float32
      results then differ in the last bits), so only this makes a segmented study equal
      to an unsegmented one bit for bit.

    batch: pytree of host arrays with a common leading axis of N rows. shared: a pytree
      passed whole (replicated) to every chunk.
    chunk_size: rows per DEVICE in a chunk (fixed, so one compile); a chunk holds
      `chunk_size x device count` rows, the last one padded (the padding dropped).
      Every device thus runs the same shape with each row at the same position
      whatever the device count, which keeps results identical element for element
      (XLA's vectorised code can round differently at another batch shape).
    out_dir: chunk files and the index go to `out_dir/chunks/`; chunks already in the
      index of a study with the same `study_id` are skipped (resume).
    Returns (results: dict of host arrays with N rows, info: dict of counts and times;
    info["traces_by_fn"] counts the traces of each compiled function).
    """
    t_start = time.perf_counter()
    split = fn if isinstance(fn, TimeSplit) else whole_run(fn)
    segments = check_segments(split, time_segments)
    return chunk_loop(
        split,
        batch,
        _layout(batch, chunk_size),
        out_dir=out_dir,
        study_id=study_id,
        shared=shared,
        quiet=quiet,
        desc=desc,
        segments=segments,
        segment_delay=segment_delay,
        chunk_delay=chunk_delay,
        t_start=t_start,
    )


def run_whole_batch(
    fn: Callable[[Any, Any], Any],
    batch: Any,
    *,
    out_dir: str,
    study_id: str,
    shared: Any = None,
    desc: str = "batch",
) -> tuple[Any, dict[str, Any]]:
    """`fn(batch, shared) -> pytree` over the whole batch as ONE chunk of `run_chunks`, for
    a job that needs every row's whole result at once (traces for plots and fits): the
    result is kept in `out_dir` like any chunk's, so a resumed study reuses it. Returns
    (the result as host arrays, `run_chunks`' info)."""

    def chunk(rows, sh):
        return _by_path(fn(rows, sh))

    res, info = run_chunks(
        chunk,
        batch,
        out_dir=out_dir,
        chunk_size=n_rows_of(batch),
        study_id=study_id,
        shared=shared,
        quiet=True,
        desc=desc,
    )
    shape = jax.eval_shape(fn, batch, shared)
    return jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure(shape), [res[k] for k in _by_path(shape)]
    ), info


def _by_path(tree):
    """{path: leaf} of a pytree in its flattening order (the names in a chunk's file)."""
    return {
        jax.tree_util.keystr(path): leaf
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]
    }


__all__ = [
    "atomic_write",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_savez",
    "read_json",
    "read_json_checked",
    "sha256_file",
    "remove_temp_files",
    "note",
    "progress",
    "check_out_dir",
    "check_unlocked",
    "acquire_lock",
    "claim_out_dir",
    "release_locks",
    "load_npz",
    "fingerprint",
    "add_distributed_arguments",
    "initialize_distributed",
    "is_writer",
    "batch_mesh",
    "to_global",
    "to_host",
    "run_info",
    "TraceCounter",
    "compile_once",
    "memory_bytes",
    "abstract",
    "rows",
    "pad_rows",
    "n_rows_of",
    "TimeSplit",
    "whole_run",
    "check_segments",
    "run_chunks",
    "run_whole_batch",
    "stop_on_exists",
    "summary",
    "INDEX",
    "CHUNK_DIR",
]
