"""The ablation study: its checks come before anything runs, its tuning procedure finds
an optimum, its comparisons count what they say, and a tiny run writes every output."""

import csv
import json

import jax.numpy as jnp
import numpy as np
import pytest

from sweeps import ablation, ablation_report, ablation_tuning, cli, lawtune
from sweeps.config import load, packaged


def _cfg(*sets):
    return load(ablation.SCHEMA, packaged("ablation_fwmav.toml"), list(sets))


@pytest.mark.parametrize(
    "plant, override, field",
    [
        ("fwmav", 'ablation.heldout=["ho_chirp_a1", "custom"]', "ablation.heldout"),
        ("fwmav", 'ablation.conditions=["none", "rain"]', "ablation.conditions"),
        ("fwmav", "ablation.window=7.0", "ablation.window"),
        ("fwmav", "tune.horizon=0.01", "tune.horizon"),
        ("fwmav", "tune.alpha_range=[1.0, 0.1]", "tune.alpha_range"),
        ("fwmav", "tune.starts=0", "tune.starts"),
        ("fwmav", "tune.learner=alpha", "tune.learner"),
        ("fwmav", "tune.nu_range=[0.0, 1.0]", "tune.nu_range"),
        ("fwmav", 'tune.conditions=["none", "hail"]', "tune.conditions"),
        ("fwmav", "tune.conditions=[]", "tune.conditions"),
        ("fwmav", 'tune.conditions=["gust", "gust"]', "tune.conditions"),
        ("fwmav", 'ablation.variants=["g_full", "g_nope"]', "ablation.variants"),
        ("fwmav", 'g.spec.learn=["alpha", "rules"]', "learn"),
        # a run names a reference per channel; no channel's id may be in both sets
        (
            "hexacopter",
            'ablation.heldout=["z=hexa_alt_ho_chirp;roll=hexa_roll_step5"]',
            "ablation.heldout",
        ),
        ("hexacopter", 'ablation.train=["yaw=hexa_alt_step2"]', "ablation.train[0]"),
        (
            "hexacopter",
            'ablation.heldout=["z=hexa_alt_ho_chirp;pitch=nope"]',
            "ablation.heldout[0]",
        ),
    ],
)
def test_bad_config_is_one_line_before_anything_runs(plant, override, field, tmp_path, capsys):
    out = tmp_path / "out"
    rc = cli.main(["ablation", "--plant", plant, "--out", str(out), "--set", override])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and field in err[0], err
    assert not out.exists()


class _Params:
    def __init__(self, x):
        self.x = x

    def _replace(self, **kw):
        return _Params(kw["x"])


def test_tuner_finds_the_optimum_of_a_known_cost():
    best_true = np.array([0.3, 2.0, 0.05])

    def cost(base, values, scenarios):  # [G, n_ch, d] -> [G, n_ch]
        return jnp.sum(jnp.log(values / best_true[None, None, :]) ** 2, axis=-1)

    axes = [lawtune.Axis("x", j, 0.1, 2.0) for j in range(3)]
    best, c, n = lawtune.tune(
        cost, _Params(jnp.zeros((1, 3))), axes, None, points=5, rounds=6, shrink=2.0
    )
    np.testing.assert_allclose(best[0], best_true, rtol=0.15)
    assert n == 6 * 125
    assert lawtune.axis_points(5, 5) ** 5 <= 2 * 5**3


def test_several_channels_are_tuned_jointly():
    """Channel 0's cost is lowest where its value equals channel 1's; channel 1's optimum
    is 2. Tuned one grid point for all channels at once, channel 0 would see a cost of 0
    everywhere; tuned jointly it follows channel 1 to 2, and the reported costs are those
    of the returned combination."""

    def cost(base, values, scenarios):  # [G, 2, 1] -> [G, 2]
        lv = jnp.log(values[..., 0])
        return jnp.stack([(lv[:, 0] - lv[:, 1]) ** 2, (lv[:, 1] - jnp.log(2.0)) ** 2], axis=1)

    axes = [lawtune.Axis("x", 0, 0.3, 1.0)]
    best, c, n = lawtune.tune(
        cost, _Params(jnp.zeros((2, 1))), axes, None, points=2, rounds=8, shrink=1.5
    )
    np.testing.assert_allclose(best[:, 0], [2.0, 2.0], rtol=0.05)
    np.testing.assert_allclose(
        c, np.asarray(cost(None, jnp.asarray(best[None]), None))[0], rtol=1e-6
    )
    g = lawtune.axis_points(2, 1)
    assert n == 8 * 2 * (g + 1)  # per round, per channel: its grid and the incumbent


