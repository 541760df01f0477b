"""Execution machinery of the studies: atomic chunks, one compile, sharding, kill + resume,
bounded gradient memory. Small PID studies on the vertical-mass plant (cheap compiles)."""

import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from study_files import same_chunks, same_tables, summary
from sweeps import cli, devices, execution, files, folders, ledger

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "tests", "data")
PID_GRID = os.path.join(DATA, "grid_pid_small.toml")


def _env(n_devices=None):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    if n_devices:
        # appended: the codegen flags stay those of the single-device run it is compared with
        flags = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n_devices}"
        env["XLA_FLAGS"] = flags.strip()
    return env


def _cmd(*args):
    return [sys.executable, "-m", "sweeps", *args]


def _same_study(a, b, chunks=True):
    """results.csv, points.csv, the summary's results (and every chunk) identical."""
    same_tables(a, b, ("results.csv", "points.csv"))
    assert summary(a)["results"] == summary(b)["results"]
    if chunks:  # another device count cuts other chunks
        same_chunks(a, b)


@pytest.fixture(scope="module")
def reference_study(tmp_path_factory):
    """The PID grid run once, uninterrupted, on this process's single device."""
    out = str(tmp_path_factory.mktemp("pid_grid") / "ref")
    assert cli.main(["grid", "--config", PID_GRID, "--out", out, "--quiet"]) == 0
    return out


def test_one_compile_and_every_row_once(reference_study):
    s = summary(reference_study)
    assert s["run"]["traces"] == {"start": 1, "advance": 1, "finish": 1}
    chunks = s["run"]["chunks"]
    assert chunks["n_chunks"] == 5 and chunks["chunks_run"] == 5  # 24 rows, 5 per chunk
    rows = open(os.path.join(reference_study, "results.csv")).read().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == list(range(24))
    for key in ("versions", "git", "devices", "timings_s", "config"):
        assert key in s["run"]
    assert s["run"]["timings_s"]["compile"] > 0


def test_run_chunks_pads_last_chunk_and_traces_once(tmp_path):
    def fn(batch, shared):
        return {"y": batch["x"] * shared + 1.0}

    batch = {"x": np.arange(7.0)}
    res, info = execution.run_chunks(
        fn,
        batch,
        out_dir=str(tmp_path),
        chunk_size=3,
        study_id="t",
        shared=np.asarray(2.0),
        quiet=True,
    )
    np.testing.assert_array_equal(res["y"], 2.0 * np.arange(7.0) + 1.0)
    assert info["traces"] == 1 and info["n_chunks"] == 3 and info["chunk_rows"] == 3
    # a finished study resumes without running (or compiling) anything
    res2, info2 = execution.run_chunks(
        fn,
        batch,
        out_dir=str(tmp_path),
        chunk_size=3,
        study_id="t",
        shared=np.asarray(2.0),
        quiet=True,
    )
    assert info2["chunks_run"] == 0 and info2["traces"] == 0
    assert info2["chunks_done_before"] == 3 and info2["compile_s"] == info2["run_s"] == 0.0
    np.testing.assert_array_equal(res2["y"], res["y"])
    with pytest.raises(execution.ConfigError, match="study_id"):
        execution.run_chunks(
            fn,
            batch,
            out_dir=str(tmp_path),
            chunk_size=3,
            study_id="other",
            shared=np.asarray(2.0),
            quiet=True,
        )


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    path = str(tmp_path / "f.txt")
    execution.atomic_write_text(path, "old")

    def boom(f):
        f.write("partial")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        execution.atomic_write(path, boom, mode="w")
    assert open(path).read() == "old"
    execution.atomic_write_text(path, "new")
    assert open(path).read() == "new"


