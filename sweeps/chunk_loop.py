"""The chunk loop under `execution.run_chunks` (`sweeps/execution.py`): the ledger of a
study's chunks, a `TimeSplit`'s start, advance (one time segment) and finish compiled once
for a chunk's shape, each chunk run through them from its last saved segment (each
segment's carry and records saved before the next), the progress bar, and the results
gathered from the chunk files.
"""

import os
import sys
import time
from typing import TYPE_CHECKING, Any, Callable

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from sweeps import ledger
from sweeps.devices import (
    abstract,
    batch_mesh,
    compile_once,
    is_writer,
    memory_bytes,
    pad_rows,
    rows,
    to_global,
    to_host,
)
from sweeps.files import load_npz
from sweeps.folders import CHUNK_DIR, progress

if TYPE_CHECKING:  # sweeps.execution imports this module
    from sweeps.execution import TimeSplit


def _concat_time(parts):
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *parts)


class Stages:
    """The three stages of a split compiled once for a chunk's shape (start, advance
    one segment, finish), with their trace counters and the carry and records layout."""

    def __init__(self, split, batch, shared, chunk_rows, segments, desc, info):
        mesh = batch_mesh()
        self.row_sh = row_sh = NamedSharding(mesh, PartitionSpec("batch"))
        rep_sh = NamedSharding(mesh, PartitionSpec())
        seg_blocks = split.n_blocks // segments
        example = abstract(pad_rows(rows(batch, 0, chunk_rows), chunk_rows), row_sh)
        shared_abs = abstract(shared, rep_sh)

        def advance(carry, b, sh):
            return split.advance(carry, b, sh, seg_blocks)

        carry_shape = jax.eval_shape(split.start, example, shared_abs)
        rec_shape = jax.eval_shape(advance, carry_shape, example, shared_abs)[1]
        carry_abs = jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=row_sh), carry_shape
        )
        full_abs = jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct(
                (a.shape[0], a.shape[1] * segments) + a.shape[2:], a.dtype, sharding=row_sh
            ),
            rec_shape,
        )
        self.compiled, self.counters = {}, {}
        for name, f, args, in_sh in (
            ("start", split.start, (example, shared_abs), (row_sh, rep_sh)),
            ("advance", advance, (carry_abs, example, shared_abs), (row_sh, row_sh, rep_sh)),
            (
                "finish",
                split.finish,
                (carry_abs, full_abs, example, shared_abs),
                (row_sh, row_sh, row_sh, rep_sh),
            ),
        ):
            self.compiled[name], self.counters[name], secs = compile_once(
                f, args, in_sh, row_sh, name=f"{desc}.{name}"
            )
            info["compile_s"] += secs
        info["memory_bytes"] = {name: memory_bytes(c) for name, c in self.compiled.items()}
        self.carry_def = jax.tree_util.tree_structure(carry_shape)
        self.rec_def = jax.tree_util.tree_structure(rec_shape)
        self.shared = jax.tree_util.tree_map(lambda x: to_global(x, rep_sh), shared)

    def put(self, tree: Any) -> Any:
        return jax.tree_util.tree_map(lambda x: to_global(x, self.row_sh), tree)

    def check(self, desc: str, info: dict[str, Any]) -> None:
        for name, c in self.counters.items():
            c.check(f"{desc}.{name}")
            info["traces_by_fn"][name] = c.count
        info["traces"] = max(c.count for c in self.counters.values())


def run_chunk(
    st: Stages,
    book: ledger.Ledger,
    i: int,
    part: Any,
    segments: int,
    tick: Callable[[], None],
    segment_delay: float,
) -> dict[str, np.ndarray]:
    """Chunk i from its last saved segment (or its start) to its results (host arrays).
    With several segments each one's carry and records are saved before the next; one
    segment keeps its records on the devices."""
    carry, records = book.saved_segments(i, st.carry_def, st.rec_def)
    carry = st.compiled["start"](part, st.shared) if carry is None else st.put(carry)
    for j in range(len(records), segments):
        carry, rec = st.compiled["advance"](carry, part, st.shared)
        if segments > 1:
            host_carry, rec = to_host((carry, rec))
            if is_writer():
                book.add_segment(i, j, host_carry, rec)
        records.append(rec)
        tick()
        if segment_delay:
            time.sleep(segment_delay)
    whole = records[0] if segments == 1 else st.put(_concat_time(records))
    return to_host(st.compiled["finish"](carry, whole, part, st.shared))


