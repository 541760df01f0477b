"""Time segments: the loop's start/advance/finish == simulate, a segmented study == the same
study in one piece, and a study killed inside a chunk resumes to identical files."""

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

import gcjax
from gcjax import loop, references
import plants_jax
from plants_jax import fwmav, small, wind
from plants_jax.altitude_references import REFERENCES as ALT_REFS
from study_files import same_chunks, same_tables, summary
from sweeps import chunk_loop, cli, execution, ledger

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "tests", "data")
PID_GRID = os.path.join(DATA, "grid_pid_small.toml")  # 2 s at dt = 0.01: 200 blocks
SEG = "execution.time_chunk=0.5"  # 4 segments of 50 blocks


# --------------------------------------------------------------------------- the loop


def _scenarios(n_ch=1):
    refs = ["sq01_a1", "sine1", "step_5_10"]
    winds = [
        wind.none(),
        wind.gust(amplitude=2.0, direction=(0, 0, 1), start=0.5),
        wind.dryden("light"),
    ]
    return loop.stack(
        [
            loop.Scenario(
                loop.stack([references.make_reference(r, ALT_REFS)] * n_ch),
                w,
                jax.random.PRNGKey(i),
                jnp.full((n_ch,), 0.01 * i),
            )
            for i, (r, w) in enumerate(zip(refs, winds))
        ]
    )


def _small_g():
    plant = small.vertical_mass()
    spec = gcjax.GSpec(capacity=4)
    gp = loop.stack(
        [
            gcjax.make_params(
                spec,
                dt=plant.dt,
                z_scale=(10.0, 10.0),
                u_arc_max=2.0,
                alpha_init=(0.3, 0.3, 0.1),
                alpha_max=(2.0, 2.0, 2.0),
                gamma=(0.01, 0.01, 0.0),
            )
        ]
    )
    sim = loop.build_simulate(
        plant,
        gcjax.g_controller(spec),
        physics=plants_jax.physics,
        horizon_steps=300,
        dt=plant.dt,
        record_every=3,
    )
    return sim, plant.make_params(), gp


def _fwmav_g():
    plant = fwmav.fwmav("averaged", "hold", n_phase=4)  # coarse quadrature: a faster compile
    spec = gcjax.GSpec(capacity=4, features=("e", "edot"))
    gp = loop.stack(
        [
            gcjax.make_params(
                spec,
                dt=plant.dt,
                z_scale=(10.0, 5.0),
                u_arc_max=1.5,
                alpha_init=(1.0, 0.7, 6.0),
                alpha_max=(10.0, 10.0, 10.0),
                gamma=(0.01, 0.01, 0.01),
            )
        ]
    )
    sim = loop.build_simulate(
        plant,
        gcjax.g_controller(spec),
        physics=plants_jax.physics,
        horizon_steps=100,
        dt=plant.dt,
        record_every=5,
    )
    return sim, plant.make_params(), gp


def _leaves(trace):
    return jax.tree_util.tree_leaves_with_path(trace)


def _assert_same(a, b, exact=True):
    for (path, x), y in zip(_leaves(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype, jax.tree_util.keystr(path)
        if exact:
            np.testing.assert_array_equal(x, y, err_msg=jax.tree_util.keystr(path))
        else:
            np.testing.assert_allclose(
                x.astype(float),
                y.astype(float),
                rtol=1e-12,
                atol=1e-14,
                err_msg=jax.tree_util.keystr(path),
            )


def _segmented(sim, pp, gp, sc, sizes, axis):
    """start + advance(sizes[0]) + advance(sizes[1]) + ... + finish, each its own jit."""
    vm = (lambda f, ax: jax.vmap(f, in_axes=ax)) if axis else (lambda f, ax: f)
    carry = jax.jit(vm(sim.start, (None, None, 0)))(pp, gp, sc)
    parts = []
    for n in sizes:
        adv = jax.jit(vm(lambda c, p, q, s, n=n: sim.advance(c, p, q, s, n), (0, None, None, 0)))
        carry, rec = adv(carry, pp, gp, sc)
        parts.append(rec)
    records = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=axis), *parts)
    return jax.jit(vm(sim.finish, (0, 0)))(carry, records)