def test_sharded_study_identical_to_single_device(reference_study, tmp_path):
    out = str(tmp_path / "sharded")
    r = subprocess.run(
        _cmd("grid", "--config", PID_GRID, "--out", out, "--quiet"),
        cwd=ROOT,
        env=_env(4),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    s = summary(out)
    assert len(s["run"]["devices"]) == 4
    # 5 rows per device: chunks of 20, the last one holding 4 rows and 16 of padding
    assert (s["run"]["chunks"]["chunk_rows"], s["run"]["chunks"]["n_chunks"]) == (20, 2)
    _same_study(reference_study, out, chunks=False)


def _free_port():
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


def test_two_processes_distributed_identical(reference_study, tmp_path):
    """--distributed: two processes (one CPU device each) form one mesh; process 0 writes."""
    out = str(tmp_path / "dist")
    port = _free_port()
    procs = [
        subprocess.Popen(
            _cmd(
                "grid",
                "--config",
                PID_GRID,
                "--out",
                out,
                "--quiet",
                "--distributed",
                "--coordinator",
                f"localhost:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ),
            cwd=ROOT,
            env=_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    errs = [p.communicate(timeout=300)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    s = summary(out)
    assert s["run"]["process_count"] == 2 and len(s["run"]["devices"]) == 2
    _same_study(reference_study, out, chunks=False)


def test_killed_study_resumes_to_identical_files(reference_study, tmp_path):
    out = str(tmp_path / "killed")
    index = os.path.join(out, "chunks", "index.json")
    proc = subprocess.Popen(
        _cmd("grid", "--config", PID_GRID, "--out", out, "--quiet", "--chunk-delay", "0.5"),
        cwd=ROOT,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    done = []
    t0 = time.time()
    try:
        while time.time() - t0 < 240:
            if os.path.exists(index):
                done = json.load(open(index))["done"]
                if len(done) >= 2:
                    break
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    done = json.load(open(index))["done"]
    assert 2 <= len(done) < 5, done
    assert not os.path.exists(os.path.join(out, "results.csv"))
    # resume with the config saved in the folder
    assert cli.main(["grid", "--resume", out, "--quiet"]) == 0
    s = summary(out)
    assert s["run"]["resumed"] is True
    ch = s["run"]["chunks"]
    assert ch["chunks_done_before"] == len(done)
    assert ch["chunks_done_before"] + ch["chunks_run"] == ch["n_chunks"]
    _same_study(reference_study, out)


def test_resume_with_other_config_is_refused(reference_study, capsys):
    rc = cli.main(
        [
            "grid",
            "--config",
            PID_GRID,
            "--resume",
            reference_study,
            "--quiet",
            "--set",
            "grid.seeds=3",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "different config" in err[0]
    rc = cli.main(["grid", "--config", PID_GRID, "--out", reference_study, "--quiet"])
    assert rc == 2
    assert "--resume" in capsys.readouterr().err


def _grad_study(tmp_path, name, horizon, mode="reverse"):
    out = str(tmp_path / name)
    rc = cli.main(
        [
            "grad",
            "--config",
            os.path.join(DATA, "grad_pid_small.toml"),
            "--out",
            out,
            "--quiet",
            "--set",
            f"experiment.horizon={horizon}",
            "--set",
            f'grad.mode="{mode}"',
        ]
    )
    assert rc == 0
    return summary(out)["results"]


def _plain_grad(horizon_steps):
    """The same gradient without checkpointing (every step stored): (grad, temp bytes)."""
    from gcjax import loop
    from sweeps import config, grad, grad_eval, studies

    cfg = studies.load_config(
        grad.SCHEMA,
        config.load(config.FREE, os.path.join(DATA, "grad_pid_small.toml")),
        [f"experiment.horizon={horizon_steps * 0.01}"],
    )
    setup, ents, theta0, _ = grad.plan(cfg)
    sim = studies.simulator(setup, checkpoint=False, record_every=1)
    ref = studies.reference_params(setup, "sine1", "test")
    sc = loop.Scenario(
        ref, studies.scenario_wind(cfg), jnp.asarray(studies.keys(0, 1)[0]), jnp.zeros((1,))
    )

    def cost(theta):
        pp, cp, s2 = studies.apply_paths(ents, theta, setup.plant_params, setup.ctrl_params, sc)
        return grad_eval.cost_of(sim(pp, cp, s2), setup.dt, "ise", 0.0)

    compiled = jax.jit(jax.grad(cost)).lower(jnp.asarray(theta0)).compile()
    return np.asarray(compiled(jnp.asarray(theta0))), compiled.memory_analysis().temp_size_in_bytes


def test_gradient_memory_grows_far_slower_than_horizon(tmp_path):
    short = _grad_study(tmp_path, "short", 4.0)  # 400 steps, blocks of 20
    long = _grad_study(tmp_path, "long", 16.0)  # 1600 steps, blocks of 40
    assert (short["horizon_steps"], short["block"]) == (400, 20)
    assert (long["horizon_steps"], long["block"]) == (1600, 40)
    ratio = long["memory_bytes"]["grad_temp"] / short["memory_bytes"]["grad_temp"]
    assert ratio < 2.5, ratio  # ~sqrt(4) = 2 at most, not 4
    g_plain, temp_plain = _plain_grad(1600)
    assert temp_plain > 4 * long["memory_bytes"]["grad_temp"]
    # rematerialisation changes the memory, not the gradient
    np.testing.assert_allclose([r["grad"] for r in long["gradient"]], g_plain, rtol=1e-10)


def test_forward_mode_memory_does_not_grow_with_the_horizon(tmp_path):
    """grad.mode = "forward" carries the tangents along the run: no stored carries, so 4x
    the horizon leaves the gradient's temporary memory where it was, and the gradient is
    the reverse mode's."""
    short = _grad_study(tmp_path, "short_fwd", 4.0, "forward")
    long = _grad_study(tmp_path, "long_fwd", 16.0, "forward")
    assert short["mode"] == long["mode"] == "forward"
    ratio = long["memory_bytes"]["grad_temp"] / short["memory_bytes"]["grad_temp"]
    assert ratio < 1.2, ratio
    g_plain, temp_plain = _plain_grad(1600)
    assert temp_plain > 4 * long["memory_bytes"]["grad_temp"]
    np.testing.assert_allclose([r["grad"] for r in long["gradient"]], g_plain, rtol=1e-9)


def test_batch_mesh_spans_every_device():
    mesh = execution.batch_mesh()
    assert mesh.devices.size == jax.device_count() and mesh.axis_names == ("batch",)
    x = execution.to_global(
        np.arange(4.0), jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    )
    np.testing.assert_array_equal(execution.to_host(jnp.sum(x)), 6.0)


def test_distributed_settings_from_the_environment(monkeypatch):
    """An unset or empty variable is left to JAX's auto-detection (None); a non-integer is
    one line naming the variable."""
    from sweeps.config import ConfigError

    monkeypatch.delenv("JAX_NUM_PROCESSES", raising=False)
    assert devices._env_int("JAX_NUM_PROCESSES") is None
    monkeypatch.setenv("JAX_NUM_PROCESSES", "")
    assert devices._env_int("JAX_NUM_PROCESSES") is None
    monkeypatch.setenv("JAX_NUM_PROCESSES", "4")
    assert devices._env_int("JAX_NUM_PROCESSES") == 4
    monkeypatch.setenv("JAX_NUM_PROCESSES", "four")
    with pytest.raises(ConfigError, match="JAX_NUM_PROCESSES = 'four'"):
        devices._env_int("JAX_NUM_PROCESSES")


def test_compile_once_times_the_compile_and_counts_one_trace():
    t0 = time.perf_counter()
    compiled, counter, seconds = execution.compile_once(
        lambda x: x * 2.0, (jnp.ones(3),), None, None, name="double"
    )
    elapsed = time.perf_counter() - t0
    assert counter.count == 1 and 0.0 <= seconds <= elapsed
    np.testing.assert_array_equal(compiled(jnp.ones(3)), 2.0 * np.ones(3))


def test_time_segments_and_chunk_size_bounds():
    """Segments: a whole divisor of the recorded blocks (not a bool, not 0, not 3 of 8);
    chunk size: at least 1 (1 itself allowed)."""
    from sweeps.config import ConfigError

    split = execution.TimeSplit(None, None, None, 8)
    for good in (1, 2, 8):
        assert execution.check_segments(split, good) == good
    for bad in (True, 0, 3, 2.0, 16):
        with pytest.raises(ConfigError, match="time segments"):
            execution.check_segments(split, bad)
    batch = {"x": np.zeros((5, 2))}
    n, n_dev, per_device, rows, chunks = execution._layout(batch, 1)
    assert (n, per_device, rows, chunks) == (5, 1, n_dev, -(-5 // n_dev))
    with pytest.raises(ConfigError, match="chunk_size"):
        execution._layout(batch, 0)


def test_release_locks_removes_only_this_process_locks(tmp_path, monkeypatch):
    """At exit a process removes the locks it holds; a lock file another process has
    since taken over (other pid) stays, and a vanished or unreadable one is skipped."""
    mine, taken, gone = (str(tmp_path / n) for n in ("mine.lock", "taken.lock", "gone.lock"))
    for path, pid in ((mine, os.getpid()), (taken, os.getpid() + 1)):
        with open(path, "w") as f:
            json.dump({"pid": pid, "host": "h", "start": 0.0}, f)
    monkeypatch.setattr(folders, "_held_locks", [mine, taken, gone])
    execution.release_locks()
    assert not os.path.exists(mine) and os.path.exists(taken) and not os.path.exists(gone)
    assert folders._held_locks == []


def test_git_revision_of_a_checkout(tmp_path):
    """A fresh repository: its commit and a clean tree, then dirty; no repository: None."""
    repo = str(tmp_path / "repo")
    os.makedirs(repo)
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", repo]
    try:
        subprocess.run(git[:-2] + ["init", "-q", repo], check=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("git is not available")
    with open(os.path.join(repo, "f"), "w") as f:
        f.write("a")
    subprocess.run(git + ["add", "f"], check=True)
    subprocess.run(git + ["commit", "-q", "-m", "c"], check=True)
    head = subprocess.run(
        git + ["rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert files._git_revision(repo) == {"commit": head, "dirty": False}
    with open(os.path.join(repo, "f"), "w") as f:
        f.write("b")
    assert files._git_revision(repo) == {"commit": head, "dirty": True}
    outside = str(tmp_path / "plain")
    os.makedirs(outside)
    assert files._git_revision(outside) is None


def test_lock_owner_and_a_lock_being_written(tmp_path):
    """A lock's owner is a dict with an integer pid, else None (unreadable). An unreadable
    lock younger than 5 s is taken as one being written (held); an older one is stale."""
    path = str(tmp_path / "x.lock")
    for text, want in (
        ("[1]", None),
        ('{"host": "h"}', None),
        ('{"pid": "7"}', None),
        ("garbage", None),
        ('{"pid": 7, "host": "h"}', {"pid": 7, "host": "h"}),
    ):
        with open(path, "w") as f:
            f.write(text)
        assert folders._owner(path) == want, text
    with open(path, "w") as f:
        f.write("garbage")
    assert folders._live_owner(path) == {"pid": "?", "host": "?"}
    old = time.time() - 10.0
    os.utime(path, (old, old))
    assert folders._live_owner(path) is None


def test_the_interrupt_line_says_what_was_kept():
    """Nothing, nothing computed yet, k of n units, or k units where the total is not
    known ahead (the ablation's tuned laws); naming the folder again keeps the count."""
    p = folders._Progress()
    assert p.interrupted_line() == "interrupted; nothing kept"
    resume = "resume with --resume out"
    p.note("out")
    assert p.interrupted_line() == f"interrupted; nothing computed kept yet; {resume}"
    p.note("out", 0, 3, "chunks")
    assert p.interrupted_line() == f"interrupted; 0 of 3 chunks kept; {resume}"
    p.note("out", 0, None, "tuned laws")
    assert p.interrupted_line() == f"interrupted; nothing computed kept yet; {resume}"
    p.note("out", 2, None, "tuned laws")
    p.note("out")
    assert p.interrupted_line() == f"interrupted; 2 tuned laws kept; {resume}"


def test_an_unreadable_lock_is_held_for_less_than_5_s(tmp_path, monkeypatch):
    """Exactly 5 s after its last write an unreadable lock is stale (the clock faked)."""
    path = tmp_path / "x.lock"
    path.write_text("garbage")
    os.utime(path, (1000.0, 1000.0))
    for now, held in ((1004.999, True), (1005.0, False)):
        monkeypatch.setattr(folders.time, "time", lambda now=now: now)
        assert (folders._live_owner(str(path)) is not None) is held, now


def test_a_parent_without_write_or_search_permission_is_refused(tmp_path, monkeypatch):
    """The output folder's nearest existing parent needs both write and search (execute)
    permission; lacking either is one line. os.access is faked: root is granted both."""
    real = os.access
    for missing in (os.W_OK, os.X_OK):
        monkeypatch.setattr(
            folders.os, "access", lambda p, mode, m=missing: not mode & m and real(p, mode)
        )
        with pytest.raises(execution.ConfigError, match="is not writable"):
            folders.check_out_dir(tmp_path / "new" / "out")
    monkeypatch.setattr(folders.os, "access", real)
    folders.check_out_dir(tmp_path / "new" / "out")


def test_the_multi_process_paths_are_taken_with_several_processes_only(monkeypatch):
    """One process places a host array with device_put and fetches with device_get; the
    assembly of several processes' parts (make_array_from_callback, process_allgather)
    is taken when there are several (their count faked; the calls recorded)."""
    from jax.experimental import multihost_utils

    calls = []
    monkeypatch.setattr(
        jax, "make_array_from_callback", lambda *a, **kw: calls.append("callback") or "assembled"
    )
    monkeypatch.setattr(
        multihost_utils, "process_allgather", lambda tree, tiled: calls.append("allgather") or tree
    )
    sharding = jax.sharding.NamedSharding(execution.batch_mesh(), jax.sharding.PartitionSpec())
    x = np.arange(4.0)
    np.testing.assert_array_equal(np.asarray(devices.to_global(x, sharding)), x)
    np.testing.assert_array_equal(devices.to_host({"a": jnp.arange(3.0)})["a"], np.arange(3.0))
    assert calls == []
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    assert devices.to_global(x, sharding) == "assembled"
    np.testing.assert_array_equal(devices.to_host({"a": np.arange(3.0)})["a"], np.arange(3.0))
    assert calls == ["callback", "allgather"]


def test_padding_a_full_chunk_returns_its_rows_unchanged():
    """A chunk already `n` rows long is passed on as it is (no copy); a short one repeats
    its last row."""
    x = np.arange(6.0).reshape(3, 2)
    assert devices.pad_rows({"x": x}, 3)["x"] is x
    np.testing.assert_array_equal(
        devices.pad_rows({"x": x}, 5)["x"], [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]]
    )


def test_an_index_from_before_time_segments_resumes(tmp_path):
    """An index without `n_segments` was written by whole-horizon runs: it resumes as
    n_segments = 1 (nothing recomputed)."""

    def fn(batch, shared):
        return {"y": batch["x"] + shared}

    batch = {"x": np.arange(4.0)}
    kw = dict(out_dir=str(tmp_path), chunk_size=2, study_id="t", shared=np.asarray(1.0), quiet=True)
    t0 = time.perf_counter()
    _, info = execution.run_chunks(fn, batch, **kw)
    elapsed = time.perf_counter() - t0
    assert 0.0 < info["run_s"] <= info["wall_s"] <= elapsed
    path = os.path.join(str(tmp_path), execution.CHUNK_DIR, execution.INDEX)
    with open(path) as f:
        index = json.load(f)
    assert index.pop("n_segments") == 1
    with open(path, "w") as f:
        json.dump(index, f)
    res, info = execution.run_chunks(fn, batch, **kw)
    assert info["chunks_run"] == 0 and info["chunks_done_before"] == 2
    np.testing.assert_array_equal(res["y"], np.arange(4.0) + 1.0)


def test_a_stale_lock_is_replaced_with_a_note_naming_its_process(tmp_path, capsys, monkeypatch):
    import platform

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    with open(tmp_path / folders.LOCK, "w") as f:
        json.dump({"pid": dead.pid, "host": platform.node(), "start": 1.0}, f)
    monkeypatch.setattr(folders, "_held_locks", [])
    path = execution.acquire_lock(str(tmp_path))
    assert (
        f"stale lock of process {dead.pid} (no longer running) replaced" in capsys.readouterr().err
    )
    assert folders._owner(path)["pid"] == os.getpid()
    execution.release_locks()
    assert not os.path.exists(path)


def test_progress_bar_only_when_not_quiet(tmp_path, capsys):
    def fn(batch, shared):
        return {"y": batch["x"] * shared}

    batch = {"x": np.arange(4.0)}
    for quiet, out in ((True, "q"), (False, "loud")):
        execution.run_chunks(
            fn,
            batch,
            out_dir=str(tmp_path / out),
            chunk_size=2,
            study_id="t",
            shared=np.asarray(1.0),
            quiet=quiet,
            desc="bar",
        )
        err = capsys.readouterr().err
        assert ("bar" in err and "chunk" in err) == (not quiet), (quiet, err)


def test_stop_on_exists(tmp_path):
    """--resume needs an existing folder; --out refuses a folder that holds a study."""
    from sweeps.config import ConfigError

    missing, afile, study = tmp_path / "missing", tmp_path / "afile", tmp_path / "study"
    afile.write_text("x")
    os.makedirs(study)
    with pytest.raises(ConfigError, match="no such folder"):
        execution.stop_on_exists(str(missing), resume=True)
    with pytest.raises(ConfigError, match="not a folder"):
        execution.stop_on_exists(str(afile), resume=True)
    execution.stop_on_exists(str(study), resume=True)
    execution.stop_on_exists(str(study), resume=False)  # empty: nothing to overwrite
    for marker in ("summary.json", "study.json"):
        (study / marker).write_text("{}")
        with pytest.raises(ConfigError, match="already holds a study"):
            execution.stop_on_exists(str(study), resume=False)
        execution.stop_on_exists(str(study), resume=True)
        (study / marker).unlink()


def test_a_resume_keeps_the_checksums_of_the_chunks_done_before(tmp_path):
    """Chunk 1's file lost: the resume recomputes it, and the index it writes still holds
    every chunk's SHA-256 (those done before included), equal to the files'."""

    def fn(batch, shared):
        return {"y": batch["x"] * shared}

    batch = {"x": np.arange(6.0)}
    kw = dict(out_dir=str(tmp_path), chunk_size=2, study_id="t", shared=np.asarray(3.0), quiet=True)
    execution.run_chunks(fn, batch, **kw)
    os.remove(ledger.chunk_path(str(tmp_path), 1))
    _, info = execution.run_chunks(fn, batch, **kw)
    assert info["chunks_run"] == 1 and info["chunks_done_before"] == 2
    with open(os.path.join(str(tmp_path), execution.CHUNK_DIR, execution.INDEX)) as f:
        sums = json.load(f)["sha256"]
    assert sums == {
        ledger.chunk_name(i): execution.sha256_file(ledger.chunk_path(str(tmp_path), i))
        for i in range(3)
    }
