"""The three studies on the small vertical-mass plant: grid = runs one by one, one compile,
gradients = central finite differences (float64), Monte Carlo statistics, bad configs."""

import copy
import csv
import os
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gcjax import loop
import plants_jax
from study_files import summary
from sweeps import build, cli, config, grid, studies
from sweeps import grad as sweeps_grad

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "tests", "data")


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _cfg(schema, name, sets=()):
    return studies.load_config(schema, config.load(config.FREE, os.path.join(DATA, name)), sets)


@pytest.fixture(scope="module")
def grid_study(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("grid") / "g")
    assert (
        cli.main(
            [
                "grid",
                "--config",
                os.path.join(DATA, "grid_small.toml"),
                "--out",
                out,
                "--quiet",
                "--set",
                "output.plots=true",
            ]
        )
        == 0
    )
    return out


def test_grid_equals_the_runs_one_by_one(grid_study):
    cfg = _cfg(grid.SCHEMA, "grid_small.toml")
    rows = _rows(os.path.join(grid_study, "results.csv"))
    assert len(rows) == 2 * 2 * 2  # 2 x 2 points x 2 wind keys
    plant, pp, dt = build.build_plant(cfg["experiment"], cfg["plant"])
    steps = build.horizon_steps(cfg["experiment"], dt)
    wind_params = studies.scenario_wind(cfg)
    keys = studies.keys(cfg["experiment"]["seed"], 2)
    ref = build.reference_set(plant, {"z": "sq01_a1"})
    sim = None
    for row in rows:
        c = copy.deepcopy(cfg["g"])
        c["params"]["rho_b"] = float(row["g.rho_b"])
        c["params"]["alpha_init"][0] = float(row["g.alpha_init[0]"])
        ctrl, cp = build.build_g(c, plant, dt)  # the ordinary way: make_params per run
        if sim is None:
            sim = jax.jit(
                loop.build_simulate(
                    plant, ctrl, physics=plants_jax.physics, horizon_steps=steps, dt=dt
                )
            )
        sc = loop.Scenario(ref, wind_params, jnp.asarray(keys[int(row["seed"])]), jnp.zeros((1,)))
        tr = sim(pp, cp, sc)
        np.testing.assert_allclose(float(row["rmse"]), float(loop.rmse(tr)[0]), rtol=1e-12)
        np.testing.assert_allclose(float(row["max_abs_u"]), float(tr.max_abs_u[0]), rtol=1e-12)
        assert int(row["final_rules"]) == int(tr.n_rules[-1, 0])
        assert int(row["n_grown"]) == int(tr.ctrl_state.n_grown[0])
        assert int(row["n_pruned"]) == int(tr.ctrl_state.n_pruned[0])
    # the sweep changes the runs (a grid of equal rows would prove nothing)
    assert len({r["rmse"] for r in rows}) >= 6


def test_grid_compiles_once_and_writes_its_outputs(grid_study):
    s = summary(grid_study)
    assert s["run"]["traces"] == {"start": 1, "advance": 1, "finish": 1}
    assert s["run"]["chunks"]["n_chunks"] == 3  # 8 rows in chunks of 3
    points = _rows(os.path.join(grid_study, "points.csv"))
    assert len(points) == 4
    best = s["results"]["best"]
    assert best["rmse_mean"] == pytest.approx(min(float(p["rmse_mean"]) for p in points))
    assert os.path.exists(os.path.join(grid_study, "plots", "heatmap.png"))


def test_gradient_matches_central_differences(tmp_path):
    out = str(tmp_path / "grad")
    assert (
        cli.main(
            ["grad", "--config", os.path.join(DATA, "grad_small.toml"), "--out", out, "--quiet"]
        )
        == 0
    )
    res = summary(out)["results"]
    grads = res["gradient"]
    assert [r["path"] for r in grads] == [
        f"g.{f}[{i}]" for f in ("alpha_init", "gamma", "nu") for i in range(3)
    ]
    for r in grads:
        assert r["structure_same"], r  # no rule decision moved within ±h
        assert r["status"] == "ok", r
        assert r["rel_err"] <= 1e-4, r
    assert max(abs(r["grad"]) for r in grads) > 1e-2  # a gradient, not zeros
    assert summary(out)["run"]["traces"] == {"grad": 1, "forward": 1}
    assert res["mode"] == "reverse"  # auto, nine parameters
    _check_against_own_differences(res, grads)
    fwd = str(tmp_path / "grad_forward")
    assert (
        cli.main(
            [
                "grad",
                "--config",
                os.path.join(DATA, "grad_small.toml"),
                "--out",
                fwd,
                "--quiet",
                "--set",
                'grad.mode="forward"',
                "--set",
                "grad.fd=false",
                "--set",
                "grad.tune_steps=0",
                "--set",
                "grad.timing=false",
            ]
        )
        == 0
    )
    res_f = summary(fwd)["results"]
    assert res_f["mode"] == "forward" and res_f["value"] == pytest.approx(res["value"], rel=1e-12)
    for r, f in zip(grads, res_f["gradient"], strict=True):
        assert f["path"] == r["path"] and f["grad"] == pytest.approx(r["grad"], rel=1e-9, abs=1e-12)
    tuned = res["tuned"]
    assert len(tuned["losses"]) == 3 + 1 and tuned["losses"][-1] < tuned["losses"][0]
    with open(os.path.join(out, "tuned.toml"), "rb") as f:
        frag = tomllib.load(f)
    assert len(frag["g"]["params"]["alpha_init"]) == 3
    assert frag["g"]["params"]["alpha_init"][0] == pytest.approx(tuned["theta"]["g.alpha_init[0]"])
    assert tuned["best_loss"] == min(tuned["losses"])


