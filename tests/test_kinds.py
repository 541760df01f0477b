"""Kinds as data (sweeps/plant_kinds.py, sweeps/controller_kinds.py): the registries are the
one place that chooses by a plant's or a controller's name, and a registered plant with a
packaged config runs every command that takes `--plant`."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from plants_jax import events
from sweeps import cli, config, controller_kinds, grid, paper, plant_kinds
from sweeps.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
REGISTRY_FILES = {ROOT / "sweeps" / "plant_kinds.py", ROOT / "sweeps" / "controller_kinds.py"}
#: (file, literal) that name something else: the lock owner's process id
NOT_KINDS = {("sweeps/folders.py", "pid")}


def kind_name_comparisons(text, names):
    """(line number, line) of each place `text` compares with, tests membership of, or keys
    a table by a string literal naming one of `names`."""
    alt = "|".join(re.escape(n) for n in names)
    lit = rf"""["']({alt})["']"""
    pattern = re.compile(
        rf"""(==|!=)\s*{lit}|{lit}\s*(==|!=)|{lit}\s*:(?!=)"""
        rf"""|{lit}\s+(not\s+)?in\b|\bin\s*[(\[{{][^)\]}}]*{lit}"""
        rf"""|\bcase\s+{lit}"""
    )
    return [
        (i, line)
        for i, line in enumerate(text.splitlines(), 1)
        if pattern.search(line.split("#")[0])
    ]


def test_the_scanner_finds_each_form_of_dispatch():
    names = ("fwmav", "hexacopter")
    src = "\n".join(
        [
            'if plant.name == "fwmav":',
            'x = "hexacopter" != name',
            'TABLE = {"fwmav": 4}',
            'if name in ("a", "hexacopter"):',
            '    case "fwmav":',
            'ok = Plant("fwmav", channels)',
            'group = "fwmav_averaged" == g',
            '# == "fwmav" in a comment',
            'default="fwmav"',
            'if "hexacopter" not in names:',
            'if "fwmav" in want:',
        ]
    )
    assert [i for i, _ in kind_name_comparisons(src, names)] == [1, 2, 3, 4, 5, 10, 11]


def kind_names():
    return (*plant_kinds.REGISTRY, *controller_kinds.REGISTRY, *controller_kinds.BY_COLUMN)


def test_no_code_outside_the_registries_dispatches_on_a_kind_name():
    found = []
    for pkg in ("gcjax", "plants_jax", "sweeps"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if path in REGISTRY_FILES:
                continue
            rel = str(path.relative_to(ROOT))
            names = tuple(n for n in kind_names() if (rel, n) not in NOT_KINDS)
            found += [
                f"{rel}:{i}: {line.strip()}"
                for i, line in kind_name_comparisons(path.read_text(), names)
            ]
    assert not found, "\n".join(found)


def test_registry_entries_build_their_plant():
    for name, kind in plant_kinds.REGISTRY.items():
        exp = {"plant": name, **{k: allowed[-1] for k, allowed in kind.options.items()}}
        plant = plant_kinds.build(exp)
        assert plant.name == name
        assert plant_kinds.of(plant) is kind
        assert set(kind.reference_alias) <= set(plant.channels)
        assert set(kind.reference_alias.values()) <= set(plant.channels)
    fw = plant_kinds.build({"plant": "fwmav", "fidelity": "resolved", "attitude": "free"})
    assert (
        fw.dt < plant_kinds.build({"plant": "fwmav", "fidelity": "averaged", "attitude": "free"}).dt
    )


def test_unknown_plant_and_option_are_one_line_errors():
    with pytest.raises(
        ConfigError,
        match=r"^config key experiment.plant = 'quad': must be "
        r"one of fwmav, hexacopter, vertical_mass$",
    ):
        plant_kinds.get("quad")
    with pytest.raises(
        ConfigError,
        match=r"experiment.fidelity = 'full': must be one of "
        r"resolved, averaged$",
    ):
        plant_kinds.build({"plant": "fwmav", "fidelity": "full", "attitude": "hold"})


def test_command_choices_and_event_plants_come_from_the_registry():
    assert plant_kinds.with_config("paper") == list(plant_kinds.REGISTRY)
    assert plant_kinds.with_config("ablation") == ["fwmav", "hexacopter"]
    assert plant_kinds.with_events() == ["fwmav", "hexacopter"]
    for name in plant_kinds.with_events():
        plant = plant_kinds.REGISTRY[name].factory()
        assert events.supports(plant) and plant.events.n_actuators >= 4
    assert not events.supports(plant_kinds.REGISTRY["vertical_mass"].factory())


def test_plotted_channels_leave_out_the_aliased_ones():
    hexa = plant_kinds.REGISTRY["hexacopter"].factory()
    assert [hexa.channels[c] for c in plant_kinds.plotted_channels(hexa)] == ["z", "roll", "pitch"]


def test_vertical_mass_runs_the_paper_job(tmp_path):
    """The plant added as one registry entry and one config runs the main job."""
    out = tmp_path / "vm"
    rc = cli.main(
        [
            "paper",
            "--plant",
            "vertical_mass",
            "--quick",
            "--no-plots",
            "--quiet",
            "--out",
            str(out),
            "--set",
            "experiment.quick_horizon=2.0",
            "--set",
            'paper.runs=["step_5_10", "custom"]',
        ]
    )
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())["results"]
    assert summary["plant"] == "vertical_mass" and summary["runs"] == 4
    assert summary["counters"]["diverged_runs"] == {"pid": 0, "ts_fuzzy": 0, "g_controller": 0}
    table = (out / "table.md").read_text()
    assert "The paper gives no table for this plant" in table and "| custom | z |" in table


def test_controller_registry_orders_and_needs():
    assert paper.CONTROLLERS == ("pid", "ts_fuzzy", "g_controller")
    assert controller_kinds.BUILT == ("pid", "g")
    assert controller_kinds.needs(["ts"]) == ["pid"]
    assert controller_kinds.needs(["g", "ts", "pid"]) == ["pid", "g"]
    assert controller_kinds.fit_info({}) == {"ts": None}
    assert {c: k.label for c, k in controller_kinds.BY_COLUMN.items()} == {
        "pid": "PID",
        "ts_fuzzy": "TS fuzzy",
        "g_controller": "G-controller",
    }
    for bad in ([], ["pid", "pid"], ["mpc"], "pid"):
        with pytest.raises(
            ConfigError,
            match=r"^config key x.controllers = .*: must be a list "
            r"of distinct names from pid, ts, g$",
        ):
            controller_kinds.check_names(bad, "x.controllers")


def test_a_fitted_kind_cannot_be_swept():
    cfg = config.load(grid.SCHEMA, text='[grid]\ncontroller = "ts"\n')
    with pytest.raises(
        ConfigError,
        match=r"^config key grid.controller = 'ts': must be one "
        r"of pid, g$",
    ):
        grid.prepare(cfg)


@pytest.mark.parametrize("plant_name", ["fwmav", "hexacopter", "vertical_mass"])
def test_built_kinds_build_and_check_their_params(plant_name):
    """Every built kind builds from each packaged paper config; its host check accepts the
    built params and refuses a bad field with the component's one-line error."""
    cfg = config.load(paper.SCHEMA, config.packaged(f"paper_{plant_name}.toml"))
    plant = plant_kinds.build(cfg["experiment"])
    for name in controller_kinds.BUILT:
        kind = controller_kinds.REGISTRY[name]
        ctrl, params = kind.build(cfg, plant, 0.01)
        fields = {f: np.asarray(getattr(params, f))[0] for f in params._fields}
        check = kind.params_check(cfg)
        check(fields)
        for field, (lo, _, lo_open, _) in kind.bounds.items():
            if field in fields and lo_open and np.ndim(fields[field]) == 0:
                with pytest.raises(ValueError, match=field):
                    check({**fields, field: lo - 1.0})
                break
        else:
            pytest.fail(f"{name}: no scalar field with an open lower bound to refuse")
