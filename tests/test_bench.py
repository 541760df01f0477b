"""Smoke test of `python -m sweeps bench` on tiny sizes: the rows, ratios and JSON it writes."""

import json

import jax
import pytest

from sweeps import bench, bench_timing
from sweeps.bench_workloads import Workload
from sweeps.cli import main


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    path = tmp_path_factory.mktemp("bench") / "bench.json"
    rc = main(
        [
            "bench",
            "--quick",
            "--only",
            "update,reference,numba",
            "--batches",
            "1,2",
            "--steps",
            "12",
            "--repeats",
            "1",
            "--quiet",
            "--json",
            str(path),
        ]
    )
    assert rc == 0
    return json.loads(path.read_text())


def test_rows_cover_the_quick_subset(result):
    keys = {(r["group"], r["batch"], r["g_mode"], r.get("workload")) for r in result["rows"]}
    assert ("update", 1, "global", None) in keys and ("update", 2, "local", None) in keys
    assert ("reference", 0, "global", "update") in keys
    assert ("reference", 0, "global", "fwmav_averaged") in keys  # the NumPy closed loop
    for r in result["rows"]:
        assert r["traj_steps_per_s"] > 0 and r["run_s"] > 0 and r["steps"] == 12
        assert r["traj_steps_per_s"] == pytest.approx(max(r["batch"], 1) * 12 / r["run_s"])


def test_jax_rows_carry_compile_memory_flops_and_ratios(result):
    upd = [r for r in result["rows"] if r["group"] == "update"]
    for r in upd:
        assert r["compile_s"] > 0 and r["peak_bytes"] > 0
        assert r["flops_per_traj_step"] > 0 and 0 < r["fraction_of_peak"] < 1
        assert r["vs_reference"] > 0
    glob = {r["batch"]: r for r in upd if r["g_mode"] == "global"}
    assert glob[1]["vs_batch1"] == 1.0
    assert glob[2]["vs_batch1"] == pytest.approx(
        glob[2]["traj_steps_per_s"] / glob[1]["traj_steps_per_s"]
    )
    assert result["machine_peak"]["peak_flops_f32"] > 0
    assert "| workload |" in result["table_md"] and result["versions"]["jax"]


def test_numba_peer_rows_and_ratios(result):
    """With numba: one-trajectory and prange rows beside ours, ratios of the same run."""
    pytest.importorskip("numba")
    nb = [r for r in result["rows"] if r["group"] == "numba"]
    serial = [r for r in nb if not r["parallel"]]
    par = {r["threads"]: r for r in nb if r["parallel"]}
    assert len(serial) == 1 and serial[0]["batch"] == 0 and serial[0]["dtype"] == "float64"
    assert set(par) == {1, 2} and all(r["batch"] == 2 for r in par.values())
    for r in nb:
        assert r["traj_steps_per_s"] > 0 and r["cpu_traj_steps_per_s"] > 0 and r["load_1m"] >= 0
        assert r["vs_reference"] > 0
    ours = next(
        r
        for r in result["rows"]
        if r["group"] == "update" and r["batch"] == 2 and r["g_mode"] == "global"
    )
    for t in (1, 2):
        assert ours[f"vs_numba_{t}t"] == pytest.approx(
            ours["traj_steps_per_s"] / par[t]["traj_steps_per_s"]
        )
        assert ours[f"vs_numba_{t}t_cpu"] == pytest.approx(
            ours["cpu_traj_steps_per_s"] / par[t]["cpu_traj_steps_per_s"]
        )
    assert "Numba: update, prange 2 thr" in result["table_md"]


def test_bucketed_update_row_runs_at_the_smallest_bucket_that_holds_its_rules(result):
    bk = [r for r in result["rows"] if r.get("buckets")]
    assert len(bk) == 1 and bk[0]["capacity"] == 16 and bk[0]["ran_at"] == 8
    assert bk[0]["buckets_left"] == [] and bk[0]["batch"] == 2
    assert "| update, buckets | 2 | 16 (ran at 8) |" in result["table_md"]


def test_bucketed_update_moves_up_past_a_bucket_that_overflowed(monkeypatch):
    """A one-slot bucket overflows on the scripted signal: the row runs at the next one,
    and its timed call includes the failed bucket."""
    from sweeps import bench_workloads

    monkeypatch.setattr(bench_workloads.capacity_buckets, "ladder", lambda c: (1, c))
    m = bench_workloads.bench_update(Workload("update", 2, 16, "global", buckets=True), 200, 1)
    assert m["ran_at"] == 16 and m["buckets_left"] == [1]
    assert m["rules_final_mean"] > 1


def test_machine_peak_is_cores_lanes_fma_clock():
    p = bench_timing.machine_peak()
    assert p["peak_flops_f32"] == pytest.approx(
        p["cores"] * p["simd_lanes_f32"] * p["flops_per_lane_cycle"] * p["clock_hz"]
    )


