"""Study folders that survive damage: checksummed chunks and segments, a damaged index,
leftover temporary files, a lock against a second writer, Ctrl-C's one line.

Most faults are injected into `execution.run_chunks` on a trivial chunk function (cheap
compiles); the end-to-end ones run the small PID grid through the command line.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pytest

from study_files import same_chunks, same_tables, summary
from sweeps import chunk_loop, cli, execution, folders

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PID_GRID = os.path.join(ROOT, "tests", "data", "grid_pid_small.toml")  # 24 rows, 5 chunks


def _fn(batch, shared):
    return {"y": batch["x"] * shared + 1.0}


BATCH = {"x": np.arange(7.0)}
EXPECTED = 2.0 * np.arange(7.0) + 1.0


def _run(out, **kw):
    return execution.run_chunks(
        _fn,
        BATCH,
        out_dir=str(out),
        chunk_size=3,
        study_id="t",
        shared=np.asarray(2.0),
        quiet=True,
        **kw,
    )


def _chunk(out, i, seg=None):
    name = f"chunk_{i:05d}.npz" if seg is None else f"chunk_{i:05d}.seg_{seg:04d}.npz"
    return os.path.join(str(out), "chunks", name)


def _notes(capsys):
    return [ln for ln in capsys.readouterr().err.strip().splitlines() if ln]


def _truncate(path):
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.truncate(size // 2)


def _flip(path):
    with open(path, "r+b") as f:
        data = bytearray(f.read())
        data[len(data) // 2] ^= 0xFF
        f.seek(0)
        f.write(data)


@pytest.mark.parametrize(
    "damage, why",
    [
        (_truncate, "damaged (checksum mismatch)"),
        (_flip, "damaged (checksum mismatch)"),
        (os.remove, "missing"),
    ],
)
def test_damaged_chunk_is_named_and_recomputed(tmp_path, capsys, damage, why):
    _run(tmp_path)
    index = json.load(open(os.path.join(tmp_path, "chunks", "index.json")))
    assert sorted(index["sha256"]) == [f"chunk_{i:05d}.npz" for i in range(3)]
    assert index["sha256"]["chunk_00001.npz"] == execution.sha256_file(_chunk(tmp_path, 1))
    good = open(_chunk(tmp_path, 1), "rb").read()
    damage(_chunk(tmp_path, 1))
    capsys.readouterr()
    res, info = _run(tmp_path)
    lines = _notes(capsys)
    assert len(lines) == 1 and "chunk_00001.npz" in lines[0] and why in lines[0], lines
    assert info["chunks_done_before"] == 2 and info["chunks_run"] == 1
    np.testing.assert_array_equal(res["y"], EXPECTED)
    assert open(_chunk(tmp_path, 1), "rb").read() == good


def test_index_without_checksums_still_detects_an_unreadable_chunk(tmp_path, capsys):
    _run(tmp_path)
    path = os.path.join(tmp_path, "chunks", "index.json")
    index = json.load(open(path))
    del index["sha256"]  # an index of an older version
    json.dump(index, open(path, "w"))
    _truncate(_chunk(tmp_path, 2))
    capsys.readouterr()
    res, info = _run(tmp_path)
    lines = _notes(capsys)
    assert len(lines) == 1 and "chunk_00002.npz" in lines[0] and "unreadable" in lines[0]
    assert info["chunks_run"] == 1
    np.testing.assert_array_equal(res["y"], EXPECTED)


@pytest.mark.parametrize(
    "garbage", ['{"done": [0, 1', "\x00\xff garbage", '["not", "a dict"]', '{"done": "all"}']
)
def test_garbled_index_recomputes_every_chunk(tmp_path, capsys, garbage):
    _run(tmp_path)
    with open(os.path.join(tmp_path, "chunks", "index.json"), "w", errors="replace") as f:
        f.write(garbage)
    capsys.readouterr()
    res, info = _run(tmp_path)
    lines = _notes(capsys)
    assert len(lines) == 1 and "index.json" in lines[0] and "recomputing every chunk" in lines[0]
    assert info["chunks_done_before"] == 0 and info["chunks_run"] == 3
    np.testing.assert_array_equal(res["y"], EXPECTED)
    assert json.load(open(os.path.join(tmp_path, "chunks", "index.json")))["done"] == [0, 1, 2]


def _interrupt_after(monkeypatch, n):
    """Ctrl-C at the n-th fetch of a result (after n - 1 were written)."""
    real, calls = execution.to_host, []

    def to_host(tree):
        calls.append(1)
        if len(calls) == n:
            raise KeyboardInterrupt
        return real(tree)

    monkeypatch.setattr(chunk_loop, "to_host", to_host)


def test_interrupt_line_counts_the_kept_chunks(tmp_path, monkeypatch):
    execution.progress.reset()
    _interrupt_after(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path)
    assert execution.progress.interrupted_line() == (
        f"interrupted; 1 of 3 chunks kept; resume with --resume {tmp_path}"
    )
    monkeypatch.undo()
    res, info = _run(tmp_path)
    assert info["chunks_done_before"] == 1
    np.testing.assert_array_equal(res["y"], EXPECTED)


def _split():
    """A trivial loop cut in time: the carry accumulates x, each block records it."""

    def start(batch, shared):
        return {"c": batch["x"] * 0.0}

    def advance(carry, batch, shared, n):
        recs = carry["c"][:, None] + jnp.arange(1.0, n + 1.0)[None, :] * batch["x"][:, None]
        return {"c": carry["c"] + n * batch["x"]}, {"r": recs}

    def finish(carry, records, batch, shared):
        return {"sum": carry["c"] * shared, "rec": records["r"]}

    return execution.TimeSplit(start, advance, finish, 4)


def _run_split(out):
    return execution.run_chunks(
        _split(),
        BATCH,
        out_dir=str(out),
        chunk_size=3,
        study_id="s",
        shared=np.asarray(1.0),
        quiet=True,
        time_segments=2,
    )


def test_truncated_segment_is_named_and_recomputed(tmp_path, capsys, monkeypatch):
    whole, _ = _run_split(tmp_path / "whole")
    # chunk 0: two segments and the chunk; chunk 1: its first segment, then Ctrl-C
    _interrupt_after(monkeypatch, 5)
    with pytest.raises(KeyboardInterrupt):
        _run_split(tmp_path / "cut")
    monkeypatch.undo()
    seg = _chunk(tmp_path / "cut", 1, seg=0)
    index = json.load(open(os.path.join(tmp_path, "cut", "chunks", "index.json")))
    assert index["segments"] == {"1": 1} and "chunk_00001.seg_0000.npz" in index["sha256"]
    _truncate(seg)
    capsys.readouterr()
    res, info = _run_split(tmp_path / "cut")
    lines = _notes(capsys)
    assert len(lines) == 1 and "chunk_00001.seg_0000.npz" in lines[0] and "checksum" in lines[0]
    assert info["segments_done_before"] == 2  # chunk 0's two; the damaged one is redone
    for k in whole:
        np.testing.assert_array_equal(res[k], whole[k])
    np.testing.assert_array_equal(res["rec"][:, -1], 4 * BATCH["x"])


def test_leftover_temp_files_are_removed(tmp_path, capsys):
    os.makedirs(tmp_path / "chunks")
    for p in (tmp_path / ".tmp-999-summary.json", tmp_path / "chunks" / ".tmp-999-chunk_00000.npz"):
        p.write_bytes(b"half a file")
    (tmp_path / "chunks" / "chunk_00000.npz").write_bytes(b"kept")
    removed = execution.remove_temp_files(str(tmp_path))
    assert sorted(removed) == [".tmp-999-chunk_00000.npz", ".tmp-999-summary.json"]
    assert sorted(os.listdir(tmp_path / "chunks")) == ["chunk_00000.npz"]
    assert len(_notes(capsys)) == 1


def _dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_lock_refuses_a_live_writer_and_replaces_a_stale_one(tmp_path, capsys):
    out = str(tmp_path / "o")
    path = execution.acquire_lock(out)
    try:
        with pytest.raises(execution.ConfigError, match=f"in use by process {os.getpid()}"):
            execution.acquire_lock(out)
    finally:
        execution.release_locks()
    assert not os.path.exists(path)
    host = os.uname().nodename
    for stale in (
        {"pid": _dead_pid(), "host": host, "start": None},
        {"pid": os.getpid(), "host": host, "start": "0"},
    ):  # a reused pid
        with open(path, "w") as f:
            json.dump(stale, f)
        capsys.readouterr()
        execution.acquire_lock(out)
        lines = _notes(capsys)
        assert len(lines) == 1 and "stale lock" in lines[0], lines
        assert json.load(open(path))["pid"] == os.getpid()
        execution.release_locks()


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("faults") / "ref")
    assert cli.main(["grid", "--config", PID_GRID, "--out", out, "--quiet"]) == 0
    assert not os.path.exists(os.path.join(out, folders.LOCK))  # released
    return out


def _same(a, b):
    same_tables(a, b, ("results.csv", "points.csv"))
    assert summary(a)["results"] == summary(b)["results"]
    same_chunks(a, b)


def test_resume_repairs_a_damaged_folder(reference, tmp_path, capsys):
    out = str(tmp_path / "dmg")
    shutil.copytree(reference, out)
    _truncate(_chunk(out, 1))
    os.remove(_chunk(out, 3))
    open(os.path.join(out, "chunks", ".tmp-4242-chunk_00004.npz"), "wb").write(b"x")
    with open(os.path.join(out, folders.LOCK), "w") as f:
        json.dump({"pid": _dead_pid(), "host": os.uname().nodename, "start": None}, f)
    capsys.readouterr()
    assert cli.main(["grid", "--resume", out, "--quiet"]) == 0
    lines = _notes(capsys)
    assert len(lines) == 4, lines
    assert any("stale lock" in ln for ln in lines)
    assert any(".tmp-4242" in ln for ln in lines)
    assert any("chunk_00001.npz" in ln and "checksum" in ln for ln in lines)
    assert any("chunk_00003.npz" in ln and "missing" in ln for ln in lines)
    assert summary(out)["run"]["chunks"]["chunks_run"] == 2
    assert not any(f.startswith(".tmp-") for f in os.listdir(os.path.join(out, "chunks")))
    _same(reference, out)


def test_resume_with_a_garbled_index(reference, tmp_path, capsys):
    out = str(tmp_path / "idx")
    shutil.copytree(reference, out)
    with open(os.path.join(out, "chunks", "index.json"), "w") as f:
        f.write('{"study_id": "x", "done": [0, 1, 2')
    capsys.readouterr()
    assert cli.main(["grid", "--resume", out, "--quiet"]) == 0
    lines = _notes(capsys)
    assert len(lines) == 1 and "index.json" in lines[0], lines
    _same(reference, out)


#: `python -m sweeps` with Python's SIGINT handler installed: a shell's background job
#: inherits SIGINT ignored, and Python then never raises KeyboardInterrupt
SWEEPS_WITH_SIGINT = (
    "import runpy, signal, sys; "
    "signal.signal(signal.SIGINT, signal.default_int_handler); "
    "sys.argv[0] = 'sweeps'; runpy.run_module('sweeps', run_name='__main__')"
)


def test_sigint_one_line_and_a_live_second_writer(reference, tmp_path, capsys):
    out = str(tmp_path / "int")
    index = os.path.join(out, "chunks", "index.json")
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            SWEEPS_WITH_SIGINT,
            "grid",
            "--config",
            PID_GRID,
            "--out",
            out,
            "--quiet",
            "--chunk-delay",
            "5.0",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    t0 = time.time()
    try:
        while time.time() - t0 < 240 and proc.poll() is None:
            if os.path.exists(index) and len(json.load(open(index))["done"]) >= 1:
                break
            time.sleep(0.05)
        # a second writer while the first lives: refused with one line
        capsys.readouterr()
        for argv in (
            ["grid", "--resume", out, "--quiet"],
            ["grid", "--config", PID_GRID, "--out", out, "--quiet"],
        ):
            assert cli.main(argv) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and f"in use by process {proc.pid}" in err[0], err
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    done = json.load(open(index))["done"]
    assert err.strip().splitlines() == [
        f"interrupted; {len(done)} of 5 chunks kept; resume with --resume {out}"
    ]
    assert 1 <= len(done) < 5
    assert not os.path.exists(os.path.join(out, folders.LOCK))
    assert cli.main(["grid", "--resume", out, "--quiet"]) == 0
    _same(reference, out)
