"""Smoke test of `python -m sweeps bench` on tiny sizes: the rows, ratios and JSON it writes."""
import json

import pytest

from sweeps import bench
from sweeps.cli import main


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    path = tmp_path_factory.mktemp("bench") / "bench.json"
    rc = main(["bench", "--quick", "--only", "update,reference,numba", "--batches", "1,2",
               "--steps", "12", "--repeats", "1", "--quiet", "--json", str(path)])
    assert rc == 0
    return json.loads(path.read_text())


def test_rows_cover_the_quick_subset(result):
    keys = {(r["group"], r["batch"], r["g_mode"], r.get("workload")) for r in result["rows"]}
    assert ("update", 1, "global", None) in keys and ("update", 2, "local", None) in keys
    assert ("reference", 0, "global", "update") in keys
    assert ("reference", 0, "global", "fwmav_averaged") in keys      # the NumPy closed loop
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
        glob[2]["traj_steps_per_s"] / glob[1]["traj_steps_per_s"])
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
    ours = next(r for r in result["rows"] if r["group"] == "update" and r["batch"] == 2
                and r["g_mode"] == "global")
    for t in (1, 2):
        assert ours[f"vs_numba_{t}t"] == pytest.approx(
            ours["traj_steps_per_s"] / par[t]["traj_steps_per_s"])
        assert ours[f"vs_numba_{t}t_cpu"] == pytest.approx(
            ours["cpu_traj_steps_per_s"] / par[t]["cpu_traj_steps_per_s"])
    assert "Numba: update, prange 2 thr" in result["table_md"]


def test_machine_peak_is_cores_lanes_fma_clock():
    p = bench.machine_peak()
    assert p["peak_flops_f32"] == pytest.approx(
        p["cores"] * p["simd_lanes_f32"] * p["flops_per_lane_cycle"] * p["clock_hz"])


@pytest.mark.parametrize("argv", [["--only", "nope"], ["--batches", "0"], ["--steps", "1"]])
def test_bad_arguments_exit_2(argv, capsys):
    assert main(["bench", "--quiet", *argv]) == 2
    assert capsys.readouterr().err.count("\n") == 1
