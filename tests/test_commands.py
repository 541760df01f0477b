"""Every command is one module exposing `STUDY` and one `cli.COMMANDS` entry
(docs/architecture.md, "Adding a study"): the CLI drives every study through the same
phases (flags, open, execute, report), a study of a config states its `SCHEMA` and a
`prepare` that makes every check and host-side input before anything is written or
compiled, and `open` raises bad input before a file is written."""

import argparse
import importlib
import inspect

import pytest

from gcjax.validate import InputError
from sweeps import cli
from sweeps.study import Study

#: commands that are studies of a config (the bench times workloads, it has no config)
STUDIES = ("paper", "grid", "montecarlo", "scenarios", "grad", "ablation")


def _module(name):
    return importlib.import_module(cli.COMMANDS[name][0])


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_each_command_is_one_module_with_one_study(name):
    study = _module(name).STUDY
    assert isinstance(study, Study)
    parser = argparse.ArgumentParser()
    study.add_arguments(parser)
    assert parser.format_help()
    assert not hasattr(_module(name), "run")  # the CLI drives the phases, nothing else


@pytest.mark.parametrize("name", STUDIES + ("tune-pid", "tune-gamma"))
def test_each_study_of_a_config_states_its_schema(name):
    module = _module(name)
    assert module.STUDY.schema is module.SCHEMA and "experiment" in module.SCHEMA
    assert list(inspect.signature(module.prepare).parameters)[0] == "cfg"


#: a bad value of a key every study of a config has, as the command line gives it
BAD = ["--set", "experiment.dt=-1.0"]


@pytest.mark.parametrize(
    "name, argv",
    [
        ("paper", ["--plant", "fwmav"]),
        ("ablation", ["--plant", "fwmav"]),
        ("tune-pid", ["--plant", "fwmav"]),
        ("tune-gamma", ["--plant", "fwmav"]),
        ("grid", ["--config", "configs/grid_rho_b_k_e.toml"]),
        ("montecarlo", ["--config", "configs/montecarlo_fwmav.toml"]),
        ("scenarios", ["--plant", "fwmav"]),
        ("grad", ["--config", "configs/grad_fwmav.toml"]),
    ],
)
def test_open_raises_bad_input_before_any_file_is_written(name, argv, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    study = _module(name).STUDY
    parser = argparse.ArgumentParser()
    study.add_arguments(parser)
    out = ["--out", str(tmp_path / "out")] if "--out" in parser.format_help() else []
    root = importlib.import_module("sweeps.config").packaged("x").parent
    argv = [a.replace("configs/", f"{root}/") for a in argv]
    with pytest.raises(InputError, match="experiment.dt"):
        study.open(parser.parse_args(argv + out + BAD))
    assert list(tmp_path.iterdir()) == []
