"""The paper job on a tiny config: one compile per controller kind, outputs, bad configs."""

import csv
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sweeps import build, config, paper, plant_kinds, report, unreachable

DATA = Path(__file__).parent / "data"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    cfg = config.load(paper.SCHEMA, DATA / "paper_small.toml")
    out = tmp_path_factory.mktemp("paper")
    summary = paper.run_study(cfg, out, quick=True, plots=True, say=lambda *a: None)
    return out, summary


def test_one_compile_per_controller_kind(small_run):
    _, summary = small_run
    assert summary["run"]["traces"] == {c: 1 for c in paper.CONTROLLERS}
    assert set(summary["run"]["timings_s"]) == {*paper.CONTROLLERS, "wall"}


def test_outputs_written(small_run):
    out, summary = small_run
    for name in ("table.csv", "table.md", "summary.json"):
        assert (out / name).exists()
    lines = (out / "table.csv").read_text().splitlines()
    # 3 runs x 2 conditions x 3 metrics, plus the header
    assert len(lines) == 1 + 3 * 2 * len(paper.METRICS)
    saved = json.loads((out / "summary.json").read_text())
    assert saved["results"]["runs"] == 6 and saved["run"]["git"]["commit"]
    assert saved["run"]["command"] == "paper" and saved["run"]["versions"]["jax"]
    plots = saved["results"]["plots"]
    assert "tracking_sine1.png" in plots and "rules_sine1.png" in plots
    assert summary["results"]["counters"]["diverged_runs"] == {c: 0 for c in paper.CONTROLLERS}


def test_table_numbers_match_the_stored_table(small_run):
    """Every number of the small run's table equals the stored one (rtol 1e-6; NaN where
    the stored one is NaN): a change to the loop, a controller or a metric shows here."""
    out, _ = small_run
    with open(DATA / "paper_small_table.csv") as f:
        stored = list(csv.DictReader(line for line in f if not line.startswith("#")))
    with open(out / "table.csv") as f:
        got = {(r["run"], r["gust"], r["metric"]): r for r in csv.DictReader(f)}
    assert len(stored) == len(got) == 24
    for row in stored:
        new = got[row["run"], row["gust"], row["metric"]]
        for col in ("ours_pid", "ours_ts_fuzzy", "ours_g_controller"):
            want, have = float(row[col]), float(new[col])
            assert (np.isnan(want) and np.isnan(have)) or have == pytest.approx(want, rel=1e-6), (
                row["run"],
                row["gust"],
                row["metric"],
                col,
                have,
                want,
            )


def test_paper_table_is_packaged():
    table = report.paper_table(plant_kinds.REGISTRY["fwmav"].paper_table)
    assert table[("const10", "rmse")]["ts_fuzzy"] == pytest.approx(0.5693)
    assert len({ref for ref, _ in table}) == 12


def test_parse_run():
    assert build.parse_run("sine1", ("z",)) == {"z": "sine1"}
    assert build.parse_run("z=a;roll=b", ("z", "roll")) == {"z": "a", "roll": "b"}
    with pytest.raises(ValueError, match="paper.runs"):
        build.parse_run("yaw=a", ("z", "roll"))


def _cli(*args):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(
        [sys.executable, "-m", "sweeps", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--set", "experiment.bogus=1"], "config key experiment.bogus: unknown"),
        (["--set", "g.params.rho_b=2.0"], "rho_b = 2.0: must be in (0, 1)"),
        (["--set", "g.spec.capacity=0"], "capacity"),
        (["--set", "experiment.dt=-1"], "experiment.dt"),
        (["--set", "pid.params.kq=1"], "config pid.params"),
        (["--config", "/nonexistent.toml"], "not found"),
    ],
)
def test_bad_config_exits_2_with_one_line(args, needle):
    res = _cli("paper", "--plant", "fwmav", "--no-plots", "--out", "/tmp/never", *args)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert needle in lines[0], lines[0]


def test_pid_tuning_procedure_improves_on_its_start():
    import jax.numpy as jnp

    from sweeps import build, lawtune, tune

    cfg = config.load(
        paper.SCHEMA,
        DATA / "paper_small.toml",
        [
            'tune.references=["sq01_a1", "sine1"]',
            "tune.horizon=4.0",
            "tune.points=3",
            "tune.rounds=2",
            "tune.span=[0.01, 3.0]",
        ],
    )
    logs = []
    best, cost, n = tune.tune(cfg, say=logs.append)
    assert len(logs) == 2 and set(best) == {"z"} and n == 2 * 27
    kp, ki, kd = best["z"]
    assert all(0.01 / 3 <= g <= 3.0 * 3 for g in (kp, ki, kd))
    # the tuned gains beat the grid's centre point on the same cost
    plant, pp, dt, steps, sc = tune.tune_setup(cfg)
    ctrl, base = build.build_pid(cfg["pid"], plant, dt)
    axes = tune.pid_axes(cfg["tune"])
    fn = lawtune.make_cost(plant, ctrl, pp, steps, dt)(axes)
    centre = fn(base, jnp.asarray([[[a.center for a in axes]]]), sc)
    tuned = fn(base, jnp.asarray([[best["z"]]]), sc)
    assert float(tuned[0, 0]) == pytest.approx(cost["z"], rel=1e-6)
    assert cost["z"] < float(centre[0, 0])


