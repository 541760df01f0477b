"""`python -m sweeps scenarios`: every bad scenario key stops with one line naming it, before
a file is written or anything compiled; randomised inertia stays physical or is refused;
the suite end to end (slow): one trace per compiled function, tables, resume."""

import json
import os

import jax
import numpy as np
import pytest

from plants_jax import events
from sweeps import cli, scenarios
from sweeps.config import packaged

FW = str(packaged("scenarios_fwmav.toml"))
HX = str(packaged("scenarios_hexacopter.toml"))
C = "scenarios.classes"


def _argv(conf, *sets, extra=()):
    return [
        "scenarios",
        "--config",
        conf,
        "--out",
        "out",
        "--quiet",
        "--no-plots",
        *extra,
        *[a for s in sets for a in ("--set", s)],
    ]


CASES = [
    (
        "unknown-field",
        _argv(FW, f"{C}.randomised.randomise.wingspan=[0.9, 1.1]"),
        "randomise.wingspan",
    ),
    ("factor-zero", _argv(FW, f"{C}.randomised.randomise.mass=[0.0, 0.0]"), "randomise.mass"),
    (
        "triangle-fwmav",
        _argv(FW, f"{C}.randomised.randomise.inertia_zz=[1.05, 1.2]"),
        "randomise.inertia_zz",
    ),
    (
        "triangle-hexa",
        _argv(HX, f"{C}.randomised.randomise.inertia_zz=[1.1, 1.2]"),
        "randomise.inertia_zz",
    ),
    (
        "abs-vector",
        _argv(HX, f"{C}.randomised.randomise_abs.inertia_body=[0.03, 0.04]"),
        "randomise_abs.inertia_body",
    ),
    (
        "efficiency",
        _argv(FW, f"{C}.wing_fault.fault_efficiency=[50.0, 120.0]"),
        "wing_fault.fault_efficiency",
    ),
    ("actuator", _argv(FW, f"{C}.wing_fault.fault_actuator=4"), "wing_fault.fault_actuator"),
    ("latency-neg", _argv(FW, f"{C}.latency.latency=-1"), "latency.latency"),
    ("latency-frac", _argv(FW, f"{C}.latency.latency=1.5"), "latency.latency"),
    ("dropout-rate", _argv(FW, f"{C}.dropout.dropout_rate=2.0"), "dropout.dropout_rate"),
    ("dropout-length", _argv(FW, f"{C}.dropout.dropout_length=0.5"), "dropout.dropout_length"),
    ("noise-width", _argv(HX, f"{C}.noise.noise_std=[0.1, 0.1]"), "noise.noise_std"),
    ("rate-neg", _argv(FW, f"{C}.rate_limit.rate_limit=[-1.0]"), "rate_limit.rate_limit"),
    ("payload-neg", _argv(FW, f"{C}.payload.payload_mass=[-0.01, 0.0]"), "payload.payload_mass"),
    ("unknown-key", _argv(FW, f"{C}.payload.payload_w=[0.0, 0.0]"), "payload.payload_w"),
    ("event-late", _argv(FW, "scenarios.event_time=40.0"), "scenarios.event_time"),
    ("seeds", _argv(FW, "scenarios.seeds=0"), "scenarios.seeds"),
    ("band", _argv(HX, "scenarios.band=[0.1, 2.0]"), "scenarios.band"),
    ("plant-flag", _argv(FW, extra=("--plant", "hexacopter")), "experiment.plant"),
]