def _check_against_own_differences(res, grads):
    """Recompute the study's cost and central differences here, from the config, with
    the loop and `_replace` on the controller params (not the study's paths, FD or
    classification): the reported gradient must match them."""
    cfg = _cfg(sweeps_grad.SCHEMA, "grad_small.toml")
    pl = sweeps_grad.prepare(cfg)
    setup, runs = pl["setup"], pl["runs"]
    sim = jax.jit(studies.simulator(setup))
    noise = jnp.zeros((len(setup.channels),))
    sc = loop.Scenario(
        jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), runs["ref"]),
        pl["wind_params"],
        jnp.asarray(runs["key"][0]),
        noise,
    )
    assert len(runs["key"]) == 1  # one reference, one seed

    def cost(field, i, value):
        cp = setup.ctrl_params
        cp = cp._replace(**{field: getattr(cp, field).at[:, i].set(value)})
        return float(jnp.sum(sim(setup.plant_params, cp, sc).sum_e2) * setup.dt)

    assert cost("alpha_init", 0, setup.ctrl_params.alpha_init[0, 0]) == pytest.approx(
        res["value"], rel=1e-12
    )
    for r in grads:
        field, i = r["path"][2:-3], int(r["path"][-2])
        x0 = float(getattr(setup.ctrl_params, field)[0, i])
        h = 1e-5 * max(1.0, abs(x0))
        fd = (cost(field, i, x0 + h) - cost(field, i, x0 - h)) / (2 * h)
        assert abs(r["grad"] - fd) <= 1e-5 * max(abs(fd), 1e-2), (r["path"], r["grad"], fd)


def test_montecarlo_statistics_and_common_winds(tmp_path):
    out = str(tmp_path / "mc")
    assert (
        cli.main(
            [
                "montecarlo",
                "--config",
                os.path.join(DATA, "mc_small.toml"),
                "--out",
                out,
                "--quiet",
                "--seeds",
                "6",
                "--set",
                'montecarlo.controllers=["pid", "ts"]',
            ]
        )
        == 0
    )
    rows = _rows(os.path.join(out, "results.csv"))
    assert len(rows) == 2 * 6
    pid_rows = [r for r in rows if r["controller"] == "pid"]
    ts_rows = [r for r in rows if r["controller"] == "ts"]
    for a, b in zip(pid_rows, ts_rows):  # the same winds for every controller
        assert a["gust_amplitude"] == b["gust_amplitude"] and a["seed"] == b["seed"]
    amps = np.asarray([float(r["gust_amplitude"]) for r in pid_rows])
    onsets = np.asarray([float(r["gust_onset"]) for r in pid_rows])
    assert np.all((amps >= 0) & (amps <= 5)) and np.all((onsets >= 0.5) & (onsets <= 2.0))
    assert len(set(amps)) == 6
    s = summary(out)
    st = s["results"]["stats"]["pid"]["sq01_a1"]["rmse"]
    rmse = np.asarray([float(r["rmse"]) for r in pid_rows])
    assert st["n"] == 6 and st["n_failed"] == 0
    assert st["mean"] == pytest.approx(rmse.mean(), rel=1e-12)
    assert st["q50"] == pytest.approx(np.median(rmse), rel=1e-12)
    assert st["worst"] == pytest.approx(rmse.max(), rel=1e-12)
    assert s["run"]["traces"] == {"start": 1, "advance": 1, "finish": 1}
    assert s["results"]["ts"]["fit_rmse"][0] >= 0
    assert os.path.exists(os.path.join(out, "ts_params.npz"))
    for plot in ("rmse_hist.png", "error_band.png"):
        assert os.path.exists(os.path.join(out, "plots", plot))