def test_pid_tuning_flies_each_reference_under_each_condition_from_several_starts():
    """tune.conditions: every reference under each condition (the Dryden runs draw their
    own keys); tune.starts: lawtune's several starts (more runs than one start)."""
    from sweeps import tune

    sets = [
        'tune.references=["sq01_a1", "sine1"]',
        "tune.horizon=2.0",
        "tune.points=5",
        "tune.rounds=2",
        "tune.span=[0.01, 3.0]",
    ]
    cfg = config.load(
        paper.SCHEMA,
        DATA / "paper_small.toml",
        sets + ['tune.conditions=["none", "gust", "dryden"]'],
    )
    sc = tune.tune_setup(cfg)[4]
    assert sc.ref.kind.shape[0] == 6 and len({tuple(k) for k in np.asarray(sc.key)}) == 6
    _, _, n1 = tune.tune(
        config.load(paper.SCHEMA, DATA / "paper_small.toml", sets), say=lambda *a: None
    )
    _, cost3, n3 = tune.tune(
        config.load(paper.SCHEMA, DATA / "paper_small.toml", sets + ["tune.starts=3"]),
        say=lambda *a: None,
    )
    assert n1 == 2 * 125 and n3 > n1 and np.isfinite(cost3["z"])


@pytest.mark.parametrize("name", sorted(p.name for p in config.packaged("").glob("paper_*.toml")))
def test_packaged_paper_configs_prepare(name):
    """Every shipped paper config passes every check; the main one learns from scratch."""
    cfg = config.load(paper.SCHEMA, config.packaged(name))
    prepared = paper.prepare(cfg, quick=True)
    alpha0 = np.asarray(prepared["built"]["g"][1].alpha_init)[0]
    if name == "paper_fwmav.toml":
        np.testing.assert_array_equal(alpha0, [0.01, 0.001, 0.0])
        assert cfg["g"]["spec"]["prune"] and cfg["g"]["spec"]["consequent_inputs"]


def test_unreachable_rows_are_the_fast_periodic_references():
    """The flapping MAV cannot follow 1 Hz sines, squares or saws; it can follow the rest."""
    cfg = config.load(paper.SCHEMA, config.packaged("paper_fwmav.toml"))
    p = paper.prepare(cfg, quick=True)
    floors = unreachable.unreachable_rows(
        p["plant"], p["pp"], p["dt"], p["run_names"], p["run_refs"]
    )
    assert set(floors) == {"sq1_a1", "sq1_a4", "saw1", "sine1"}
    assert floors["sine1"]["peak_acc_needed"] == pytest.approx(39.5, abs=0.1)
    assert 0.3 < floors["sine1"]["rmse_floor"] < 1 / np.sqrt(2)  # below never moving


def test_the_last_line_names_plots_only_when_some_were_drawn(tmp_path, monkeypatch, capsys):
    """Without matplotlib the job runs, says the plots were skipped and why, and does
    not list them among what it wrote."""

    def fake_execute(folder, args):
        (folder.out / "table.md").write_text("| table |\n")
        return {"results": {"plots": []}, "run": {"timings_s": {"wall": 1.0}}}

    monkeypatch.setattr(paper, "STUDY", paper.STUDY._replace(execute=fake_execute))
    monkeypatch.setattr(
        paper.execution, "claim_out_dir", lambda out, prepare: Path(out).mkdir(parents=True)
    )
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "matplotlib" else real(name, *a),
    )
    from sweeps import cli

    assert cli.main(["paper", "--plant", "fwmav", "--out", str(tmp_path / "o")]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-2].startswith(
        f"wrote {tmp_path / 'o'}/ (config.json, study.json, "
        "batches/, table.csv, table.md, summary.json)"
    )
    assert lines[-1] == "plots skipped: matplotlib is not installed (pip install 'gcjax[plot]')"


def test_a_bare_config_name_reads_the_packaged_config(tmp_path, monkeypatch):
    """`--config NAME.toml` from a folder without that file reads the packaged config; a
    local file of that name wins; a bare name that is neither is still "not found"."""
    monkeypatch.chdir(tmp_path)
    got = config.read_toml("paper_hexacopter_scratch.toml")
    assert got == config.read_toml(ROOT / "configs" / "paper_hexacopter_scratch.toml")
    (tmp_path / "paper_hexacopter_scratch.toml").write_text("[experiment]\nplant = 'fwmav'\n")
    assert config.read_toml("paper_hexacopter_scratch.toml") == {"experiment": {"plant": "fwmav"}}
    with pytest.raises(config.ConfigError, match="--config nope.toml: not found"):
        config.read_toml("nope.toml")


