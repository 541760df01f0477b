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
import os
import sys
import time
from typing import Callable, NamedTuple

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from sweeps.config import ConfigError
# the pieces a study's execution is made of, importable from here as one namespace
from sweeps.devices import (abstract, add_distributed_arguments, batch_mesh, compile_once,
                            initialize_distributed, is_writer, memory_bytes, n_rows_of,
                            pad_rows, rows, to_global, to_host, TraceCounter)
from sweeps.files import (atomic_savez, atomic_write, atomic_write_json, atomic_write_text,
                          fingerprint, load_npz, note, read_json, read_json_checked,
                          remove_temp_files, run_info, sha256_file, summary)
from sweeps.folders import (CHUNK_DIR, INDEX, acquire_lock, check_out_dir, check_unlocked,
                            claim_out_dir, progress, release_locks, stop_on_exists)


# --------------------------------------------------------------------------- chunks


def _chunk_name(i):
    return f"chunk_{i:05d}.npz"


def _chunk_path(out_dir, i):
    return os.path.join(out_dir, CHUNK_DIR, _chunk_name(i))


_HINTS = {"chunk_rows": "chunk_rows = chunk_size x devices",
          "n_segments": "n_segments = horizon / execution.time_chunk"}


def _read_index(out_dir, expect):
    """The index of a previous run of this study (checked against `expect`), or None.

    A damaged index (not JSON) is reported and ignored: every chunk is recomputed.
    """
    path = os.path.join(out_dir, CHUNK_DIR, INDEX)
    if not os.path.exists(path):
        return None
    try:
        index = read_json_checked(path, "index")
        if not isinstance(index.get("done", []), list):
            raise ConfigError("done is not a list")
    except ConfigError:
        note(f"{os.path.join(CHUNK_DIR, INDEX)} in {out_dir}: damaged (not a valid index); "
             f"recomputing every chunk")
        return None
    for key, value in expect.items():
        # an index written before time segments existed ran whole horizons
        found = index.get(key, 1 if key == "n_segments" else None)
        if found != value:
            hint = f"{_HINTS[key]}; " if key in _HINTS else ""
            raise ConfigError(f"--resume {out_dir}: the study there has {key} = "
                              f"{found!r}, this one {value!r} ({hint}use a new --out)")
    return index


def _damage(path, digest):
    """Why a kept file cannot be used (missing, checksum mismatch, unreadable), or None."""
    if not os.path.exists(path):
        return "missing"
    if digest is not None:
        try:
            ok = sha256_file(path) == digest
        except OSError:
            ok = False
        return None if ok else "damaged (checksum mismatch)"
    try:               # an index without checksums: the file must at least load
        load_npz(path)
    except Exception:  # noqa: BLE001 - BadZipFile, EOFError, ValueError, OSError, ...
        return "damaged (unreadable)"
    return None


def _kept(out_dir, index, name, path):
    """Whether an indexed file is intact; a bad one is named in one line (recomputed)."""
    why = _damage(path, ((index or {}).get("sha256") or {}).get(name))
    if why is not None:
        note(f"{os.path.join(CHUNK_DIR, name)} in {out_dir}: {why}; recomputing it")
    return why is None


def _done_chunks(out_dir, index):
    """The indexed chunks whose files are intact."""
    done = set()
    for i in (index or {}).get("done", []):
        if isinstance(i, int) and _kept(out_dir, index, _chunk_name(i), _chunk_path(out_dir, i)):
            done.add(i)
    return done


def _write_index(out_dir, expect, done, segments=None, sums=None):
    extra = {"segments": {str(k): v for k, v in sorted(segments.items())}} if segments else {}
    atomic_write_json(os.path.join(out_dir, CHUNK_DIR, INDEX),
                      {**expect, "done": sorted(done), **extra,
                       "sha256": dict(sorted((sums or {}).items()))})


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


def whole_run(fn) -> TimeSplit:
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


def check_segments(split: TimeSplit, time_segments) -> int:
    if (isinstance(time_segments, bool) or not isinstance(time_segments, int)
            or time_segments < 1 or split.n_blocks % time_segments):
        raise ConfigError(f"time segments = {time_segments!r}: must be a whole divisor of the "
                          f"{split.n_blocks} recorded blocks of the horizon")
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


def run_chunks(fn, batch, *, out_dir, chunk_size, study_id, shared=None, quiet=False,
               desc="chunks", chunk_delay=0.0, time_segments=1, segment_delay=0.0):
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
    return _chunk_loop(split, batch, out_dir=out_dir, chunk_size=chunk_size,
                       study_id=study_id, shared=shared, quiet=quiet, desc=desc,
                       segments=check_segments(split, time_segments),
                       segment_delay=segment_delay, chunk_delay=chunk_delay, t_start=t_start)