def test_each_channel_starts_from_its_own_centre():
    """A per-channel centre is where each channel's first grid sits (a span of ~0 keeps
    the tuner there)."""
    centre = np.array([[0.3, 5.0], [3.0, 0.02]])  # [n_ch, d]

    def cost(base, values, scenarios):
        return jnp.sum(jnp.log(values / centre[None]) ** 2, axis=-1)

    axes = [lawtune.Axis("x", j, tuple(centre[:, j]), 1e-9) for j in range(2)]
    best, c, _ = lawtune.tune(
        cost, _Params(jnp.zeros((2, 2))), axes, None, points=2, rounds=1, shrink=2.0
    )
    np.testing.assert_allclose(best, centre, rtol=1e-6)


def _two_basins(lx):
    """A broad shallow well (0.5 at log10 x = 2/7) and a narrow deep one (0 at -1.2) that
    the first grid of a 2-decade half-span at 8 points only grazes (0.57 at its nearest
    grid point, 0.53 beside the broad well's)."""
    broad = 0.5 + 0.1 * (lx - 2.0 / 7.0) ** 2
    narrow = 1.0 - jnp.exp(-(((lx + 1.2) / 0.25) ** 2))
    return jnp.minimum(broad, narrow)


@pytest.mark.parametrize("n_ch", [1, 2])
def test_several_starts_find_the_basin_a_first_round_tie_hides(n_ch):
    """With one start the tuner refines the first round's best point into the broad well;
    with two it also refines the best point two grid steps away, which lies in the deep
    well, and keeps that end. Each channel's cost is its own value's here; with two
    channels, start k takes each channel's k-th point."""

    def cost(base, values, scenarios):  # [G, n_ch, 1] -> [G, n_ch]
        return _two_basins(jnp.log10(values[..., 0]))

    axes = [lawtune.Axis("x", 0, 1.0, 2.0)]
    one, c1, n1 = lawtune.tune(
        cost, _Params(jnp.zeros((n_ch, 1))), axes, None, points=2, rounds=3, shrink=4.0
    )
    two, c2, n2 = lawtune.tune(
        cost, _Params(jnp.zeros((n_ch, 1))), axes, None, points=2, rounds=3, shrink=4.0, starts=2
    )
    np.testing.assert_allclose(np.log10(one[:, 0]), 2.0 / 7.0, atol=0.05)
    np.testing.assert_allclose(np.log10(two[:, 0]), -1.2, atol=0.02)
    assert np.all(c1 > 0.49) and np.all(c2 < 0.01)
    g = lawtune.axis_points(2, 1) + (n_ch > 1)  # several channels fly the incumbent too
    merge = 2 * n_ch if n_ch > 1 else 0  # each channel tries both ends
    assert n1 == 3 * n_ch * g and n2 == (1 + 2 * 2) * n_ch * g + merge


def test_each_channel_keeps_the_end_best_for_itself():
    """Channel 0's deep well is found by its second start, channel 1's only well by its
    first: the start of lowest mean cost is the second, whose channel 1 ends half a
    decade short of its optimum, and the last pass gives channel 1 the first end."""

    def cost(base, values, scenarios):  # [G, 2, 1] -> [G, 2]
        lx = jnp.log10(values[..., 0])
        return jnp.stack([_two_basins(lx[:, 0]), 0.1 * (lx[:, 1] - 2.0 / 7.0) ** 2], axis=1)

    axes = [lawtune.Axis("x", 0, 1.0, 2.0)]
    best, c, _ = lawtune.tune(
        cost, _Params(jnp.zeros((2, 1))), axes, None, points=2, rounds=3, shrink=4.0, starts=2
    )
    np.testing.assert_allclose(np.log10(best[:, 0]), [-1.2, 2.0 / 7.0], atol=0.02)
    assert np.all(c < 0.01)


