"""Every command is one module and one `cli.COMMANDS` entry (docs/architecture.md,
"Adding a study"): the module has `add_arguments(parser)` and `run(args) -> int`, and a
study has its config `SCHEMA`, a `prepare` that makes every check and host-side input
before anything is written or compiled, and a `run_study` that computes and writes."""
import argparse
import importlib
import inspect

import pytest

from sweeps import cli

#: commands that are studies of a config (the bench times workloads, it has no config)
STUDIES = ("paper", "grid", "montecarlo", "scenarios", "grad", "ablation")


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_each_command_is_one_module_with_its_arguments_and_run(name):
    module = importlib.import_module(cli.COMMANDS[name][0])
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    assert parser.format_help()
    assert inspect.signature(module.run).return_annotation is int


@pytest.mark.parametrize("name", STUDIES)
def test_each_study_has_a_schema_a_prepare_and_a_run_study(name):
    module = importlib.import_module(cli.COMMANDS[name][0])
    assert isinstance(module.SCHEMA, dict) and "experiment" in module.SCHEMA
    assert list(inspect.signature(module.prepare).parameters)[0] == "cfg"
    assert callable(module.run_study)