def _gather(out_dir, n_chunks, info, t_start):
    """Every chunk's results from its file, concatenated (after every process is done)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices("sweeps chunks written")
    parts = [load_npz(_chunk_path(out_dir, i)) for i in range(n_chunks)]
    results = {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}
    info["wall_s"] = time.perf_counter() - t_start
    return results, info


# --------------------------------------------------------------------------- time segments


def _segment_path(out_dir, i, j):
    return os.path.join(out_dir, CHUNK_DIR, _segment_name(i, j))


def _save_segment(path, carry, records) -> str:
    """The carry after a segment and that segment's records, as flat numbered leaves."""
    arrays = {f"c{k:04d}": x for k, x in enumerate(jax.tree_util.tree_leaves(carry))}
    arrays.update({f"r{k:04d}": x for k, x in enumerate(jax.tree_util.tree_leaves(records))})
    return atomic_savez(path, arrays)


def _load_segment(path, carry_def, records_def):
    z = load_npz(path)
    carry = [z[f"c{k:04d}"] for k in range(carry_def.num_leaves)]
    records = [z[f"r{k:04d}"] for k in range(records_def.num_leaves)]
    return (jax.tree_util.tree_unflatten(carry_def, carry),
            jax.tree_util.tree_unflatten(records_def, records))


def _segment_name(i, j):
    return f"chunk_{i:05d}.seg_{j:04d}.npz"


def _segments_on_disk(out_dir, index, i):
    """How many leading segments of chunk i are indexed and have an intact file."""
    try:
        k = int(((index or {}).get("segments") or {}).get(str(i), 0))
    except (TypeError, ValueError):
        k = 0
    for j in range(k):
        if not _kept(out_dir, index, _segment_name(i, j), _segment_path(out_dir, i, j)):
            return j
    return k


def _concat_time(parts):
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *parts)