def test_starts_change_nothing_in_a_single_round_or_a_single_basin():
    """One round has nothing to refine; on a cost with one basin every start ends at
    the same optimum."""

    def cost(base, values, scenarios):
        return jnp.sum(jnp.log(values / 0.3) ** 2, axis=-1)

    axes = [lawtune.Axis("x", j, 1.0, 2.0) for j in range(2)]
    args = (cost, _Params(jnp.zeros((1, 2))), axes, None)
    a = lawtune.tune(*args, points=3, rounds=1, shrink=2.0)
    b = lawtune.tune(*args, points=3, rounds=1, shrink=2.0, starts=4)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[2] == b[2]
    c = lawtune.tune(*args, points=3, rounds=5, shrink=2.0, starts=3)
    np.testing.assert_allclose(c[0][0], [0.3, 0.3], rtol=0.1)
    assert c[2] > a[2]


def test_the_last_pass_is_kept_only_if_it_lowers_the_mean_cost():
    """Channel 0 prefers end B's value for itself, which costs channel 1 more than
    channel 0 gains: the pass's result has a higher mean cost and end A is kept."""

    def fly(grid):  # [K, 2, 1] -> [K, 2]
        x0, x1 = grid[:, 0, 0], grid[:, 1, 0]
        return np.stack([x0, x1 + 10.0 * (1.0 - x0)], axis=1)

    a, b = np.array([[1.0], [0.0]]), np.array([[0.9], [3.0]])
    cost_a = fly(a[None])[0]
    best, cost = lawtune._merge(fly, a, cost_a, [a, b])
    np.testing.assert_array_equal(best, a)
    np.testing.assert_array_equal(cost, cost_a)

    def fly_free(grid):  # no coupling: the pass takes each channel's best
        return grid[..., 0] * np.array([1.0, -1.0])

    best, cost = lawtune._merge(fly_free, a, fly_free(a[None])[0], [a, b])
    np.testing.assert_array_equal(best, [[0.9], [3.0]])


def _fake_results(rmse, n_win=2):
    """Results of len(rmse) runs on 2 channels (rmse [runs, 2]) with flat diagnostics."""
    r = np.asarray(rmse, float)
    z = np.zeros((len(r), n_win, 2))
    diag = {
        k: z
        for k in (
            "sum_u_arc2",
            "sum_u_g2",
            "sum_u2",
            "G_trace",
            "G_min_eig",
            "n_rules",
            "n_grown",
            "n_pruned",
            "n_merged",
        )
    }
    diag["alpha"] = np.zeros((len(r), n_win, 2, 3))
    return dict(
        idx=list(range(len(r))), rmse=r, late=r / 2, diverged=np.zeros(len(r), bool), diag=diag
    )


def test_a_channel_is_scored_on_the_runs_that_name_it(tmp_path):
    """Three runs name channel a, channel b and both: each channel's rows, comparisons
    and tables hold its own runs only (units are never mixed)."""
    runs = [
        ("heldout", "a=r1", "none"),
        ("heldout", "b=r2", "none"),
        ("heldout", "a=r3;b=r4", "none"),
    ]
    run_ch = [[0], [1], [0, 1]]
    results = {
        "g_full": _fake_results([[1.0, 9.0], [9.0, 10.0], [3.0, 30.0]]),
        "fixed_law": _fake_results([[2.0, 9.0], [9.0, 20.0], [3.0, 20.0]]),
    }
    rows_ = ablation_report.rows(results, runs, 1.0, 0.5, ("a", "b"), run_ch)
    assert [(r["reference"], r["channel"], r["rmse"]) for r in rows_[:4]] == [
        ("a=r1", "a", 1.0),
        ("b=r2", "b", 10.0),
        ("a=r3;b=r4", "a", 3.0),
        ("a=r3;b=r4", "b", 30.0),
    ]
    assert len(rows_) == 8
    a = ablation_report.compare(
        ablation_report.of_channel(rows_, "a"), "g_full", "fixed_law", "heldout"
    )
    b = ablation_report.compare(
        ablation_report.of_channel(rows_, "b"), "g_full", "fixed_law", "heldout"
    )
    assert (a["mean"], a["against"], a["wins"]) == (2.0, 2.5, 0.5)
    assert (b["mean"], b["against"], b["wins"]) == (20.0, 20.0, 0.5)

    class Plant:
        name, channels = "two", ("a", "b")

    p = dict(
        plant=Plant,
        runs=runs,
        run_channels=run_ch,
        steps=100,
        dt=0.01,
        window=50,
        late_after=0.5,
        tune_conds=["none", "gust"],
        starts=2,
    )
    tables = ablation_report.write(tmp_path, rows_, results, p, list(results), {"a=r1": 0.5})
    assert set(tables["channels"]) == {"a", "b"}
    assert tables["channels"]["b"]["sets"]["heldout"]["g_full"]["mean"] == 20.0
    md = (tmp_path / "ablation.md").read_text()
    assert "## heldout set, b" in md and "| r4 | none | - | 30.0000 | 20.0000 |" in md
    assert "| r1 | none | 0.500 | 1.0000 | 2.0000 |" in md
    assert "tuned on the training set under none, gust (2 starts)" in md