def _bad(tmp_path, capsys, command, conf, *sets):
    out = str(tmp_path / "bad")
    rc = cli.main(
        [
            command,
            "--config",
            os.path.join(DATA, conf),
            "--out",
            out,
            "--quiet",
            *[a for s in sets for a in ("--set", s)],
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


@pytest.mark.parametrize(
    "command, conf, sets, needle",
    [
        ("grid", "grid_small.toml", ["grid.foo=1"], "grid.foo: unknown"),
        ("grid", "grid_small.toml", ["grid.seeds=0"], "grid.seeds"),
        ("grid", "grid_small.toml", ['grid.mode="diagonal"'], "grid.mode"),
        ("grid", "grid_small.toml", ["execution.chunk_size=0"], "chunk_size"),
        (
            "grid",
            "grid_small.toml",
            ['grid.axes=[{path="g.rho_bb", values=[0.1]}]'],
            "unknown field 'rho_bb'",
        ),
        (
            "grid",
            "grid_small.toml",
            ['grid.axes=[{path="g.alpha_init[7]", values=[0.1]}]'],
            "out of range",
        ),
        ("grid", "grid_small.toml", ['grid.axes=[{path="q.rho_b", values=[0.1]}]'], "dotted path"),
        ("grid", "grid_small.toml", ['grid.axes=[{path="pid.kp", values=[1.0]}]'], "controller"),
        ("grid", "grid_small.toml", ['grid.axes=[{path="g.rho_b", values=[1.5]}]'], "rho_b"),
        (
            "grid",
            "grid_small.toml",
            ['grid.axes=[{path="g.rho_b", start=0.0, stop=0.1, num=3, scale="log"}]'],
            "log",
        ),
        ("grid", "grid_small.toml", ['grid.references=["nope"]'], "grid.references"),
        ("montecarlo", "mc_small.toml", ["montecarlo.gust_onset=[5.0, 1.0]"], "gust_onset"),
        ("montecarlo", "mc_small.toml", ['montecarlo.controllers=["lqr"]'], "controllers"),
        ("grad", "grad_small.toml", ['grad.cost="l1"'], "grad.cost"),
        ("grad", "grad_small.toml", ['grad.params=["g.nu[3]"]'], "out of range"),
        ("grad", "grad_small.toml", ['grad.params=["g.spec.capacity"]'], "dotted path"),
        ("grad", "grad_small.toml", ['grad.line_search="wolfe"'], "grad.line_search"),
        ("grad", "grad_small.toml", ["grad.max_backtracks=-1"], "grad.max_backtracks"),
        ("grad", "grad_small.toml", ['grad.mode="adjoint"'], "grad.mode"),
    ],
)
def test_bad_config_exits_2_with_one_line(tmp_path, capsys, command, conf, sets, needle):
    rc, err = _bad(tmp_path, capsys, command, conf, *sets)
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err


def test_missing_config_file_exits_2(tmp_path, capsys):
    rc = cli.main(["grid", "--config", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not found" in err[0]


def test_parameter_paths():
    cfg = _cfg(grid.SCHEMA, "grid_small.toml")
    setup = studies.build_setup(cfg, "g")
    assert studies.parse_path("g.params.rho_b", "x") == studies.parse_path("g.rho_b", "x")[:0] + (
        "g.params.rho_b",
        "g",
        "rho_b",
        None,
    )
    p = studies.parse_path("g.alpha_init[1]", "x")
    assert (p.section, p.field, p.index) == ("g", "alpha_init", 1)
    assert studies.check_path(setup, p, "x") == 1
    whole = studies.parse_path("g.alpha_init", "x")
    assert studies.check_path(setup, whole, "x") == 3
    assert [e.text for e in studies.entries(setup, whole)] == [
        f"g.alpha_init[{i}]" for i in range(3)
    ]
    sc = loop.Scenario(None, setup.plant_params, None, None)._replace(wind=None)
    pp, cp, _ = studies.apply_paths(
        [p, studies.parse_path("plant.mass", "x")],
        jnp.asarray([7.0, 0.9]),
        setup.plant_params,
        setup.ctrl_params,
        sc,
    )
    np.testing.assert_array_equal(np.asarray(cp.alpha_init)[:, 1], 7.0)
    np.testing.assert_array_equal(
        np.asarray(cp.alpha_init)[:, [0, 2]], np.asarray(setup.ctrl_params.alpha_init)[:, [0, 2]]
    )
    assert float(pp.mass) == 0.9
    with pytest.raises(config.ConfigError, match="rho_b"):
        studies.validate_point(setup, {studies.parse_path("g.rho_b", "x"): 0.0}, "t")


class _Quadratic:
    """A stand-in for grad_eval.Evaluator: cost |θ - target|², no compile; can 'crash'."""

    def __init__(self, target, crash_after=None):
        self.target, self.calls, self.crash_after = np.asarray(target), 0, crash_after

    def value_and_grad(self, theta):
        self.calls += 1
        if self.crash_after is not None and self.calls > self.crash_after:
            raise KeyboardInterrupt("killed")
        d = np.asarray(theta) - self.target
        return float(d @ d), 2 * d

    def forward(self, theta):
        d = np.asarray(theta) - self.target
        return float(d @ d), {}


def test_tuning_resumes_where_it_stopped(tmp_path):
    from sweeps import grad, grad_tune

    cfg = _cfg(
        grad.SCHEMA,
        "grad_pid_small.toml",
        ["grad.tune_steps=6", 'grad.params=["pid.kp", "pid.kd"]'],
    )
    setup, ents, theta0, scales = grad.plan(cfg)
    target = theta0 * 1.3
    whole = studies.Opened(cfg, str(tmp_path / "a"), False, "x")
    os.makedirs(whole.out_dir)
    th_a, loss_a, _ = grad_tune.tune(whole, setup, ents, theta0, scales, _Quadratic(target), True)
    cut = studies.Opened(cfg, str(tmp_path / "b"), True, "x")
    os.makedirs(cut.out_dir)
    with pytest.raises(KeyboardInterrupt):
        grad_tune.tune(cut, setup, ents, theta0, scales, _Quadratic(target, crash_after=2), True)
    ev = _Quadratic(target)
    th_b, loss_b, _ = grad_tune.tune(cut, setup, ents, theta0, scales, ev, True)
    assert ev.calls == 6 - 2  # the two saved steps are not redone
    np.testing.assert_array_equal(th_a, th_b)
    np.testing.assert_array_equal(loss_a, loss_b)
    assert loss_a[-1] < loss_a[0]


class _Rough(_Quadratic):
    """|θ - target|² plus steps of height 0.3·|θ0|² on a grid in θ: a cost whose
    gradient (of the quadratic part) ignores the jumps, as where rule decisions move."""

    def __init__(self, target, pitch, height):
        super().__init__(target)
        self.pitch, self.height = np.asarray(pitch), height

    def _jumps(self, theta):
        return self.height * float(np.sum(np.floor(np.asarray(theta) / self.pitch) % 2))

    def value_and_grad(self, theta):
        c, g = super().value_and_grad(theta)
        return c + self._jumps(theta), g

    def forward(self, theta):
        return super().forward(theta)[0] + self._jumps(theta), {}


@pytest.mark.parametrize("search", ["backtracking", "none"])
def test_backtracking_tuning_never_raises_the_cost(tmp_path, search):
    from sweeps import grad, grad_tune

    cfg = _cfg(
        grad.SCHEMA,
        "grad_pid_small.toml",
        [
            "grad.tune_steps=12",
            'grad.params=["pid.kp", "pid.kd"]',
            'grad.optimizer="adam"',
            "grad.learning_rate=0.3",
            f'grad.line_search="{search}"',
        ],
    )
    setup, ents, theta0, scales = grad.plan(cfg)
    target = theta0 * 1.5
    scale = float(np.sum((theta0 - target) ** 2))
    ev = _Rough(target, pitch=0.07 * theta0, height=0.3 * scale)
    study = studies.Opened(cfg, str(tmp_path / search), False, "x")
    os.makedirs(study.out_dir)
    _, losses, _ = grad_tune.tune(study, setup, ents, theta0, scales, ev, True)
    rises = np.diff(losses) > 0
    if search == "backtracking":
        assert not rises.any(), losses
        assert losses[-1] < 0.5 * losses[0], losses
    else:  # the same steps without the search do rise: not vacuous
        assert rises.any(), losses


def test_a_study_without_matplotlib_says_it_skipped_the_plots(tmp_path, monkeypatch, capsys):
    """Plots asked for, matplotlib missing: the study finishes (exit 0, results written),
    one line says the plots were skipped, and no plots folder appears."""
    from sweeps import plotting

    monkeypatch.setattr(plotting, "_installed", lambda: False)
    out = tmp_path / "g"
    rc = cli.main(
        [
            "grid",
            "--config",
            os.path.join(DATA, "grid_pid_small.toml"),
            "--out",
            str(out),
            "--quiet",
            "--set",
            "output.plots=true",
        ]
    )
    assert rc == 0
    assert plotting.SKIPPED in capsys.readouterr().out.splitlines()
    assert (out / "results.csv").is_file() and not (out / "plots").exists()
