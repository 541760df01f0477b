"""The files of a chunked run and what they say: the chunk and segment files, the index
(`chunks/index.json`: the finished chunks, each unfinished chunk's saved segments, every
file's SHA-256) and the checks that decide, on resume, which of them can be kept.

A file is kept only if it is indexed and intact (present, its digest matching); a
damaged one is named in one line and recomputed. The index is rewritten (atomically)
after every file it lists, so it never names a file that was not completely written.
"""

import dataclasses
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.tree_util import PyTreeDef

from sweeps.config import ConfigError
from sweeps.files import (
    atomic_savez,
    atomic_write_json,
    load_npz,
    note,
    read_json_checked,
    sha256_file,
)
from sweeps.folders import CHUNK_DIR, INDEX


def chunk_name(i: int) -> str:
    return f"chunk_{i:05d}.npz"


def chunk_path(out_dir: Path | str, i: int) -> str:
    return os.path.join(out_dir, CHUNK_DIR, chunk_name(i))


_HINTS = {
    "chunk_rows": "chunk_rows = chunk_size x devices",
    "n_segments": "n_segments = horizon / execution.time_chunk",
}


def read_index(out_dir: Path | str, expect: dict[str, Any]) -> dict[str, Any] | None:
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
        note(
            f"{os.path.join(CHUNK_DIR, INDEX)} in {out_dir}: damaged (not a valid index); "
            f"recomputing every chunk"
        )
        return None
    for key, value in expect.items():
        # an index written before time segments existed ran whole horizons
        found = index.get(key, 1 if key == "n_segments" else None)
        if found != value:
            hint = f"{_HINTS[key]}; " if key in _HINTS else ""
            raise ConfigError(
                f"--resume {out_dir}: the study there has {key} = "
                f"{found!r}, this one {value!r} ({hint}use a new --out)"
            )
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
    try:  # an index without checksums: the file must at least load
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


def done_chunks(out_dir: Path | str, index: dict[str, Any] | None) -> set[int]:
    """The indexed chunks whose files are intact."""
    done = set()
    for i in (index or {}).get("done", []):
        if isinstance(i, int) and _kept(out_dir, index, chunk_name(i), chunk_path(out_dir, i)):
            done.add(i)
    return done


def write_index(
    out_dir: Path | str,
    expect: dict[str, Any],
    done: Iterable[int],
    segments: dict[int, int] | None = None,
    sums: dict[str, str] | None = None,
) -> None:
    extra = {"segments": {str(k): v for k, v in sorted(segments.items())}} if segments else {}
    atomic_write_json(
        os.path.join(out_dir, CHUNK_DIR, INDEX),
        {**expect, "done": sorted(done), **extra, "sha256": dict(sorted((sums or {}).items()))},
    )


def segment_path(out_dir: Path | str, i: int, j: int) -> str:
    return os.path.join(out_dir, CHUNK_DIR, segment_name(i, j))


def save_segment(path: Path | str, carry: Any, records: Any) -> str:
    """The carry after a segment and that segment's records, as flat numbered leaves."""
    arrays = {f"c{k:04d}": x for k, x in enumerate(jax.tree_util.tree_leaves(carry))}
    arrays.update({f"r{k:04d}": x for k, x in enumerate(jax.tree_util.tree_leaves(records))})
    return atomic_savez(path, arrays)


def load_segment(path: Path | str, carry_def: PyTreeDef, records_def: PyTreeDef) -> tuple[Any, Any]:
    z = load_npz(path)
    carry = [z[f"c{k:04d}"] for k in range(carry_def.num_leaves)]
    records = [z[f"r{k:04d}"] for k in range(records_def.num_leaves)]
    return (
        jax.tree_util.tree_unflatten(carry_def, carry),
        jax.tree_util.tree_unflatten(records_def, records),
    )


def segment_name(i: int, j: int) -> str:
    return f"chunk_{i:05d}.seg_{j:04d}.npz"


def segments_on_disk(out_dir: Path | str, index: dict[str, Any] | None, i: int) -> int:
    """How many leading segments of chunk i are indexed and have an intact file."""
    try:
        k = int(((index or {}).get("segments") or {}).get(str(i), 0))
    except (TypeError, ValueError):
        k = 0
    for j in range(k):
        if not _kept(out_dir, index, segment_name(i, j), segment_path(out_dir, i, j)):
            return j
    return k


@dataclasses.dataclass
class Ledger:
    """What a run has on disk, kept in step with its index: the finished chunks
    (`done`), how many leading segments of each unfinished chunk are saved
    (`seg_done`), and every kept file's digest (`sums`)."""

    out_dir: str
    expect: dict
    done: set
    seg_done: dict
    sums: dict

    @classmethod
    def open(cls, out_dir: str, expect: dict[str, Any], n_chunks: int) -> "Ledger":
        """The intact files of a previous run of this study in `out_dir` (none if new)."""
        index = read_index(out_dir, expect)
        done = done_chunks(out_dir, index)
        seg_done = {
            i: segments_on_disk(out_dir, index, i) for i in range(n_chunks) if i not in done
        }
        seg_done = {i: k for i, k in seg_done.items() if k}
        old = (index or {}).get("sha256") or {}
        sums = {chunk_name(i): old.get(chunk_name(i)) for i in done}
        sums.update(
            {
                segment_name(i, j): old.get(segment_name(i, j))
                for i, k in seg_done.items()
                for j in range(k)
            }
        )
        return cls(out_dir, expect, done, seg_done, {k: v for k, v in sums.items() if v})

    def saved_segments(
        self, i: int, carry_def: PyTreeDef, records_def: PyTreeDef
    ) -> tuple[Any, list[Any]]:
        """(carry after the last saved segment of chunk i or None, their records)."""
        k = self.seg_done.get(i, 0)
        parts = [
            load_segment(segment_path(self.out_dir, i, j), carry_def, records_def) for j in range(k)
        ]
        return (parts[-1][0] if parts else None), [rec for _, rec in parts]

    def add_segment(self, i: int, j: int, carry: Any, records: Any) -> None:
        """Save segment j of chunk i (host arrays) and index it."""
        self.sums[segment_name(i, j)] = save_segment(
            segment_path(self.out_dir, i, j), carry, records
        )
        self.seg_done[i] = j + 1
        self._write()

    def add_chunk(self, i: int, results: dict[str, np.ndarray], n_segments: int) -> None:
        """Save chunk i's results, index it, then drop its segment files (the chunk
        file now holds what they fed)."""
        self.sums[chunk_name(i)] = atomic_savez(chunk_path(self.out_dir, i), results)
        self.done.add(i)
        self.seg_done.pop(i, None)
        for j in range(n_segments):
            self.sums.pop(segment_name(i, j), None)
        self._write()
        for j in range(n_segments):
            try:
                os.remove(segment_path(self.out_dir, i, j))
            except FileNotFoundError:
                pass

    def _write(self):
        write_index(self.out_dir, self.expect, self.done, self.seg_done, self.sums)