def test_the_paper_folder_starts_like_every_study(small_run):
    """config.json (the resolved config) and study.json (command, study id), as
    `studies.open_study` writes them; the summary names the same study id."""
    from sweeps import files

    out, summary = small_run
    cfg = json.loads((out / "config.json").read_text())
    assert cfg == json.loads(json.dumps(config.load(paper.SCHEMA, DATA / "paper_small.toml")))
    record = json.loads((out / "study.json").read_text())
    assert record == {
        "command": "paper",
        "quick": True,
        "study_id": files.study_id("paper", cfg, quick=True),
    }
    assert record["study_id"] != files.study_id("paper", cfg, quick=False)
    assert summary["run"]["study_id"] == record["study_id"]


def test_a_killed_paper_study_resumes_with_its_finished_kinds_kept(
    small_run, tmp_path, monkeypatch
):
    """Killed in the TS fit (after the PID batch), `--resume` keeps the PID batch (nothing
    traced, compiled or run for it) and ends with the uninterrupted run's table and
    results; without --resume the same folder starts over."""
    from sweeps import execution

    cfg = config.load(paper.SCHEMA, DATA / "paper_small.toml")
    out = tmp_path / "p"
    fit = paper._fit

    def killed(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(paper, "_fit", killed)
    execution.progress.reset()
    with pytest.raises(KeyboardInterrupt):
        paper.run_study(cfg, out, quick=True, plots=False, say=lambda *a: None)
    assert execution.progress.interrupted_line() == (
        f"interrupted; 1 of {len(paper.CONTROLLERS)} controller batches kept; "
        f"resume with --resume {out}"
    )
    monkeypatch.setattr(paper, "_fit", fit)
    done = paper.run_study(cfg, out, quick=True, plots=False, say=lambda *a: None, resume=True)
    first = paper.CONTROLLERS[0]
    assert done["run"]["traces"] == {c: int(c != first) for c in paper.CONTROLLERS}
    assert done["run"]["timings_s"][first] == {"compile_s": 0.0, "run_s": 0.0}
    assert done["run"]["resumed"] is True
    whole_out, whole = small_run
    assert (out / "table.csv").read_text() == (whole_out / "table.csv").read_text()
    assert _without_plots(done["results"]) == _without_plots(whole["results"])
    again = paper.run_study(cfg, out, quick=True, plots=False, say=lambda *a: None)
    assert again["run"]["traces"] == {c: 1 for c in paper.CONTROLLERS}
    assert (out / "table.csv").read_text() == (whole_out / "table.csv").read_text()


def _without_plots(results):
    return json.loads(json.dumps({k: v for k, v in results.items() if k != "plots"}))


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--quick"], "--quick cannot be given"),
        (["--set", "g.params.rho_b=0.5"], "--set cannot be given"),
        (["--config", "x.toml"], "--config cannot be given"),
        (["--out", "elsewhere"], "--out cannot be given"),
        (["--plant", "hexacopter"], "must match --plant hexacopter"),
    ],
)
def test_resume_takes_the_config_and_options_from_the_folder(small_run, extra, needle, capsys):
    from sweeps import cli

    out, _ = small_run
    assert cli.main(["paper", "--resume", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_resume_refuses_a_folder_without_a_paper_study(tmp_path, capsys):
    from sweeps import cli

    def folder(name, **texts):
        (tmp_path / name).mkdir()
        for file, text in texts.items():
            (tmp_path / name / f"{file}.json").write_text(text)
        return tmp_path / name

    grid = folder("grid", config="{}", study='{"command": "grid", "study_id": "x"}')
    half = folder("half", study='{"command": "paper", "study_id": "x"}')
    edited = folder(
        "edited", config="{}", study='{"command": "paper", "quick": true, "study_id": "x"}'
    )
    folder("empty")
    for where, needle in (
        (tmp_path / "none", "no such folder"),
        (tmp_path / "empty", "no study.json and config.json there"),
        (half, "no study.json and config.json there"),
        (grid, "holds a 'grid' study, not a paper study"),
        (edited, "study_id does not match its config.json"),
    ):
        assert cli.main(["paper", "--resume", str(where)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err


def test_a_new_study_takes_its_plant_config_and_folder_from_the_flags(tmp_path):
    """Without --resume: --plant picks the packaged config and the default folder
    (fwmav when absent); --config and --out replace them."""
    import argparse
    from sweeps import resume
    from sweeps.config import packaged

    def args(**kw):
        return argparse.Namespace(
            **{**dict(resume=None, plant=None, config=None, set=[], quick=False, out=None), **kw}
        )

    cfg, quick, path, out = resume.study_of(args(plant="hexacopter"), "paper", paper.SCHEMA)
    assert (cfg["experiment"]["plant"], path, out) == (
        "hexacopter",
        packaged("paper_hexacopter.toml"),
        Path("runs/paper_hexacopter"),
    )
    cfg, quick, path, out = resume.study_of(args(), "paper", paper.SCHEMA)
    assert (cfg["experiment"]["plant"], path, out, quick) == (
        "fwmav",
        packaged("paper_fwmav.toml"),
        Path("runs/paper_fwmav"),
        False,
    )
    mine = packaged("paper_fwmav_pid_seeded.toml")
    cfg, quick, path, out = resume.study_of(
        args(config=mine, out=str(tmp_path), quick=True), "paper", paper.SCHEMA
    )
    assert (path, out, quick) == (mine, tmp_path, True)