def _rows(values, prunes=(0.0, 5.0, 0.0, 0.0)):
    return [
        dict(
            variant=v,
            reference=f"r{i}",
            set="heldout",
            condition="none",
            channel="z",
            rmse=x,
            rmse_late=x,
            final_rules=3,
            max_prunes_per_100s_late=prunes[i],
        )
        for v, xs in values.items()
        for i, x in enumerate(xs)
    ]


def test_targets_count_what_they_say():
    rows = _rows(
        {
            "g_full": [0.9, 0.9, 1.1, 0.5],
            "fixed_law": [1.0, 1.0, 1.0, 1.0],
            "fixed_ff_fb": [0.9, 1.0, 1.0, 1.0],
            "g_all_frozen": [2.0] * 4,
            "oracle": [0.8, 0.8, 0.8, 0.8],
        }
    )
    t = ablation_report.targets(rows)
    assert t["vs_fixed_law"]["change_pct"] == pytest.approx(-15.0)
    assert t["vs_fixed_law"]["wins"] == 0.75 and not t["vs_fixed_law"]["met"]
    assert t["vs_fixed_ff_fb"]["change_pct"] == pytest.approx(100 * (0.85 / 0.975 - 1))
    assert t["hindsight"]["gap_closed"] == pytest.approx(0.15 / 0.2)
    assert t["ers"]["met"]
    rows[1]["max_prunes_per_100s_late"] = 5.5
    assert not ablation_report.targets(rows)["ers"]["met"]


def test_an_oracle_above_the_fixed_law_leaves_no_gap():
    """The oracle tunes over the tuning's horizon, so on a reference that changes later
    it can lose to the fixed law: then there is no gap (None in summary.json, which
    stays strict JSON) and the target row says so."""
    rows = _rows({"g_full": [0.9] * 4, "fixed_law": [1.0] * 4, "oracle": [1.2] * 4})
    h = ablation_report.targets(rows)["hindsight"]
    assert h["gap_closed"] is None and h["met"] is False
    json.dumps(h, allow_nan=False)
    text = dict((r[0], r[1]) for r in ablation_report._target_rows({"hindsight": h}))
    assert text["half the hindsight gap closed"] == "oracle +20.0 %, not below fixed_law: no gap"


def test_late_prunes_count_only_after_late_and_over_the_late_span():
    # cumulative prunes at the ends of 10 s windows: 0-10 s: 3, 10-20 s: 2, 20-30 s: 1
    pr = np.array([3, 5, 6, 6], float)[None, :, None]
    count, rate = ablation_report.late_prunes({"n_pruned": pr}, 10.0, 20.0)
    assert count[0, 0] == 1 and rate[0, 0] == pytest.approx(5.0)  # 1 in 20 s, not 1 in 10
    # 300 s of 10 s windows, late after 20 s: one prune in every window from 100 s on
    pr = np.concatenate([np.zeros(10), np.arange(1, 21)])[None, :, None]
    count, rate = ablation_report.late_prunes({"n_pruned": pr}, 10.0, 20.0)
    assert count[0, 0] == 20 and rate[0, 0] == pytest.approx(10.0)  # 10 in any 100 s
    count, rate = ablation_report.late_prunes({"n_pruned": pr}, 10.0, 300.0)
    assert count[0, 0] == 0 and rate[0, 0] == 0.0


VARIANTS = ("g_full", "g_frozen_alpha", "fixed_law", "oracle")  # a subset: four compiles