@pytest.mark.parametrize("argv", [["--only", "nope"], ["--batches", "0"], ["--steps", "1"]])
def test_bad_arguments_exit_2(argv, capsys):
    assert main(["bench", "--quiet", *argv]) == 2
    assert capsys.readouterr().err.count("\n") == 1


class _Clock:
    """A stand-in for the `time` module: each call returns the next scripted reading."""

    def __init__(self, wall, cpu):
        self._wall, self._cpu = iter(wall), iter(cpu)

    def perf_counter(self):
        return next(self._wall)

    def process_time(self):
        return next(self._cpu)


def test_median_time_takes_the_median_of_scripted_clock_readings(monkeypatch):
    # three calls lasting 1, 3, 2 s of wall time and 2, 6, 4 s of CPU time
    monkeypatch.setattr(bench_timing, "time", _Clock([0, 1, 10, 13, 20, 22], [0, 2, 5, 11, 20, 24]))
    calls = []
    med, runs, cpu = bench_timing.median_time(lambda: calls.append(1), 3)
    assert (med, runs, cpu, len(calls)) == (2, [1, 3, 2], 4, 3)


def test_row_arithmetic_on_a_hand_built_measurement():
    """Throughputs, µs per step and the FLOP share, by hand for B = 4, 100 steps, 0.5 s."""
    m = dict(
        compile_s=1.0,
        compile_cpu_s=1.5,
        run_s=0.5,
        runs_s=[0.5, 0.4, 0.6],
        run_cpu_s=1.0,
        flops=2000.0,
        bytes=800.0,
        peak_bytes=64,
    )
    peak = {"peak_flops_f32": 1e6, "peak_flops_f64": 5e5}
    r = bench._row(Workload("update", 4), 100, m, peak)
    dev = r["devices"]
    assert dev == (jax.device_count() if 4 % jax.device_count() == 0 else 1)
    assert r["traj_steps_per_s"] == pytest.approx(800.0)  # 4 * 100 / 0.5
    assert r["cpu_traj_steps_per_s"] == pytest.approx(400.0)  # 4 * 100 / 1.0
    assert r["best_traj_steps_per_s"] == pytest.approx(1000.0)  # 4 * 100 / 0.4
    assert r["us_per_traj_step"] == pytest.approx(1250.0)
    assert r["flops_per_traj_step"] == pytest.approx(500.0 * dev)  # 2000 per device / 4
    x64 = jax.config.jax_enable_x64  # the float64 peak is half
    assert r["dtype"] == ("float64" if x64 else "float32")
    assert r["fraction_of_peak"] == pytest.approx((0.8 if x64 else 0.4) * dev)  # 500*800/peak
    assert r["bytes_per_traj_step"] == pytest.approx(200.0 * dev)
    ref = bench._row(Workload("reference", 0), 100, m, peak)  # one trajectory, float64
    assert ref["dtype"] == "float64" and ref["traj_steps_per_s"] == pytest.approx(200.0)
    assert ref["fraction_of_peak"] == pytest.approx(2000.0 * 200.0 / 5e5)


def test_ratios_pair_rows_of_the_same_workload_capacity_and_mode():
    def row(group, batch, tps, cpu=None, g_mode="global", **kw):
        return dict(
            group=group,
            batch=batch,
            capacity=16,
            g_mode=g_mode,
            traj_steps_per_s=tps,
            cpu_traj_steps_per_s=cpu or tps,
            **kw,
        )

    rows = [
        row("reference", 0, 1000.0, workload="update"),
        row("reference", 0, 250.0, g_mode="local", workload="update"),
        row("update", 1, 500.0),
        row("update", 2, 800.0, cpu=400.0),
        row("update", 2, 2000.0, g_mode="local"),
        row("numba", 2, 400.0, cpu=200.0, workload="update", parallel=True, threads=1),
        row("numba", 2, 1600.0, cpu=800.0, workload="update", parallel=True, threads=2),
    ]
    bench._ratios(rows)
    ref, _, b1, b2, loc, n1, n2 = rows
    assert "vs_reference" not in ref
    assert (b1["vs_reference"], b2["vs_reference"], loc["vs_reference"]) == (0.5, 0.8, 8.0)
    assert (b1["vs_batch1"], b2["vs_batch1"]) == (1.0, 1.6) and "vs_batch1" not in loc
    assert (b2["vs_numba_1t"], b2["vs_numba_2t"]) == (2.0, 0.5)
    assert (b2["vs_numba_1t_cpu"], b2["vs_numba_2t_cpu"]) == (2.0, 0.5)
    assert "vs_numba_1t" not in b1 and "vs_numba_2t" not in loc  # no peer at B=1 / local
    assert n2["vs_reference"] == 1.6
