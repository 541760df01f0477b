"""The error contract: every bad input, on every subcommand and in the public API, stops
with one line naming the field before anything is written or compiled.

CLI cases run `sweeps.cli.main` in-process in an empty folder: each must return 2, print
exactly one line on stderr (starting "error: ", naming the field, no traceback), leave
the folder as it was (no output folder, no config.json) and call `jax.jit` zero times
(every compile of the commands goes through it). A few cases run as subprocesses, for
the real exit status. API cases must raise a one-line ValueError naming the field.
"""

import json
import math
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import gcjax
from gcjax import loop, pid, references, sliding_law, ts_fuzzy
import plants_jax
from plants_jax import fwmav, hexacopter, small, wind
from gcjax.validate import InputError
from sweeps import cli, execution, folders

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "tests", "data")
GRID = os.path.join(DATA, "grid_small.toml")  # G-controller grid
PGRID = os.path.join(DATA, "grid_pid_small.toml")  # PID grid
MC = os.path.join(DATA, "mc_small.toml")
GRAD = os.path.join(DATA, "grad_small.toml")
PGRAD = os.path.join(DATA, "grad_pid_small.toml")


def _study(command, conf, *sets, out="out"):
    return [
        command,
        "--config",
        conf,
        "--out",
        out,
        "--quiet",
        *[a for s in sets for a in ("--set", s)],
    ]


G = lambda *s: _study("grid", GRID, *s)  # noqa: E731
PG = lambda *s: _study("grid", PGRID, *s)  # noqa: E731
M = lambda *s: _study("montecarlo", MC, *s)  # noqa: E731
D = lambda *s: _study("grad", GRAD, *s)  # noqa: E731
PD = lambda *s: _study("grad", PGRAD, *s)  # noqa: E731


def P(*sets, extra=()):
    return [
        "paper",
        "--plant",
        "fwmav",
        "--out",
        "out",
        "--quiet",
        "--no-plots",
        *extra,
        *[a for s in sets for a in ("--set", s)],
    ]


def T(*sets):
    return ["tune-pid", "--plant", "fwmav", "--quiet", *[a for s in sets for a in ("--set", s)]]