def test_one_run_in_segments_equals_simulate_exactly():
    sim, pp, gp = _small_g()
    sc = jax.tree_util.tree_map(lambda x: x[2], _scenarios())  # turbulence + noise
    assert sim.n_blocks == 100
    _assert_same(jax.jit(sim)(pp, gp, sc), _segmented(sim, pp, gp, sc, [50, 50], axis=0))


def test_vmapped_segments_equal_the_batched_stages_exactly():
    """Vmapped, each carry leaf is per row once it crosses a jit boundary; `vmap(simulate)`
    keeps leaves no row changes (the step count k, the G-controller's error-trend count)
    as one shared scalar, and XLA's code for a scalar and for a per-row vector may round
    differently (a last-bit difference in the final error-trend statistics). Segments
    therefore equal exactly the same stages vmapped one by one inside ONE jit (what the
    studies run, segmented or not), and `vmap(simulate)` to rounding (next test)."""
    sim, pp, gp = _small_g()
    sc = _scenarios()
    n = sim.n_blocks
    seg = _segmented(sim, pp, gp, sc, [n // 2, n // 2], axis=1)

    def stages(p, q, s):
        c = jax.vmap(sim.start, in_axes=(None, None, 0))(p, q, s)
        c, r = jax.vmap(lambda c, s: sim.advance(c, p, q, s, n))(c, s)
        return jax.vmap(sim.finish)(c, r)

    _assert_same(jax.jit(stages)(pp, gp, sc), seg)


def test_vmapped_segments_on_the_fwmav_equal_simulate():
    sim, pp, gp = _fwmav_g()
    sc = _scenarios()
    seg = _segmented(sim, pp, gp, sc, [10, 10], axis=1)
    whole = jax.jit(jax.vmap(sim, in_axes=(None, None, 0)))(pp, gp, sc)
    # to rounding only: the shared step count of vmap(simulate) (above) moves the last
    # bit of a few samples of the gust run
    _assert_same(whole, seg, exact=False)


def test_advance_needs_a_positive_block_count():
    sim, pp, gp = _small_g()
    for bad in (0, 2.0):
        with pytest.raises(ValueError, match="n_blocks"):  # checked before tracing
            sim.advance(None, pp, gp, None, bad)


# --------------------------------------------------------------------------- run_chunks


def _toy_split():
    """A running sum over time as a TimeSplit: carry = the sum, one record per block."""

    def start(batch, shared):
        return {"s": jnp.zeros_like(batch["x"]), "k": jnp.zeros(batch["x"].shape, jnp.int32)}

    def advance(carry, batch, shared, n_blocks):
        def body(c, _):
            s = c["s"] + batch["x"] * shared + c["k"].astype(batch["x"].dtype)
            c = {"s": s, "k": c["k"] + 1}
            return c, s

        carry, rec = jax.lax.scan(body, carry, None, length=n_blocks)
        return carry, {"s": jnp.moveaxis(rec, 0, 1)}

    def finish(carry, records, batch, shared):
        return {
            "final": carry["s"],
            "mean": records["s"].mean(axis=1),
            "first": records["s"][:, 0],
            "n": carry["k"],
        }

    return execution.TimeSplit(start, advance, finish, 12)


_BATCH = {"x": np.arange(7.0)}


def _toy(out, segments, **kw):
    return execution.run_chunks(
        _toy_split(),
        _BATCH,
        out_dir=str(out),
        chunk_size=3,
        study_id="toy",
        shared=np.asarray(2.0),
        quiet=True,
        time_segments=segments,
        **kw,
    )


def test_run_chunks_segments_equal_whole_and_trace_each_stage_once(tmp_path):
    whole, info1 = _toy(tmp_path / "whole", 1)
    assert info1["traces_by_fn"] == {"start": 1, "advance": 1, "finish": 1}
    seg, info4 = _toy(tmp_path / "seg", 4)
    assert info4["traces_by_fn"] == {"start": 1, "advance": 1, "finish": 1}
    assert (info4["n_segments"], info4["blocks_per_segment"], info4["segments_run"]) == (4, 3, 12)
    assert 0.0 < info4["run_s"] <= info4["wall_s"]
    assert whole.keys() == seg.keys()
    for k in whole:
        np.testing.assert_array_equal(whole[k], seg[k], err_msg=k)
    np.testing.assert_array_equal(seg["n"], 12)
    # the segment files are gone once their chunk is written
    assert sorted(os.listdir(tmp_path / "seg" / "chunks")) == [
        "chunk_00000.npz",
        "chunk_00001.npz",
        "chunk_00002.npz",
        "index.json",
    ]


@pytest.mark.parametrize("kept", (1, 2, 3))
def test_run_chunks_resumes_inside_a_chunk(tmp_path, monkeypatch, kept):
    """Killed in chunk 1 after `kept` of its 4 segments: the resume continues from the
    last one kept (its carry) with every kept segment's records."""
    ref, _ = _toy(tmp_path / "ref", 4)
    out = tmp_path / "crash"
    calls = {"n": 0}
    save = ledger.save_segment

    def crash(*args):
        if calls["n"] == 4 + kept:  # chunk 0's four, then chunk 1's
            raise KeyboardInterrupt
        calls["n"] += 1
        save(*args)

    monkeypatch.setattr(ledger, "save_segment", crash)
    with pytest.raises(KeyboardInterrupt):
        _toy(out, 4)
    monkeypatch.setattr(ledger, "save_segment", save)
    index = json.load(open(out / "chunks" / "index.json"))
    assert index["done"] == [0] and index["segments"] == {"1": kept}
    res, info = _toy(out, 4)
    assert info["chunks_done_before"] == 1 and info["segments_done_before"] == 4 + kept
    assert info["segments_done_before"] + info["segments_run"] == 12
    for k in ref:
        np.testing.assert_array_equal(ref[k], res[k], err_msg=k)
    # the index keeps every chunk's checksum, the one done before the crash included
    sums = json.load(open(out / "chunks" / "index.json"))["sha256"]
    assert sums == {
        ledger.chunk_name(i): execution.sha256_file(ledger.chunk_path(str(out), i))
        for i in range(3)
    }
    # finished: a resume runs and compiles nothing
    _, info = _toy(out, 4)
    assert info["segments_run"] == 0 and info["compile_s"] == info["run_s"] == 0.0
    with pytest.raises(execution.ConfigError, match="n_segments") as exc:
        _toy(out, 2)
    assert len(str(exc.value).splitlines()) == 1
    with pytest.raises(execution.ConfigError, match="time segments = 5"):
        _toy(tmp_path / "bad", 5)


# --------------------------------------------------------------------------- studies


def _same_files(a, b, tables):
    same_tables(a, b, tables)
    same_chunks(a, b)


@pytest.fixture(scope="module")
def whole_grid(tmp_path_factory):
    """The PID grid with each run's horizon in one piece."""
    out = str(tmp_path_factory.mktemp("tgrid") / "whole")
    assert cli.main(["grid", "--config", PID_GRID, "--out", out, "--quiet"]) == 0
    return out


def test_segmented_montecarlo_equals_whole(tmp_path):
    mc = os.path.join(DATA, "mc_small.toml")  # 3 s, record_every 2: 150 blocks
    args = ["--config", mc, "--quiet", "--no-plots", "--set", 'montecarlo.controllers=["pid"]']
    a, b = str(tmp_path / "whole"), str(tmp_path / "seg")
    assert cli.main(["montecarlo", *args, "--out", a]) == 0
    assert cli.main(["montecarlo", *args, "--out", b, "--set", "execution.time_chunk=1.0"]) == 0
    assert summary(b)["run"]["chunks"]["n_segments"] == 3
    _same_files(a, b, ("results.csv", "stats.csv"))


def test_killed_inside_a_chunk_resumes_to_identical_files(whole_grid, tmp_path):
    out = str(tmp_path / "killed")
    index = os.path.join(out, "chunks", "index.json")
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sweeps",
            "grid",
            "--config",
            PID_GRID,
            "--out",
            out,
            "--quiet",
            "--set",
            SEG,
            "--segment-delay",
            "0.3",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    t0 = time.time()
    try:
        while time.time() - t0 < 240 and proc.poll() is None:
            if os.path.exists(index):
                seen = json.load(open(index))
                if seen.get("done") and any(v >= 2 for v in seen.get("segments", {}).values()):
                    break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    seen = json.load(open(index))
    partial = sum(seen["segments"].values())
    assert 1 <= len(seen["done"]) < 5 and partial >= 2, seen
    assert not os.path.exists(os.path.join(out, "results.csv"))
    assert cli.main(["grid", "--resume", out, "--quiet"]) == 0
    s = summary(out)
    assert s["run"]["traces"] == {"start": 1, "advance": 1, "finish": 1}
    ch = s["run"]["chunks"]
    assert (ch["n_segments"], ch["blocks_per_segment"]) == (4, 50)
    assert ch["segments_done_before"] == 4 * len(seen["done"]) + partial
    assert ch["segments_done_before"] + ch["segments_run"] == 4 * ch["n_chunks"]
    # killed, resumed and segmented: the files of the same study run whole and uninterrupted
    _same_files(whole_grid, out, ("results.csv", "points.csv"))
    assert s["results"] == summary(whole_grid)["results"]
    assert not [f for f in os.listdir(os.path.join(out, "chunks")) if ".seg_" in f]


@pytest.mark.parametrize("value", ["0.005", "0.375", "0.3", "-1.0", "3.0"])
def test_bad_time_chunk_exits_2_with_one_line(tmp_path, capsys, value):
    rc = cli.main(
        [
            "grid",
            "--config",
            PID_GRID,
            "--out",
            str(tmp_path / "bad"),
            "--quiet",
            "--set",
            f"execution.time_chunk={value}",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "execution.time_chunk" in err[0], err


def test_gradient_study_has_no_time_chunk(tmp_path, capsys):
    rc = cli.main(
        [
            "grad",
            "--config",
            os.path.join(DATA, "grad_pid_small.toml"),
            "--out",
            str(tmp_path / "g"),
            "--quiet",
            "--set",
            "execution.time_chunk=1.0",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "time_chunk" in err[0], err


def test_segmented_progress_bar_only_when_not_quiet(tmp_path, capsys):
    for quiet in (True, False):
        execution.run_chunks(
            _toy_split(),
            _BATCH,
            out_dir=str(tmp_path / str(quiet)),
            chunk_size=3,
            study_id="toy",
            shared=np.asarray(2.0),
            quiet=quiet,
            time_segments=4,
            desc="segbar",
        )
        err = capsys.readouterr().err
        assert ("segbar" in err and "seg" in err) == (not quiet), (quiet, err)


def test_the_progress_bar_counts_segments_and_rates_whole_runs(tmp_path, capsys):
    """With 3 chunks of 4 segments the bar runs to 12/12 (resumed: from what was kept);
    its rate counts a run once, over all its segments."""
    execution.run_chunks(
        _toy_split(),
        _BATCH,
        out_dir=str(tmp_path / "bar"),
        chunk_size=3,
        study_id="toy",
        shared=np.asarray(2.0),
        quiet=False,
        time_segments=4,
        desc="toybar",
    )
    err = capsys.readouterr().err
    assert "12/12" in err and "runs_per_s=" in err
    assert chunk_loop.runs_per_second(8, 3, 4, 2.0) == 3.0  # 2 chunks of 3 rows in 2 s
    assert chunk_loop.runs_per_second(1, 3, 1, 0.0) == 3e9  # no time yet: bounded