def _gather(out_dir, n_chunks, info, t_start):
    """Every chunk's results from its file, concatenated (after every process is done)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("sweeps chunks written")
    parts = [load_npz(ledger.chunk_path(out_dir, i)) for i in range(n_chunks)]
    results = {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}
    info["wall_s"] = time.perf_counter() - t_start
    return results, info


def runs_per_second(segments_run: int, chunk_rows: int, segments: int, elapsed: float) -> float:
    """The progress bar's rate: whole runs (a chunk's rows through every segment) per
    second of running."""
    return segments_run * chunk_rows / segments / max(elapsed, 1e-9)


def _new_info(n, n_dev, per_device, chunk_rows, n_chunks, segments, split, book, seg_before):
    """`run_chunks`' info before any chunk runs: the layout, what the ledger kept, zero
    counts and times."""
    return {
        "n_rows": n,
        "rows_per_device": per_device,
        "chunk_rows": chunk_rows,
        "n_chunks": n_chunks,
        "n_segments": segments,
        "blocks_per_segment": split.n_blocks // segments,
        "chunks_done_before": len(book.done),
        "chunks_run": 0,
        "segments_done_before": seg_before,
        "segments_run": 0,
        "n_devices": n_dev,
        "traces": 0,
        "traces_by_fn": {"start": 0, "advance": 0, "finish": 0},
        "compile_s": 0.0,
        "run_s": 0.0,
    }


def _progress_bar(total, initial, desc, segments, quiet):
    """The tqdm bar on stderr, in chunks or segments (the writer process only)."""
    from tqdm import tqdm

    return tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit="chunk" if segments == 1 else "seg",
        disable=quiet or not is_writer(),
        file=sys.stderr,
        dynamic_ncols=True,
    )


def _open_ledger(out_dir, study_id, n, chunk_rows, n_chunks, segments):
    """(the ledger of the study's chunks in `out_dir`, the chunks left to run, the segments
    it holds done)."""
    expect = {
        "study_id": study_id,
        "n_rows": n,
        "chunk_rows": chunk_rows,
        "n_chunks": n_chunks,
        "n_segments": segments,
    }
    book = ledger.Ledger.open(out_dir, expect, n_chunks)
    todo = [i for i in range(n_chunks) if i not in book.done]
    progress.note(out_dir, len(book.done), n_chunks, "chunks")
    seg_before = len(book.done) * segments + sum(book.seg_done.values())
    return book, todo, seg_before


def chunk_loop(
    split: "TimeSplit",
    batch: Any,
    layout: tuple[int, int, int, int, int],
    *,
    out_dir: str,
    study_id: str,
    shared: Any,
    quiet: bool,
    desc: str,
    segments: int,
    segment_delay: float,
    chunk_delay: float,
    t_start: float,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The chunk loop of `run_chunks`: every chunk's horizon in `segments` saved segments
    (one: nothing saved but the chunk). `layout`: (rows, devices, rows per device, rows
    per chunk, chunks) of the batch.

    Three compiled functions, each traced once: start, advance (one segment's blocks),
    finish (the whole records). The carry stays on the devices from segment to segment;
    each segment's carry and records are fetched, written (atomically) and indexed
    before the next starts, so a resumed chunk continues where it stopped.
    """
    n, n_dev, per_device, chunk_rows, n_chunks = layout
    book, todo, seg_before = _open_ledger(out_dir, study_id, n, chunk_rows, n_chunks, segments)
    info = _new_info(n, n_dev, per_device, chunk_rows, n_chunks, segments, split, book, seg_before)
    if not todo:
        return _gather(out_dir, n_chunks, info, t_start)
    st = Stages(split, batch, shared, chunk_rows, segments, desc, info)
    os.makedirs(os.path.join(out_dir, CHUNK_DIR), exist_ok=True)
    bar = _progress_bar(n_chunks * segments, seg_before, desc, segments, quiet)
    t_run = time.perf_counter()

    def tick():
        info["segments_run"] += 1
        rate = runs_per_second(
            info["segments_run"], chunk_rows, segments, time.perf_counter() - t_run
        )
        bar.set_postfix(runs_per_s=f"{rate:.3g}")
        bar.update(1)

    for i in todo:
        lo, hi = i * chunk_rows, min((i + 1) * chunk_rows, n)
        part = st.put(pad_rows(rows(batch, lo, hi), chunk_rows))
        out = run_chunk(st, book, i, part, segments, tick, segment_delay)
        if is_writer():
            book.add_chunk(i, {key: v[: hi - lo] for key, v in out.items()}, segments)
        info["chunks_run"] += 1
        progress.note(out_dir, len(book.done), n_chunks, "chunks")
        if chunk_delay:
            time.sleep(chunk_delay)
    bar.close()
    info["run_s"] = time.perf_counter() - t_run
    st.check(desc, info)
    return _gather(out_dir, n_chunks, info, t_start)