# (id, argv, text the one line must contain: the field it names)
CLI_CASES = [
    # non-finite, negative, fractional numbers
    ("dt-nan", PG("experiment.dt=nan"), "experiment.dt"),
    ("dt-neg", PG("experiment.dt=-0.1"), "experiment.dt"),
    ("horizon-inf", PG("experiment.horizon=inf"), "experiment.horizon"),
    ("horizon-nan", PG("experiment.horizon=nan"), "experiment.horizon"),
    ("horizon-neg", PG("experiment.horizon=-1.0"), "experiment.horizon"),
    ("horizon-half-step", PG("experiment.horizon=2.005"), "experiment.horizon"),
    ("seed-neg", PG("experiment.seed=-1"), "experiment.seed"),
    ("seed-frac", PG("experiment.seed=1.5"), "experiment.seed"),
    ("seed-str", PG('experiment.seed="a"'), "experiment.seed"),
    ("n-sub-0", PG("experiment.n_sub=0"), "experiment.n_sub"),
    ("record-every-0", PG("experiment.record_every=0"), "experiment.record_every"),
    ("record-every-3", PG("experiment.record_every=3"), "record_every"),
    ("plant-kind", PG('experiment.plant="mars"'), "experiment.plant"),
    ("exp-unknown", PG("experiment.bogus=1"), "experiment.bogus"),
    # plant, controller, wind parameters
    ("plant-unknown", PG("plant.masss=1.0"), "masss"),
    ("plant-neg", PG("plant.mass=-1.0"), "mass"),
    ("plant-nan", PG("plant.mass=nan"), "mass"),
    ("pid-nan", PG("pid.params.kp=nan"), "kp"),
    ("pid-unknown", PG("pid.params.kq=1.0"), "kq"),
    ("pid-channel", PG("pid.channels.q.kp=1.0"), "pid.channels.q"),
    ("g-capacity", G("g.spec.capacity=0"), "capacity"),
    ("g-capacity-frac", G("g.spec.capacity=2.5"), "g.spec.capacity"),
    ("g-features", G('g.spec.features=["x"]'), "features"),
    ("g-rho-b", G("g.params.rho_b=2.0"), "rho_b"),
    ("g-channel", G("g.channels.q.rho_b=0.1"), "g.channels.q"),
    ("turbulence", PG('wind.turbulence="hurricane"'), "wind.turbulence"),
    ("wind-altitude", PG("wind.altitude=-5.0"), "altitude"),
    ("wind-gust-type", PG("wind.gust=1"), "wind.gust"),
    ("gust-direction", PG("wind.gust=true", "gust.direction=[1.0, 0.0]"), "gust.direction"),
    ("gust-nan", PG("gust.amplitude=nan"), "gust.amplitude"),
    # grid section
    ("grid-seeds-0", PG("grid.seeds=0"), "grid.seeds"),
    ("grid-seeds-frac", PG("grid.seeds=1.5"), "grid.seeds"),
    ("grid-mode", PG('grid.mode="diagonal"'), "grid.mode"),
    ("grid-controller", PG('grid.controller="lqr"'), "grid.controller"),
    ("grid-refs-empty", PG("grid.references=[]"), "grid.references"),
    ("grid-ref-typo", PG('grid.references=["sq01_a9"]'), "grid.references[0]"),
    ("grid-axes-empty", PG("grid.axes=[]"), "grid.axes"),
    ("axis-field", G('grid.axes=[{path="g.rho_bb", values=[0.1]}]'), "grid.axes[0].path"),
    ("axis-nan", G('grid.axes=[{path="g.rho_b", values=[nan]}]'), "grid.axes[0].values"),
    (
        "axis-num-0",
        G('grid.axes=[{path="g.rho_b", start=0.1, stop=0.2, num=0}]'),
        "grid.axes[0].num",
    ),
    (
        "axis-scale",
        G('grid.axes=[{path="g.rho_b", start=0.1, stop=0.2, num=2, scale="x"}]'),
        "grid.axes[0].scale",
    ),
    ("axis-range", G('grid.axes=[{path="g.rho_b", values=[1.5]}]'), "rho_b"),
    # execution section, divisibility
    ("chunk-0", PG("execution.chunk_size=0"), "execution.chunk_size"),
    ("chunk-frac", PG("execution.chunk_size=1.5"), "execution.chunk_size"),
    ("chunk-flag-0", [*PG(), "--chunk-size", "0"], "execution.chunk_size"),
    ("time-chunk", PG("execution.time_chunk=0.3"), "execution.time_chunk"),
    ("x64-type", PG('execution.x64="yes"'), "execution.x64"),
    ("grad-block", PD("grad.block=7"), "grad.block"),
    # --set of tables, malformed --set, unknown sections
    ("set-table-scalar", PG("grid=3"), "grid"),
    ("set-table-inline", PG("grid={seeds=2}"), "--set grid"),
    ("set-mc-table", M("montecarlo={seeds=3}"), "--set montecarlo"),
    ("set-free-table", PG("plant={mass=1.0}"), "--set plant"),
    ("set-no-equals", PG("noequals"), "--set"),
    ("set-empty-key", PG("=3"), "--set"),
    ("section-unknown", PG("foo.bar=1"), "foo"),
    # montecarlo section and TS table
    ("mc-ref-typo", M('montecarlo.references=["sq01_a9"]'), "montecarlo.references[0]"),
    ("mc-seeds-0", M("montecarlo.seeds=0"), "montecarlo.seeds"),
    ("mc-seeds-flag", [*M(), "--seeds", "0"], "montecarlo.seeds"),
    ("mc-range-order", M("montecarlo.gust_onset=[5.0, 1.0]"), "montecarlo.gust_onset"),
    ("mc-range-len", M("montecarlo.gust_amplitude=[0.0]"), "montecarlo.gust_amplitude"),
    ("mc-range-nan", M("montecarlo.gust_hold=[0.0, nan]"), "montecarlo.gust_hold"),
    ("mc-controller", M('montecarlo.controllers=["lqr"]'), "montecarlo.controllers"),
    ("mc-controller-twice", M('montecarlo.controllers=["pid", "pid"]'), "montecarlo.controllers"),
    ("mc-turbulence", M('montecarlo.turbulence="storm"'), "montecarlo.turbulence"),
    ("mc-band-every", M("montecarlo.band_every=0"), "montecarlo.band_every"),
    ("mc-altitude", M("montecarlo.altitude=0.0"), "montecarlo.altitude"),
    ("ts-inputs", M('ts.inputs=["e"]'), "ts.inputs"),
    ("ts-rules-0", M("ts.n_rules=0"), "ts.n_rules"),
    ("ts-consequents", M('ts.consequents="both"'), "ts.consequents"),
    ("ts-ridge", M("ts.ridge=-1.0"), "ts.ridge"),
    ("ts-train-typo", M('ts.train_references=["zzz"]'), "ts.train_references[0]"),
    ("ts-train-empty", M("ts.train_references=[]"), "ts.train_references"),
    # grad section
    ("grad-cost", D('grad.cost="l1"'), "grad.cost"),
    ("grad-params-empty", D("grad.params=[]"), "grad.params"),
    ("grad-params-index", D('grad.params=["g.nu[3]"]'), "grad.params[0]"),
    ("grad-lr-0", D("grad.learning_rate=0.0"), "grad.learning_rate"),
    ("grad-fd-tol", D("grad.fd_tol=-1.0"), "grad.fd_tol"),
    ("grad-optimizer", D('grad.optimizer="lbfgs"'), "grad.optimizer"),
    ("grad-seeds-0", D("grad.seeds=0"), "grad.seeds"),
    ("grad-tune-neg", D("grad.tune_steps=-1"), "grad.tune_steps"),
    ("grad-controller", D('grad.controller="lqr"'), "grad.controller"),
    ("grad-ref-typo", D('grad.references=["nope"]'), "grad.references[0]"),
    # paper
    ("paper-runs-empty", P("paper.runs=[]"), "paper.runs"),
    ("paper-gust-empty", P("paper.gust=[]"), "paper.gust"),
    ("paper-gust-type", P("paper.gust=[1]"), "paper.gust[0]"),
    ("paper-ts-inputs", P('ts.inputs=["e"]'), "ts.inputs"),
    ("paper-run-typo", P('paper.runs=["nope"]'), "paper.runs[0]"),
    ("paper-plot-name", P('paper.tracking_plots=["zzz"]'), "paper.tracking_plots[0]"),
    (
        "paper-quick-horizon",
        P("experiment.quick_horizon=0.0", extra=("--quick",)),
        "experiment.quick_horizon",
    ),
    ("paper-plant-mismatch", P('experiment.plant="hexacopter"'), "experiment.plant"),
    ("paper-out-file", ["paper", "--plant", "fwmav", "--out", "afile", "--quiet"], "--out afile"),
    ("paper-config-dir", ["paper", "--plant", "fwmav", "--config", "adir"], "--config adir"),
    # tune-pid
    ("tune-span-len", T("tune.span=[1.0]"), "tune.span"),
    ("tune-span-order", T("tune.span=[3.0, 1.0]"), "tune.span"),
    ("tune-shrink", T("tune.shrink=0.0"), "tune.shrink"),
    ("tune-points", T("tune.points=0"), "tune.points"),
    ("tune-refs", T('tune.references=["nope"]'), "tune.references[0]"),
    ("tune-horizon", T("tune.horizon=-1.0"), "tune.horizon"),
    ("tune-starts", T("tune.starts=0"), "tune.starts"),
    ("tune-conditions", T('tune.conditions=["none", "rain"]'), "tune.conditions"),
    ("tune-turbulence", T('tune.turbulence="gale"'), "tune.turbulence"),
    # paths: --config, --out, --resume
    ("config-missing", ["grid", "--config", "none.toml", "--out", "out"], "--config none.toml"),
    ("config-dir", ["grid", "--config", "adir", "--out", "out"], "--config adir"),
    (
        "config-garbled",
        ["grid", "--config", "garbled.toml", "--out", "out"],
        "--config garbled.toml",
    ),
    ("config-required", ["grid", "--out", "out"], "--config"),
    ("out-file", [*PG(), "--out", "afile"], "--out afile"),
    ("out-under-file", [*PG(), "--out", "afile/sub"], "--out afile/sub"),
    ("resume-missing", ["grid", "--resume", "nowhere", "--quiet"], "--resume nowhere"),
    ("resume-file", ["grid", "--resume", "afile", "--quiet"], "--resume afile"),
    ("resume-no-config", ["grid", "--resume", "adir", "--quiet"], "--resume adir"),
    ("resume-garbled-config", ["grid", "--resume", "damaged", "--quiet"], "config.json"),
    (
        "resume-garbled-study",
        ["grid", "--config", PGRID, "--resume", "damaged", "--quiet"],
        "study.json",
    ),
    ("out-locked", [*PG(), "--out", "locked"], "--out locked"),
    # argparse
    ("no-command", [], "command"),
    ("bad-command", ["gird"], "gird"),
    ("bad-choice", ["paper", "--plant", "fwmavv"], "--plant"),
    ("bad-int", ["grid", "--chunk-size", "x"], "--chunk-size"),
    ("bad-flag", ["grid", "--frobnicate"], "--frobnicate"),
    ("bench-bad-flag", ["bench", "--frobnicate"], "--frobnicate"),
]


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """An empty folder with a file, a folder, a garbled TOML, a damaged study folder and a
    folder locked by this (live) process; jax.jit counted."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("not a folder\n")
    (tmp_path / "adir").mkdir()
    (tmp_path / "garbled.toml").write_text("[experiment\nplant = \n")
    dmg = tmp_path / "damaged"
    dmg.mkdir()
    (dmg / "config.json").write_text('{"experiment": {"pla')
    (dmg / "study.json").write_text('{"command": "gr')
    locked = tmp_path / "locked"
    locked.mkdir()
    (locked / folders.LOCK).write_text(
        json.dumps(
            {
                "pid": os.getpid(),
                "host": os.uname().nodename,
                "start": folders._start_time(os.getpid()),
            }
        )
    )
    calls = []
    real_jit = jax.jit

    def counting_jit(*a, **k):
        calls.append(a[0] if a else k)
        return real_jit(*a, **k)

    monkeypatch.setattr(jax, "jit", counting_jit)
    return tmp_path, calls


def _tree(root):
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            st = os.stat(p)
            out[os.path.relpath(p, root)] = (st.st_size, st.st_mtime_ns)
        out[os.path.relpath(d, root) + "/"] = None
    return out


def _main(argv, capsys):
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse exits itself
        rc = exc.code
    cap = capsys.readouterr()
    return rc, cap.err


def test_corpus_is_large_and_distinct():
    ids = [c[0] for c in CLI_CASES]
    assert len(ids) == len(set(ids))
    assert len(CLI_CASES) + len(API_CASES) >= 60
    commands = {c[1][0] for c in CLI_CASES if c[1]}
    assert commands == {"grid", "montecarlo", "grad", "paper", "tune-pid", "bench", "gird"}


@pytest.mark.parametrize("name, argv, needle", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_bad_input(workdir, capsys, name, argv, needle):
    root, jit_calls = workdir
    before = _tree(root)
    rc, err = _main(argv, capsys)
    lines = err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert len(lines) == 1, err
    assert "Traceback" not in err and lines[0].startswith("error: "), err
    assert needle in lines[0], lines[0]
    assert _tree(root) == before  # no file or folder written or touched
    assert jit_calls == []  # nothing compiled


def test_cli_unwritable_out(workdir, capsys):
    root, jit_calls = workdir
    if os.geteuid() == 0:
        pytest.skip("root writes anywhere")
    (root / "ro").mkdir()
    os.chmod(root / "ro", 0o500)
    rc, err = _main([*PG(), "--out", "ro/out"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "not writable" in err
    assert jit_calls == []


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["paper", "--plant", "fwmavv"], "--plant"),
        ([], "command"),
        (
            ["grid", "--config", PGRID, "--out", "never", "--set", "experiment.seed=1.5"],
            "experiment.seed",
        ),
    ],
)
def test_cli_subprocess_exit_status(tmp_path, argv, needle):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    r = subprocess.run(
        [sys.executable, "-m", "sweeps", *argv],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert needle in lines[0]
    assert os.listdir(tmp_path) == []


_VM = small.vertical_mass
_SPEC = gcjax.GSpec(capacity=4)


def _loop(**kw):
    return loop.build_simulate(_VM(), pid.pid_controller(), physics=plants_jax.physics, **kw)


# (id, call, field named)
API_CASES = [
    ("g-rho-b", lambda: gcjax.make_params(_SPEC, rho_b=2.0), "rho_b"),
    ("g-nan", lambda: gcjax.make_params(_SPEC, rho_b=math.nan), "rho_b"),
    ("g-unknown", lambda: gcjax.make_params(_SPEC, bogus=1.0), "bogus"),
    ("g-shape", lambda: gcjax.make_params(_SPEC, alpha_init=(1.0, 2.0)), "alpha_init"),
    ("g-capacity", lambda: gcjax.GSpec(capacity=0), "capacity"),
    ("pid-nan", lambda: pid.make_pid_params(kp=math.nan), "kp"),
    ("pid-dt", lambda: pid.make_pid_params(dt=0.0), "dt"),
    ("pid-u-max", lambda: pid.make_pid_params(u_max=-1.0), "u_max"),
    ("pid-tau", lambda: pid.make_pid_params(tau_d=-1.0), "tau_d"),
    ("ts-rules", lambda: ts_fuzzy.make_ts_params(n_rules=0), "n_rules"),
    ("ts-inputs", lambda: ts_fuzzy.ts_controller(5, 4), "n_inputs"),
    ("ts-fit-nan", lambda: ts_fuzzy.fit_ts(np.full((10, 2), np.nan), np.zeros(10)), "z_data"),
    (
        "ts-fit-mode",
        lambda: ts_fuzzy.fit_ts(np.zeros((10, 2)), np.zeros(10), consequents="x"),
        "consequents",
    ),
    ("ref-id", lambda: references.make_reference("nope"), "name"),
    ("ref-freq", lambda: references.make_reference("sine", freq=-1.0), "freq"),
    ("wind-nan", lambda: wind.make_params(gust_amplitude=math.nan), "gust_amplitude"),
    ("wind-level", lambda: wind.dryden("hurricane"), "level"),
    ("wind-direction", lambda: wind.gust(amplitude=1.0, direction=(0, 0, 0)), "gust_direction"),
    ("plant-range", lambda: _VM().make_params(mass=-1.0), "mass"),
    ("plant-unknown", lambda: _VM().make_params(masss=1.0), "masss"),
    ("fwmav-fidelity", lambda: fwmav.fwmav("exact", "hold"), "fidelity"),
    ("loop-horizon", lambda: _loop(horizon_steps=0, dt=0.01), "horizon_steps"),
    ("loop-stride", lambda: _loop(horizon_steps=100, dt=0.01, record_every=7), "record_every"),
    ("loop-dt", lambda: _loop(horizon_steps=100, dt=-1.0), "dt"),
    ("loop-n-sub", lambda: _loop(horizon_steps=100, dt=0.01, n_sub=0), "n_sub"),
]


@pytest.mark.parametrize("name, call, field", API_CASES, ids=[c[0] for c in API_CASES])
def test_api_bad_input(name, call, field):
    with pytest.raises(ValueError) as info:
        call()
    msg = str(info.value)
    assert len(msg.splitlines()) == 1 and field in msg, msg


#: every params factory, called with one unknown keyword: (where, call)
UNKNOWN_FIELD = [
    ("GParams", lambda **kw: gcjax.make_params(_SPEC, **kw)),
    ("PIDParams", pid.make_pid_params),
    ("TSParams", ts_fuzzy.make_ts_params),
    ("SlidingParams", sliding_law.make_sliding_params),
    ("RefParams", lambda **kw: references.make_reference("step", **kw)),
    ("WindParams", wind.make_params),
    ("fwmav", fwmav.make_params),
    ("hexacopter", lambda **kw: hexacopter.hexacopter().make_params(**kw)),
    ("vertical_mass", lambda **kw: _VM().make_params(**kw)),
    ("pendulum", lambda **kw: small.pendulum().make_params(**kw)),
]


@pytest.mark.parametrize("where, call", UNKNOWN_FIELD, ids=[c[0] for c in UNKNOWN_FIELD])
def test_every_params_factory_refuses_an_unknown_field_alike(where, call):
    """One helper (gcjax.validate.known_fields) for every make_params: an unknown field
    is the same one-line input error (the CLI's exit 2), naming it, its value and the
    fields, never Python's TypeError."""
    with pytest.raises(InputError) as info:
        call(bogus_field=0.5)
    msg = str(info.value)
    assert (
        msg.startswith(
            f"{where}.bogus_field = 0.5: must be a field of {where} (unknown name; the fields are "
        )
        and "\n" not in msg
    ), msg


def test_the_jit_counter_sees_a_compile(workdir):
    """Control: a compile of the studies' kind is counted (the corpus's zero means none)."""
    _, jit_calls = workdir
    execution.compile_once(lambda x: x + 1.0, (np.zeros(2),), None, None)
    assert len(jit_calls) == 1