TINY = [
    "--quick",
    "--quiet",
    "--no-plots",
    "--set",
    "experiment.quick_horizon=0.4",
    "--set",
    "ablation.window=0.2",
    "--set",
    "tune.quick_points=2",
    "--set",
    "tune.quick_rounds=1",
    "--set",
    'ablation.train=["step_0_10", "tr_sine02_a2"]',
    "--set",
    'ablation.heldout=["ho_chirp_a1"]',
    "--set",
    'ablation.conditions=["none", "gust"]',
    "--set",
    f"ablation.variants={list(VARIANTS)!r}".replace("'", '"'),
]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation") / "ab"
    assert cli.main(["ablation", "--out", str(out), *TINY]) == 0
    return out


def test_tiny_run_writes_every_output(tiny):
    """A few steps of a subset of the variants (the full set is the same code per kind)."""
    out = tiny
    rows = list(csv.DictReader((out / "ablation.csv").open()))
    n_runs = 2 * 2 + 1 * 2
    assert len(rows) == 3 * n_runs + 2  # the oracle flies the held-out runs only
    assert {r["variant"] for r in rows} == set(VARIANTS)
    assert {r["set"] for r in rows} == {"train", "heldout"}
    assert {r["reference"] for r in rows if r["set"] == "heldout"} == {"ho_chirp_a1"}
    assert all(np.isfinite(float(r["rmse"])) for r in rows)
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["traces"] == {v: 1 for v in VARIANTS}
    assert set(s["results"]["tuning"]) == {"fixed_law", "g_full", "oracle"}
    d = np.load(out / "diagnostics.npz")
    assert d["g_full/alpha"].shape == (n_runs, 2, 1, 3)  # runs, windows, channels, α
    frozen = d["g_frozen_alpha/alpha"]
    np.testing.assert_array_equal(frozen, np.broadcast_to(frozen[:, :1], frozen.shape))
    g = s["run"]["config"]["g"]
    bound = g["params"]["g0"] * g["spec"]["capacity"] * (1 + len(g["spec"]["consequent_inputs"]))
    assert np.all(d["g_full/G_trace"] <= bound + 1e-9) and np.all(d["g_full/G_min_eig"] > 0)
    assert np.all(np.isnan(d["fixed_law/G_trace"]))
    assert "Targets (held-out set)" in (out / "ablation.md").read_text()