@pytest.mark.parametrize("argv,field", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_scenario_key_is_one_line_before_anything_runs(
    argv, field, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    jits = []
    real = jax.jit
    monkeypatch.setattr(jax, "jit", lambda *a, **k: jits.append(1) or real(*a, **k))
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and field in err[0], err
    assert "Traceback" not in err[0]
    assert not os.path.exists(tmp_path / "out") and not jits


def test_randomised_inertia_is_positive_definite_and_meets_the_triangle_inequalities():
    """Every accepted draw of the packaged suites: principal inertia > 0 and
    I_a + I_b >= I_c (the hexacopter's RotorS figures already break Izz <= Ixx + Iyy: its
    draws may break it no further)."""
    from sweeps import config

    for conf in (FW, HX):
        cfg = config.merge(scenarios.SCHEMA, config.read_toml(conf))
        cfg["scenarios"]["seeds"] = 50
        plan = scenarios.prepare(cfg)
        pp = plan["base"].plant_params
        plant = plan["base"].plant
        nominal = max(0.0, events.triangle_defect(events.principal_inertia(plant, pp)))
        for ev in plan["events"]:
            s = ev.plant.scale
            for i in range(50):
                row = type(pp)(*[np.asarray(p) * np.asarray(f)[i] for p, f in zip(pp, s)])
                inertia = events.principal_inertia(plant, row)
                assert np.all(inertia > 0)
                assert events.triangle_defect(inertia) <= nominal + 1e-6


@pytest.mark.slow
def test_suite_end_to_end_one_trace_each_and_resume(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = [
        "scenarios",
        "--plant",
        "fwmav",
        "--out",
        "o",
        "--quiet",
        "--set",
        "experiment.horizon=4.0",
        "--set",
        "scenarios.event_time=2.0",
        "--set",
        "scenarios.window=1.0",
        "--set",
        "scenarios.seeds=3",
        "--set",
        'scenarios.controllers=["pid", "g"]',
        "--chunk-size",
        "8",
    ]
    assert cli.main(argv) == 0
    s = json.load(open("o/summary.json"))
    assert s["run"]["traces"] == {"start": 1, "advance": 1, "finish": 1}
    assert s["results"]["classes"][0] == "nominal" and len(s["results"]["classes"]) == 9
    for f in ("results.csv", "stats.csv", "table.md", "plots/class_wing_fault.png"):
        assert os.path.exists(os.path.join("o", f)), f
    table = open("o/table.md").read()
    assert "| wing_fault | G-controller |" in table and "wall" in table
    before = s["results"]["stats"]
    assert cli.main(["scenarios", "--resume", "o", "--quiet"]) == 0
    again = json.load(open("o/summary.json"))
    assert again["results"]["stats"] == before and again["run"]["resumed"]
    assert again["run"]["chunks"]["chunks_run"] == 0


GRID = """
[experiment]
plant = "fwmav"
horizon = 2.0
record_every = 5
[pid.params]
kp = 0.85866
ki = 6.35479
kd = 0.668592
[grid]
controller = "pid"
references = ["const10"]
seeds = 1
[[grid.axes]]
path = "events.fault_t"
values = [1.0]
[[grid.axes]]
path = "events.fault_gain[0]"
values = [0.5, 1.0]
[[grid.axes]]
path = "sensing.latency"
values = [0.0, 3.0]
[execution]
chunk_size = 4
[output]
plots = false
"""


@pytest.mark.parametrize(
    "value,field", [("[0.0, 1.5]", "sensing.latency"), ("[1.2]", "events.fault_gain[0]")]
)
def test_grid_scenario_path_bad_value_is_one_line(value, field, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    text = (
        GRID.replace("values = [0.0, 3.0]", f"values = {value}")
        if "latency" in field
        else GRID.replace("values = [0.5, 1.0]", f"values = {value}")
    )
    (tmp_path / "g.toml").write_text(text)
    assert cli.main(["grid", "--config", "g.toml", "--out", "o", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0], err
    assert not os.path.exists(tmp_path / "o")


def test_grid_sweeps_scenario_params_in_one_compile(tmp_path, monkeypatch):
    """events.* and sensing.* paths: the grid's runs carry scenario events; a weaker wing
    and a later sample change the run, one trace per compiled function."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "g.toml").write_text(GRID)
    assert cli.main(["grid", "--config", "g.toml", "--out", "o", "--quiet"]) == 0
    s = json.load(open("o/summary.json"))
    assert s["run"]["traces"] == {"start": 1, "advance": 1, "finish": 1}
    import csv

    rows = list(csv.DictReader(open("o/results.csv")))
    assert len(rows) == 4
    rmse = {
        (float(r["events.fault_gain[0]"]), float(r["sensing.latency"])): float(r["rmse"])
        for r in rows
    }
    assert rmse[(0.5, 0.0)] != rmse[(1.0, 0.0)] and rmse[(1.0, 3.0)] != rmse[(1.0, 0.0)]
