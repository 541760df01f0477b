"""`python -m sweeps tune-gamma`: bad input is one line before anything runs; a tiny run
prints one γ per loop, a point of the first grid, with its cost."""

import re

import numpy as np
import pytest

from sweeps import cli
from sweeps.config import packaged


@pytest.mark.parametrize(
    "args, field",
    [
        (["--range", "1", "0.1"], "--range"),
        (["--range", "0", "1"], "--range"),
        (["--set", "tune.points=0"], "tune.points"),
        (["--set", "tune.references=[]"], "tune.references"),
        (["--plant", "hexacopter"], "experiment.plant"),
    ],
)
def test_bad_input_is_one_line(args, field, capsys):
    rc = cli.main(["tune-gamma", "--config", str(packaged("paper_fwmav.toml")), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and field in err[0], err


def test_tiny_run_prints_a_grid_point_per_loop(capsys):
    rc = cli.main(
        [
            "tune-gamma",
            "--plant",
            "fwmav",
            "--quiet",
            "--range",
            "0.01",
            "100",
            "--set",
            "tune.horizon=0.4",
            "--set",
            "tune.points=2",
            "--set",
            "tune.rounds=1",
            "--set",
            'tune.references=["step_0_10"]',
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert "found by: python -m sweeps tune-gamma --plant fwmav" in out and "8 evaluations" in out
    (cost,) = re.findall(r"\[g\.channels\.z\]  # mean RMSE (\S+)", out)
    assert np.isfinite(float(cost)) and float(cost) > 0
    (gamma,) = re.findall(r"gamma = \[(.*)\]", out)
    values = np.array([float(x) for x in gamma.split(",")])
    # two points per axis: the range's ends, 2^3 = 8 runs
    assert all(np.isclose(v, 0.01, rtol=1e-5) or np.isclose(v, 100.0, rtol=1e-5) for v in values), (
        values
    )