def test_a_killed_ablation_resumes_with_its_tuned_laws_and_batches_kept(
    tiny, tmp_path, monkeypatch, capsys
):
    """Killed in the second tuning, then in the second variant's batch: each `--resume`
    keeps what was done (the first law is not tuned again; the first variant is traced,
    compiled and run 0 times) and the study ends with the uninterrupted run's outputs."""
    out = tmp_path / "ab"
    tune, evaluate = lawtune.tune, ablation.evaluate

    def killed_on(n, real):
        calls = []

        def f(*args, **kw):
            calls.append(1)
            if len(calls) == n:
                raise KeyboardInterrupt
            return real(*args, **kw)

        return f, calls

    monkeypatch.setattr(lawtune, "tune", killed_on(2, tune)[0])
    assert cli.main(["ablation", "--out", str(out), *TINY]) == 130
    assert capsys.readouterr().err.strip() == (
        f"interrupted; 1 tuned laws kept; resume with --resume {out}"
    )
    counting, tuned = killed_on(0, tune)
    monkeypatch.setattr(lawtune, "tune", counting)
    monkeypatch.setattr(ablation, "evaluate", killed_on(2, evaluate)[0])
    assert cli.main(["ablation", "--resume", str(out), "--quiet", "--no-plots"]) == 130
    assert capsys.readouterr().err.strip() == (
        f"interrupted; 1 of {len(VARIANTS)} variant batches (and every tuned law) kept; "
        f"resume with --resume {out}"
    )
    laws = json.loads((tiny / "summary.json").read_text())["results"]["tuning"]
    n_tunes = len(laws) - 1 + len(laws["oracle"]["per_reference"])
    assert len(tuned) == n_tunes - 1
    monkeypatch.setattr(ablation, "evaluate", evaluate)
    assert cli.main(["ablation", "--resume", str(out), "--quiet", "--no-plots"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["traces"] == {v: int(v != VARIANTS[0]) for v in VARIANTS}
    assert s["run"]["resumed"] is True and len(tuned) == n_tunes - 1
    assert (out / "ablation.csv").read_text() == (tiny / "ablation.csv").read_text()
    whole = json.loads((tiny / "summary.json").read_text())["results"]
    assert _numbers(s["results"]) == _numbers(whole)


def _numbers(results):
    """The results without wall times (a kept law reports the time of its own tuning)."""

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k != "wall_s"}
        return x

    return strip(json.loads(json.dumps(results)))


def test_kept_laws_are_this_studys_intact_entries_only(tmp_path, capsys):
    entry = {"best": [[1.0, 2.0, 3.0]], "evaluations": 8, "wall_s": 0.5}
    kept = ablation.Kept(tmp_path, "sid", resume=False)
    kept.put("fixed_law", entry)
    kept.put("g_full", {**entry, "best": None})
    assert ablation.Kept(tmp_path, "sid", resume=True).laws == {"fixed_law": entry}
    assert ablation.Kept(tmp_path, "other", resume=True).laws == {}
    assert ablation.Kept(tmp_path, "sid", resume=False).laws == {}
    capsys.readouterr()
    (tmp_path / ablation.TUNED).write_text("{ not json")
    assert ablation.Kept(tmp_path, "sid", resume=True).laws == {}
    assert capsys.readouterr().err.strip() == (
        f"note: tuned.json in {tmp_path}: damaged (not a JSON object); tuning every law again"
    )


def test_the_learner_can_be_tuned_on_its_leak_instead_of_its_rates(tmp_path):
    """tune.learner = "nu": g_full's tuning searches ν (at the configured γ), and the
    paper-laws variant, which has no leak, still searches γ."""
    out = tmp_path / "ab"
    assert (
        cli.main(
            [
                "ablation",
                "--out",
                str(out),
                *TINY[:-2],
                "--set",
                "tune.learner=nu",
                "--set",
                'ablation.variants=["fixed_law", "g_full", "g_paper_laws"]',
            ]
        )
        == 0
    )
    laws = json.loads((out / "tuned.json").read_text())["laws"]
    assert laws["g_full"]["axes"] == ["nu[0]", "nu[1]", "nu[2]"]
    assert laws["g_paper_laws"]["axes"] == ["gamma[0]", "gamma[1]", "gamma[2]"]
    nu_lo, nu_hi = ablation.SCHEMA["tune"]["nu_range"]
    assert all(nu_lo * 0.999 <= v <= nu_hi * 1.001 for v in laws["g_full"]["best"][0])


@pytest.fixture(scope="module")
def seeded_run(tmp_path_factory):
    """One tiny run of the fixed law and both learners seeded from it."""
    out = tmp_path_factory.mktemp("seeded") / "ab"
    assert (
        cli.main(
            [
                "ablation",
                "--out",
                str(out),
                *TINY[:-2],
                "--set",
                'ablation.variants=["fixed_law", "g_seeded", "g_seeded_gradient"]',
            ]
        )
        == 0
    )
    return out


def test_the_seeded_learner_starts_from_and_stays_above_the_fixed_laws_gains(seeded_run):
    """g_seeded: the learner whose α starts at fixed_law's tuned gains and never falls
    below them; its tuning searches γ. `seeded` raises α_max where the fixed law's α
    lies above it."""
    out = seeded_run
    laws = json.loads((out / "tuned.json").read_text())["laws"]
    assert laws["g_seeded"]["axes"] == ["gamma[0]", "gamma[1]", "gamma[2]"]
    fixed = np.asarray(laws["fixed_law"]["best"])  # [n_ch, 3]
    alpha = np.load(out / "diagnostics.npz")["g_seeded/alpha"]  # runs, windows, ch, 3
    assert np.all(alpha >= fixed * (1 - 1e-6))
    assert np.any(alpha > fixed * (1 + 1e-3))  # it does adapt
    p = ablation.prepare(_cfg(), quick=True)
    base = p["variants_g"]["g_seeded"][1]
    high = jnp.asarray([[1.0, 50.0, 0.5]])
    sd = ablation_tuning.seeded(base, high)
    np.testing.assert_array_equal(sd.alpha_init, high)
    np.testing.assert_array_equal(sd.alpha_min, high)
    np.testing.assert_array_equal(sd.alpha_max, np.maximum(np.asarray(base.alpha_max), high))
    np.testing.assert_allclose(
        ablation_tuning.seeded(base, high, 0.1).alpha_min, 0.1 * high, rtol=1e-6
    )


def test_the_seeded_gradient_learner_can_lower_its_gains_to_its_floor(seeded_run):
    """g_seeded_gradient: started at fixed_law's tuned gains under the sign-carrying α
    law, floored at a tenth of them, so (unlike g_seeded) it can lower a gain."""
    out = seeded_run
    laws = json.loads((out / "tuned.json").read_text())["laws"]
    assert laws["g_seeded_gradient"]["axes"] == ["gamma[0]", "gamma[1]", "gamma[2]"]
    fixed = np.asarray(laws["fixed_law"]["best"])
    alpha = np.load(out / "diagnostics.npz")["g_seeded_gradient/alpha"]
    assert np.all(alpha >= 0.1 * fixed * (1 - 1e-6))
    assert np.any(alpha < fixed * (1 - 1e-3))  # the sign-carrying law lowers
    assert np.all(np.load(out / "diagnostics.npz")["g_seeded/alpha"] >= fixed * (1 - 1e-6))


def test_tiny_hexacopter_run_scores_each_named_loop(tmp_path):
    """The hexacopter's runs name several loops, all five tuned jointly: every named loop
    gets its rows, its tables and its diagnostics (one variant: the fixed law)."""
    out = tmp_path / "ab"
    assert (
        cli.main(
            [
                "ablation",
                "--plant",
                "hexacopter",
                "--out",
                str(out),
                "--quick",
                "--quiet",
                "--no-plots",
                "--set",
                "experiment.quick_horizon=0.1",
                "--set",
                "ablation.window=0.05",
                "--set",
                "tune.quick_points=2",
                "--set",
                "tune.quick_rounds=1",
                "--set",
                'ablation.train=["z=hexa_alt_step2;roll=hexa_roll_step5"]',
                "--set",
                'ablation.heldout=["z=hexa_alt_ho_chirp;pitch=hexa_pitch_ho_sq005_a8"]',
                "--set",
                'ablation.conditions=["none"]',
                "--set",
                'ablation.variants=["fixed_law"]',
            ]
        )
        == 0
    )
    rows = list(csv.DictReader((out / "ablation.csv").open()))
    assert [(r["set"], r["channel"]) for r in rows] == [
        ("train", "z"),
        ("train", "roll"),
        ("heldout", "z"),
        ("heldout", "pitch"),
    ]
    s = json.loads((out / "summary.json").read_text())
    assert set(s["results"]["tables"]["channels"]) == {"z", "roll", "pitch"}
    assert np.asarray(s["results"]["tuning"]["fixed_law"]["best"]).shape == (5, 3)
    d = np.load(out / "diagnostics.npz")
    assert d["fixed_law/alpha"].shape == (2, 2, 5, 3)
    md = (out / "ablation.md").read_text()
    assert "## heldout set, pitch" in md and "| hexa_pitch_ho_sq005_a8 | none | - |" in md


@pytest.mark.parametrize("plant", ["fwmav", "hexacopter"])
def test_the_paper_laws_variant_has_no_leak_on_any_channel(plant):
    """`g_paper_laws` drops our additions from the shared params and from every channel's
    overrides (the hexacopter's loops set their own ν): the print's laws, no leak."""
    from sweeps import ablation_setup, build

    cfg = load(ablation.SCHEMA, packaged(f"ablation_{plant}.toml"), ["g.params.omega_leak=0.2"])
    built, _, dt = build.build_plant(cfg["experiment"], cfg["plant"])
    variants = ablation_setup._learner_variants(cfg, built, dt)
    full, paper = variants["g_full"][1], variants["g_paper_laws"][1]
    assert np.all(np.asarray(paper.nu) == 0) and np.all(np.asarray(paper.g_leak) == 0)
    assert np.all(np.asarray(paper.omega_sat_leak) == 0) and np.all(paper.omega_leak == 0)
    np.testing.assert_allclose(np.asarray(full.omega_leak), 0.2, rtol=1e-6)
    assert np.any(np.asarray(full.nu) > 0)
    np.testing.assert_array_equal(paper.alpha_max, full.alpha_max)  # the same α box