def _chunk_loop(split: TimeSplit, batch, *, out_dir, chunk_size, study_id, shared, quiet,
                desc, segments, segment_delay, chunk_delay, t_start):
    """The chunk loop of `run_chunks`: every chunk's horizon in `segments` saved segments
    (one: nothing saved but the chunk).

    Three compiled functions, each traced once: start, advance (one segment's blocks),
    finish (the whole records). The carry stays on the devices from segment to segment;
    each segment's carry and records are fetched, written (atomically) and indexed
    before the next starts, so a resumed chunk continues where it stopped.
    """
    n, n_dev, per_device, chunk_rows, n_chunks = _layout(batch, chunk_size)
    seg_blocks = split.n_blocks // segments
    expect = {"study_id": study_id, "n_rows": n, "chunk_rows": chunk_rows, "n_chunks": n_chunks,
              "n_segments": segments}
    index = _read_index(out_dir, expect)
    done = _done_chunks(out_dir, index)
    seg_done = {i: _segments_on_disk(out_dir, index, i) for i in range(n_chunks) if i not in done}
    seg_done = {i: k for i, k in seg_done.items() if k}
    old = (index or {}).get("sha256") or {}
    sums = {_chunk_name(i): old.get(_chunk_name(i)) for i in done}
    sums.update({_segment_name(i, j): old.get(_segment_name(i, j))
                 for i, k in seg_done.items() for j in range(k)})
    sums = {name: v for name, v in sums.items() if v}
    todo = [i for i in range(n_chunks) if i not in done]
    progress.note(out_dir, len(done), n_chunks, "chunks")

    mesh = batch_mesh()
    row_sh = NamedSharding(mesh, PartitionSpec("batch"))
    rep_sh = NamedSharding(mesh, PartitionSpec())
    seg_before = len(done) * segments + sum(seg_done.values())
    info = {"n_rows": n, "rows_per_device": per_device, "chunk_rows": chunk_rows,
            "n_chunks": n_chunks, "n_segments": segments, "blocks_per_segment": seg_blocks,
            "chunks_done_before": len(done), "chunks_run": 0,
            "segments_done_before": seg_before, "segments_run": 0, "n_devices": n_dev,
            "traces": 0, "traces_by_fn": {"start": 0, "advance": 0, "finish": 0},
            "compile_s": 0.0, "run_s": 0.0}
    if todo:
        example = abstract(pad_rows(rows(batch, 0, chunk_rows), chunk_rows), row_sh)
        shared_abs = abstract(shared, rep_sh)

        def advance(carry, b, sh):
            return split.advance(carry, b, sh, seg_blocks)

        carry_shape = jax.eval_shape(split.start, example, shared_abs)
        rec_shape = jax.eval_shape(advance, carry_shape, example, shared_abs)[1]
        carry_abs = jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=row_sh), carry_shape)
        full_abs = jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct((a.shape[0], a.shape[1] * segments) + a.shape[2:],
                                           a.dtype, sharding=row_sh), rec_shape)
        compiled, counters = {}, {}
        for name, f, args, in_sh in (
                ("start", split.start, (example, shared_abs), (row_sh, rep_sh)),
                ("advance", advance, (carry_abs, example, shared_abs), (row_sh, row_sh, rep_sh)),
                ("finish", split.finish, (carry_abs, full_abs, example, shared_abs),
                 (row_sh, row_sh, row_sh, rep_sh))):
            compiled[name], counters[name], secs = compile_once(f, args, in_sh, row_sh,
                                                                name=f"{desc}.{name}")
            info["compile_s"] += secs
        info["memory_bytes"] = {name: memory_bytes(c) for name, c in compiled.items()}
        carry_def = jax.tree_util.tree_structure(carry_shape)
        rec_def = jax.tree_util.tree_structure(rec_shape)
        shared_dev = jax.tree_util.tree_map(lambda x: to_global(x, rep_sh), shared)
        os.makedirs(os.path.join(out_dir, CHUNK_DIR), exist_ok=True)
        from tqdm import tqdm
        bar = tqdm(total=n_chunks * segments, initial=seg_before, desc=desc,
                   unit="chunk" if segments == 1 else "seg",
                   disable=quiet or not is_writer(), file=sys.stderr, dynamic_ncols=True)

        def put(tree):
            return jax.tree_util.tree_map(lambda x: to_global(x, row_sh), tree)

        t_run = time.perf_counter()
        for i in todo:
            lo, hi = i * chunk_rows, min((i + 1) * chunk_rows, n)
            part = put(pad_rows(rows(batch, lo, hi), chunk_rows))
            k = seg_done.get(i, 0)
            records = [_load_segment(_segment_path(out_dir, i, j), carry_def, rec_def)[1]
                       for j in range(k)]
            if k:
                carry = put(_load_segment(_segment_path(out_dir, i, k - 1), carry_def,
                                          rec_def)[0])
            else:
                carry = compiled["start"](part, shared_dev)
            for j in range(k, segments):
                carry, rec = compiled["advance"](carry, part, shared_dev)
                if segments > 1:    # one segment: its records stay on the devices
                    host_carry, rec = to_host((carry, rec))
                    if is_writer():
                        sums[_segment_name(i, j)] = _save_segment(
                            _segment_path(out_dir, i, j), host_carry, rec)
                        seg_done[i] = j + 1
                        _write_index(out_dir, expect, done, seg_done, sums)
                records.append(rec)
                info["segments_run"] += 1
                elapsed = max(time.perf_counter() - t_run, 1e-9)
                rate = info["segments_run"] * chunk_rows / segments / elapsed
                bar.set_postfix(runs_per_s=f"{rate:.3g}")
                bar.update(1)
                if segment_delay:
                    time.sleep(segment_delay)
            whole = records[0] if segments == 1 else put(_concat_time(records))
            out = to_host(compiled["finish"](carry, whole, part, shared_dev))
            out = {key: v[: hi - lo] for key, v in out.items()}
            if is_writer():
                sums[_chunk_name(i)] = atomic_savez(_chunk_path(out_dir, i), out)
                done.add(i)
                seg_done.pop(i, None)
                for j in range(segments):
                    sums.pop(_segment_name(i, j), None)
                _write_index(out_dir, expect, done, seg_done, sums)
                for j in range(segments):   # the chunk file now holds what they fed
                    try:
                        os.remove(_segment_path(out_dir, i, j))
                    except FileNotFoundError:
                        pass
            info["chunks_run"] += 1
            progress.note(out_dir, len(done), n_chunks, "chunks")
            if chunk_delay:
                time.sleep(chunk_delay)
        bar.close()
        info["run_s"] = time.perf_counter() - t_run
        for name, c in counters.items():
            c.check(f"{desc}.{name}")
            info["traces_by_fn"][name] = c.count
        info["traces"] = max(c.count for c in counters.values())
    return _gather(out_dir, n_chunks, info, t_start)


__all__ = ["atomic_write", "atomic_write_text", "atomic_write_json", "atomic_savez", "read_json",
           "read_json_checked", "sha256_file", "remove_temp_files", "note", "progress",
           "check_out_dir", "check_unlocked", "acquire_lock", "claim_out_dir", "release_locks",
           "load_npz", "fingerprint", "add_distributed_arguments", "initialize_distributed",
           "is_writer", "batch_mesh", "to_global", "to_host", "run_info", "TraceCounter",
           "compile_once", "memory_bytes", "abstract", "rows", "pad_rows", "n_rows_of",
           "TimeSplit", "whole_run", "check_segments", "run_chunks", "stop_on_exists", "summary",
           "INDEX", "CHUNK_DIR"]
