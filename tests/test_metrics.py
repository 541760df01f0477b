"""Metrics: closed-form rise/settling times, RMSE, NaN rules, summarize under jit/vmap."""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gcjax import metrics as M
from gcjax import references as R
from plants_jax.altitude_references import REFERENCES as ALT_REFS

STEP_INFO = jax.jit(M.step_info)
SUMMARIZE = jax.jit(M.summarize)
REF = jax.jit(R.reference)
VREF = jax.jit(jax.vmap(R.reference, in_axes=(None, 0)))
TAU = 0.5
T_GRID = jnp.linspace(0.0, 100.0, 20_001)  # shared so the jitted summarize compiles once
NO_RULES = jnp.zeros(T_GRID.shape, jnp.int32)


def lag_response(name, t, tau=TAU):
    """Exact first-order lag y' = (r - y)/tau from y(0) = 0 for a piecewise-constant r."""
    r, _ = REF(t, R.make_reference(name, ALT_REFS))
    r = np.asarray(r)
    y = np.zeros_like(r)
    dt = np.diff(t)
    for i in range(1, len(t)):  # exact for r constant over [t_{i-1}, t_i)
        y[i] = r[i - 1] + (y[i - 1] - r[i - 1]) * math.exp(-dt[i - 1] / tau)
    return jnp.asarray(r), jnp.asarray(y)


def test_first_order_lag_closed_form():
    t = T_GRID
    y = 1.0 - jnp.exp(-t / TAU)
    si = STEP_INFO(t, y, 0.0, 1.0)
    assert float(si["rise_time"]) == pytest.approx(TAU * math.log(9), abs=1e-5)
    assert float(si["settling_time"]) == pytest.approx(TAU * math.log(50), abs=1e-5)
    assert float(si["t10"]) == pytest.approx(-TAU * math.log(0.9), abs=1e-5)


def test_falling_delayed_step_measured_from_t0():
    t0, ts = 2.0, 7.0
    t = T_GRID + t0
    y = 3.0 - 2.0 * jnp.where(t >= ts, 1.0 - jnp.exp(-(t - ts) / TAU), 0.0)
    si = STEP_INFO(t, y, 3.0, 1.0)
    assert float(si["rise_time"]) == pytest.approx(TAU * math.log(9), abs=1e-5)
    assert float(si["settling_time"]) == pytest.approx(ts - t0 + TAU * math.log(50), abs=1e-5)


def test_nan_cases_and_zero_settling():
    t = T_GRID
    slow = 0.5 * (1.0 - jnp.exp(-t))  # never reaches 90 % of 1
    si = STEP_INFO(t, slow, 0.0, 1.0)
    assert np.isnan(si["rise_time"]) and np.isnan(si["settling_time"]) and np.isnan(si["t90"])
    osc = 1.0 + 0.5 * jnp.sin(3 * t)  # rises at once, never settles
    si = STEP_INFO(t, osc, 0.0, 1.0)
    assert np.isfinite(si["rise_time"]) and np.isnan(si["settling_time"])
    flat = jnp.ones_like(t)  # Δ = 0: undefined
    si = STEP_INFO(t, flat, 1.0, 1.0)
    assert all(np.isnan(v) for v in si.values())
    inside = 1.0 + 0.001 * jnp.sin(t)  # inside the band from t[0]
    assert float(STEP_INFO(t, inside, 0.0, 1.0)["settling_time"]) == 0.0


def test_rmse_known_signals():
    t = jnp.linspace(0.0, 10.0, 100_000, endpoint=False)
    assert float(M.rmse(jnp.sin(2 * jnp.pi * t), 0.0 * t)) == pytest.approx(
        1 / math.sqrt(2), rel=1e-9
    )
    assert float(M.rmse(t * 0 + 3.0, t * 0 + 1.0)) == pytest.approx(2.0)
    mask = t >= 5.0
    e = jnp.where(mask, 1.0, 100.0)
    assert float(M.rmse(e, 0.0 * t, mask)) == pytest.approx(1.0)
    assert np.isnan(M.rmse(e, 0 * t, jnp.zeros_like(mask)))


def test_rules_at():
    t = jnp.arange(10.0)
    nr = jnp.asarray([0, 1, 1, 2, 2, 2, 3, 3, 3, 3])
    np.testing.assert_array_equal(M.rules_at(t, nr, [-1.0, 0.0, 2.5, 3.0, 100.0]), [0, 0, 1, 2, 3])


@pytest.fixture(scope="module")
def step_runs():
    t = T_GRID
    return t, {
        n: lag_response(n, np.asarray(t))
        for n in ("step_5_10", "step_0_10", "step_m5_5", "const10")
    }


def test_step_5_10_rise_is_about_21s(step_runs):
    """y_init = y(0), y_final = final reference: the two-step rise spans both steps,
    the order of the paper's 21.2 s."""
    t, runs = step_runs
    r, y = runs["step_5_10"]
    s = SUMMARIZE(t, y, r, 0 * y, NO_RULES, R.make_reference("step_5_10", ALT_REFS))
    y20 = 5 * (1 - math.exp(-20 / TAU))
    t10 = -TAU * math.log(1 - 1.0 / 5)
    t90 = 20 + TAU * math.log((10 - y20) / 1.0)
    assert float(s["rise_time"]) == pytest.approx(t90 - t10, abs=1e-3)
    assert 20.0 < float(s["rise_time"]) < 22.0
    assert float(s["settling_time"]) == pytest.approx(
        20 + TAU * math.log((10 - y20) / 0.2), abs=1e-3
    )
    # MATLAB's |y - y_final| band and the tracking band |y - r| agree on step references
    si = STEP_INFO(t, y, 0.0, 10.0, r)
    assert float(si["settling_time"]) == pytest.approx(float(s["settling_time"]), abs=1e-9)


def test_single_step_references(step_runs):
    t, runs = step_runs
    for name, rise, settle in (
        ("step_0_10", TAU * math.log(9), 20 + TAU * math.log(50)),
        ("const10", TAU * math.log(9), TAU * math.log(50)),
    ):
        r, y = runs[name]
        s = SUMMARIZE(t, y, r, 0 * y, NO_RULES, R.make_reference(name, ALT_REFS))
        assert float(s["rise_time"]) == pytest.approx(rise, abs=2e-3), name
        assert float(s["settling_time"]) == pytest.approx(settle, abs=2e-3), name
    # -5 -> 5 from y(0) = 0: Δ = 5 (the table's max amplitude); y dips to -5 first,
    # so the 10 % level (0.5 m) is first reached only after the second step.
    r, y = runs["step_m5_5"]
    s = SUMMARIZE(t, y, r, 0 * y, NO_RULES, R.make_reference("step_m5_5", ALT_REFS))
    assert 20.0 < float(s["t10"]) < float(s["t90"]) < 22.0
    assert float(s["rise_time"]) < 2.0


def test_non_step_settles_on_tracking_band():
    """custom: Δ = peak 2 - y(0) = 1.5, settling when |r - y| <= 2 % of 1.5 for good."""
    t = T_GRID
    p = R.make_reference("custom", ALT_REFS)
    r, _ = REF(t, p)
    y = r + 0.5 * jnp.exp(-t)
    s = SUMMARIZE(t, y, r, 0 * y, NO_RULES, p)
    assert float(s["settling_time"]) == pytest.approx(math.log(0.5 / 0.03), abs=1e-4)
    assert np.isfinite(s["rise_time"])


def test_summarize_fields_and_nonfinite():
    t = T_GRID
    n = t.shape[0]
    y = 1 - jnp.exp(-t)
    u = jnp.sin(t) * 3.0
    nr = jnp.minimum(jnp.arange(n) // 1000, 4).astype(jnp.int32)
    info = {
        "grew": jnp.diff(nr, prepend=0) > 0,
        "pruned": jnp.zeros(n, bool),
        "merged": jnp.arange(n) == 50,
    }
    s = jax.jit(M.summarize)(t, y, jnp.ones_like(t), u, nr, R.make_reference("step", a1=1.0), info)
    assert int(s["final_rules"]) == 4 and int(s["max_rules"]) == 4
    assert float(s["mean_rules"]) == pytest.approx(float(jnp.mean(nr)))
    assert float(s["max_abs_u"]) == pytest.approx(float(jnp.max(jnp.abs(u))))
    assert int(s["n_grown"]) == 4 and int(s["n_pruned"]) == 0 and int(s["n_merged"]) == 1
    assert not bool(s["nonfinite"])
    s_bad = SUMMARIZE(
        t, y.at[30].set(jnp.nan), jnp.ones_like(t), u, nr, R.make_reference("step", a1=1.0)
    )
    assert bool(s_bad["nonfinite"]) and np.isnan(s_bad["rise_time"])
    assert np.isnan(s_bad["settling_time"])


def test_rmse_late_is_after_late_after_or_the_whole_of_a_shorter_run():
    """An error of 1 before `LATE_AFTER` = 20 s and 0 from it: rmse_late 0 on a 40 s run
    (rmse sqrt(1/2)); a 10 s run's rmse_late is its whole-run RMSE (the docstring's rule)."""
    assert M.LATE_AFTER == 20.0
    t = jnp.arange(2000) * 0.02  # 0 .. 39.98 s
    r = jnp.where(t < 20.0, 1.0, 0.0)
    y, u, nr = jnp.zeros_like(t), jnp.zeros_like(t), jnp.ones(t.shape, jnp.int32)
    step = R.make_reference("step", a1=0.0)
    s = SUMMARIZE(t, y, r, u, nr, step)
    assert float(s["rmse_late"]) == 0.0
    assert float(s["rmse"]) == pytest.approx(math.sqrt(0.5))
    short = t[:500]  # 0 .. 9.98 s
    e = jnp.sin(short)
    s = SUMMARIZE(short, jnp.zeros_like(short), e, jnp.zeros_like(short), nr[:500], step)
    assert float(s["rmse_late"]) == pytest.approx(float(jnp.sqrt(jnp.mean(e**2))), rel=1e-12)


def test_summarize_vmaps_over_mixed_references():
    t = T_GRID
    names = ("step_5_10", "sq01_a4", "sine1", "custom", "saw1")
    stacked = R.stack_references(names, ALT_REFS)
    r, _ = VREF(t, stacked)
    y = r * 0.9 + 0.05 * jnp.sin(t)[None, :]
    u = r - y
    nr = jnp.zeros(r.shape, jnp.int32)
    batch = jax.jit(jax.vmap(M.summarize, in_axes=(None, 0, 0, 0, 0, 0)))(t, y, r, u, nr, stacked)
    for i, name in enumerate(names):
        one = SUMMARIZE(t, y[i], r[i], u[i], nr[i], R.make_reference(name, ALT_REFS))
        for key, v in one.items():
            np.testing.assert_allclose(batch[key][i], v, rtol=1e-12, err_msg=f"{name} {key}")


class FakeTrace(NamedTuple):
    t: jax.Array
    r: jax.Array
    y: jax.Array
    u: jax.Array
    n_rules: jax.Array
    sum_e2: jax.Array
    n_steps: jax.Array
    max_abs_u: jax.Array
    diverged: jax.Array


def test_summarize_trace_per_channel():
    """Channel 0: a ramp to const10's level (exact under linear interpolation); channel 1
    tracks sine1 exactly. Every value against the closed form or the reference below."""
    t = jnp.linspace(0.0, 10.0, 201)
    stacked = R.stack_references(["const10", "sine1"], ALT_REFS)
    r = VREF(t, stacked)[0].T  # [T, 2]
    ramp = 10.0 * jnp.clip(t / 2.0, 0.0, 1.0)
    y = jnp.stack([ramp, r[:, 1]], axis=1)
    tr = FakeTrace(
        t,
        r,
        y,
        0 * y,
        jnp.zeros(r.shape, jnp.int32),
        jnp.asarray([4.0, 9.0]),
        jnp.asarray(100),
        jnp.asarray([1.0, 2.0]),
        jnp.asarray(False),
    )
    out = jax.jit(M.summarize_trace)(tr, stacked)
    np.testing.assert_allclose(out["rmse"], [0.2, 0.3])
    np.testing.assert_allclose(out["max_abs_u"], [1.0, 2.0])
    # ramp 0 -> 10 in 2 s: 10 % at 0.2 s, 90 % at 1.8 s, within 2 % (0.2 m) from 1.96 s
    np.testing.assert_allclose([out["t10"][0], out["t90"][0]], [0.2, 1.8], rtol=1e-12)
    np.testing.assert_allclose(out["rise_time"][0], 1.6, rtol=1e-12)
    np.testing.assert_allclose(out["settling_time"][0], 1.96, rtol=1e-12)
    # sine1: y_init = 0, y_final = the excursion 1, settled (|r - y| = 0) from t[0]
    tn, yn = np.asarray(t), np.asarray(y[:, 1])
    lo, hi = ref_crossing(tn, yn, 0.1, 1), ref_crossing(tn, yn, 0.9, 1)
    np.testing.assert_allclose(out["rise_time"][1], hi - lo, rtol=1e-12)
    assert float(out["settling_time"][1]) == 0.0
    assert not bool(jnp.any(out["nonfinite"]))
    tr_div = tr._replace(diverged=jnp.asarray(True))
    assert bool(jnp.all(jax.jit(M.summarize_trace)(tr_div, stacked)["nonfinite"]))


# --- stepinfo semantics on hand-built signals --------------------------------------------
#
# The reference below says the semantics in plain loops (the docstring of metrics.py):
# a level is reached at the first sample at or past it (in the direction of Δ), the
# crossing interpolated linearly with the previous sample; settled after the last
# sample outside the band, the entry interpolated with the next one; times from t[0].


def ref_crossing(t, y, level, direction):
    for i in range(len(y)):
        if direction * (y[i] - level) >= 0:
            if i == 0:
                return float(t[0])
            return float(t[i - 1] + (level - y[i - 1]) / (y[i] - y[i - 1]) * (t[i] - t[i - 1]))
    return math.nan


def ref_settling(t, err, band):
    outside = [k for k in range(len(err)) if not err[k] <= band]
    if not band > 0 or (outside and outside[-1] == len(err) - 1):
        return math.nan
    if not outside:
        return 0.0
    k = outside[-1]
    return float(t[k] + (err[k] - band) / (err[k] - err[k + 1]) * (t[k + 1] - t[k]) - t[0])


def ref_step_info(t, y, y_init, y_final, settle_ref=None, frac=0.02):
    delta = y_final - y_init
    if delta == 0:
        return dict.fromkeys(("rise_time", "settling_time", "t10", "t90"), math.nan)
    d = math.copysign(1.0, delta)
    t10 = ref_crossing(t, y, y_init + 0.1 * delta, d)
    t90 = ref_crossing(t, y, y_init + 0.9 * delta, d)
    target = y_final if settle_ref is None else np.asarray(settle_ref)
    return {
        "rise_time": t90 - t10 if not math.isnan(t90) else math.nan,
        "settling_time": ref_settling(t, np.abs(np.asarray(y) - target), frac * abs(delta)),
        "t10": t10 - t[0],
        "t90": t90 - t[0],
    }


def _check(si, expected):
    for key, v in expected.items():
        got = float(si[key])
        if math.isnan(v):
            assert math.isnan(got), (key, got)
        else:
            assert got == pytest.approx(v, rel=1e-12, abs=1e-12), (key, got, v)


HAND = {
    # rising, overshoot to 1.2, last outside the 2 % band at t = 5 (|e| = 0.05), 0.01 at 6
    "overshoot": (
        [0, 1, 2, 3, 4, 5, 6, 7, 8],
        [0, 0.2, 0.6, 1.0, 1.2, 1.05, 0.99, 1.0, 1.0],
        0.0,
        1.0,
        dict(t10=0.5, t90=2.75, rise_time=2.25, settling_time=5.75),
    ),
    # falling 3 -> 1 from t0 = 10: levels 2.8 and 1.2, band 0.04, times from t[0]
    "falling": (
        [10, 11, 12, 13, 14, 15, 16],
        [3, 3, 2.6, 1.8, 1.0, 0.9, 1.0],
        3.0,
        1.0,
        dict(t10=1.5, t90=3.75, rise_time=2.25, settling_time=5.6),
    ),
    # uneven sampling: the interpolation is in t, not in the sample index
    "uneven": (
        [0, 0.5, 2.0, 2.5, 6.0],
        [0, 0, 1.0, 2.0, 2.0],
        0.0,
        2.0,
        dict(t10=0.8, t90=2.4, rise_time=1.6, settling_time=2.48),
    ),
    # reaches 90 % on a sample exactly; y(0) above the 10 % level: t10 = 0
    "on_sample": (
        [0, 1, 2, 3],
        [0.5, 0.7, 0.9, 1.0],
        0.0,
        1.0,
        dict(t10=0.0, t90=2.0, rise_time=2.0, settling_time=2.8),
    ),
    # leaves the band again after entering it: only the last entry counts
    "re_exit": (
        [0, 1, 2, 3, 4, 5],
        [0, 1.0, 1.0, 1.1, 1.0, 1.0],
        0.0,
        1.0,
        dict(t10=0.1, t90=0.9, rise_time=0.8, settling_time=3.8),
    ),
    # negative levels, rising: y_init = -4, y_final = -2 (Δ = 2)
    "negative": (
        [0, 1, 2, 3],
        [-4.0, -3.0, -2.0, -2.0],
        -4.0,
        -2.0,
        dict(t10=0.2, t90=1.8, rise_time=1.6, settling_time=1.96),
    ),
    # never reaches 90 %: rise NaN, t10 defined; ends outside the band: settling NaN
    "short": (
        [0, 1, 2],
        [0.0, 0.5, 0.8],
        0.0,
        1.0,
        dict(t10=0.2, t90=math.nan, rise_time=math.nan, settling_time=math.nan),
    ),
}


@pytest.mark.parametrize("case", list(HAND))
def test_step_info_hand_built(case):
    t, y, y0, yf, expected = HAND[case]
    t, y = np.asarray(t, float), np.asarray(y, float)
    si = jax.jit(M.step_info)(jnp.asarray(t), jnp.asarray(y), y0, yf)
    _check(si, expected)
    _check(si, ref_step_info(t, y, y0, yf))  # the hand values are the semantics'


def test_step_info_settles_on_a_trace_and_custom_levels():
    t = np.arange(6.0)
    y = np.array([0.0, 0.5, 1.5, 2.6, 3.05, 3.0])
    ref = np.array([0.0, 1.0, 2.0, 3.0, 3.0, 3.0])
    si = jax.jit(M.step_info)(jnp.asarray(t), jnp.asarray(y), 0.0, 3.0, jnp.asarray(ref))
    # band 0.06 around the trace: |r - y| = 0, .5, .5, .4, .05, 0 -> entry between 3 and 4
    np.testing.assert_allclose(si["settling_time"], 3 + (0.4 - 0.06) / 0.35, rtol=1e-12)
    np.testing.assert_allclose(
        si["settling_time"], ref_settling(t, np.abs(y - ref), 0.06), rtol=1e-12
    )
    # 5 % band, 20-80 % rise levels
    si = jax.jit(M.step_info, static_argnames=("settle_frac", "rise_limits"))(
        jnp.asarray(t), jnp.asarray(y), 0.0, 3.0, settle_frac=0.05, rise_limits=(0.2, 0.8)
    )
    np.testing.assert_allclose([si["t10"], si["t90"]], [1.1, 2.0 + 0.9 / 1.1], rtol=1e-12)
    np.testing.assert_allclose(si["settling_time"], 3 + (0.4 - 0.15) / 0.35, rtol=1e-12)


def test_step_info_matches_the_reference_on_random_signals():
    rng = np.random.default_rng(3)
    fn = jax.jit(M.step_info)
    for _ in range(40):
        n = int(rng.integers(5, 40))
        t = np.cumsum(rng.uniform(0.1, 1.0, n)) + rng.normal()
        y0, yf = rng.normal(), rng.normal() * 3
        # a noisy approach to y_final, ending inside the band half of the time
        y = (
            yf
            + (y0 - yf) * np.exp(-np.linspace(0, rng.uniform(2, 8), n))
            + rng.normal(size=n) * 0.05 * abs(yf - y0) * np.linspace(1, 0, n) ** 3
        )
        y[0] = y0
        if rng.random() < 0.3:
            y[-1] = yf + 0.1 * (yf - y0)
        _check(fn(jnp.asarray(t), jnp.asarray(y), y0, yf), ref_step_info(t, y, y0, yf))


def test_settling_time_edges():
    t = jnp.asarray([1.0, 2.0, 3.0, 4.0])
    st = jax.jit(M.settling_time)
    assert float(st(t, jnp.asarray([0.5, 0.3, 0.1, 0.0]), 0.2)) == pytest.approx(1.5, abs=1e-12)
    assert float(st(t, jnp.asarray([0.1, 0.1, 0.1, 0.1]), 0.2)) == 0.0  # never outside
    assert float(st(t, jnp.asarray([0.2, 0.2, 0.2, 0.2]), 0.2)) == 0.0  # on the edge: in
    assert np.isnan(st(t, jnp.asarray([0.0, 0.0, 0.0, 0.3]), 0.2))  # outside at the end
    assert np.isnan(st(t, jnp.asarray([0.0, 0.0, 0.0, 0.0]), 0.0))  # band not positive
    assert float(st(t, jnp.asarray([np.nan, 0.5, 0.1, 0.0]), 0.2)) == pytest.approx(
        1.75, abs=1e-12
    )  # NaN is outside
    assert float(st(t, jnp.asarray([0.3, np.nan, 0.1, 0.0]), 0.2)) == pytest.approx(
        2.0, abs=1e-12
    )  # entry after a NaN sample: at the next sample


def test_summarize_uses_the_reference_rule_on_a_coarse_step():
    """A 0 -> 2 step at t = 1 (kind step): y_final = r[-1] = 2, |y - 2| band 0.04."""
    t = jnp.arange(0.0, 8.0, 1.0)
    p = R.make_reference("step", t1=1.0, a1=2.0, t2=1.0, a2=0.0)
    r, _ = jax.jit(R.reference)(t, p)
    np.testing.assert_allclose(r, [0, 2, 2, 2, 2, 2, 2, 2])
    y = jnp.asarray([0.0, 0.0, 1.0, 2.0, 2.1, 2.05, 2.0, 2.0])
    s = jax.jit(M.summarize)(t, y, r, y - r, jnp.zeros(8, jnp.int32), p)
    _check(s, dict(t10=1.2, t90=2.8, rise_time=1.6, settling_time=5.0 + 0.01 / 0.05))
    np.testing.assert_allclose(
        s["rmse"], np.sqrt(np.mean(np.square(np.asarray(y - r)))), rtol=1e-14
    )
    np.testing.assert_allclose(s["max_abs_u"], 2.0)


def test_step_info_gradient_finite():
    """Rise time is differentiable in the response through the interpolation."""
    t = jnp.linspace(0.0, 5.0, 5001)

    def rise(tau):
        return M.step_info(t, 1 - jnp.exp(-t / tau), 0.0, 1.0)["rise_time"]

    g = jax.jit(jax.grad(rise))(0.5)
    assert float(g) == pytest.approx(math.log(9), rel=5e-3)


def test_frozen_since_is_the_first_sample_of_the_final_value_on_every_channel():
    """Channel 0 is constant; channel 1 last differs from its final value at sample 4: the
    plant froze at t[5] (every channel must have reached its final value)."""
    t = jnp.arange(8) * 0.5 + 1.0
    y = jnp.stack([jnp.ones(8), jnp.asarray([0.0, 1, 2, 3, 4, 5, 5, 5])], axis=1)
    fs = jax.jit(M.frozen_since)
    assert float(fs(t, y)) == 3.5
    assert float(fs(t, y[:, :1])) == 1.0  # never changed: the first sample
    last_moves = y.at[-1, 1].set(9.0)
    assert float(fs(t, last_moves)) == 4.5  # changed at the last sample
    first_only = jnp.ones((8, 2)).at[0, 0].set(0.0)
    assert float(fs(t, first_only)) == 1.5


def test_blown_up_scale_is_the_range_or_the_largest_magnitude():
    """r in [8, 10] (or [-10, -8]): range 2, largest |r| 10, so the scale is 10 (not the
    smallest |r|, 8, nor max + min, 18)."""
    f = M.BLOWUP_FACTOR
    for sign in (1.0, -1.0):
        r = sign * jnp.linspace(8.0, 10.0, 21)[:, None]
        assert not bool(M.blown_up(jnp.asarray([f * 9.5]), r)[0])
        assert bool(M.blown_up(jnp.asarray([f * 10.5]), r)[0])


@pytest.mark.parametrize("direction", (1.0, -1.0))
def test_crossing_on_a_plateau_at_the_level_is_its_first_sample(direction):
    """A response that reaches the level exactly and stays there for a sample: the
    crossing is the first sample at the level (stepinfo's "reaches"), rising or falling."""
    t = jnp.arange(4) * 0.5 + 2.0
    y = direction * jnp.asarray([0.0, 0.5, 0.5, 1.0])
    got = jax.jit(M._first_crossing)(t, y, direction * 0.5, direction)
    assert float(got) == 2.5
    assert ref_crossing(np.asarray(t), np.asarray(y), direction * 0.5, direction) == 2.5


def test_settling_entry_after_an_infinite_error_is_the_next_sample():
    """An infinite error is outside the band and gives no slope to interpolate: the entry
    is the next (inside) sample."""
    t = jnp.asarray([1.0, 2.0, 3.0, 4.0])
    got = jax.jit(M.settling_time)(t, jnp.asarray([0.3, np.inf, 0.1, 0.0]), 0.2)
    assert float(got) == 2.0


def test_rules_at_before_the_first_and_between_samples():
    t = jnp.asarray([0.0, 1.0, 2.0, 3.0])
    nr = jnp.asarray([1, 2, 3, 4])
    got = jax.jit(M.rules_at)(t, nr, jnp.asarray([-0.5, 0.0, 0.5, 1.0, 2.9, 3.0, 10.0]))
    np.testing.assert_array_equal(got, [1, 1, 1, 2, 3, 4, 4])


@pytest.mark.parametrize("field", ("y", "u", "r"))
def test_one_non_finite_sample_of_any_trace_marks_the_run(field):
    """One NaN in y, u or r (nothing else wrong): nonfinite, and no rise or settling time."""
    t = jnp.arange(0.0, 8.0, 1.0)
    p = R.make_reference("step", t1=1.0, a1=2.0, t2=1.0, a2=0.0)
    r, _ = jax.jit(R.reference)(t, p)
    y = jnp.asarray([0.0, 0.0, 1.0, 2.0, 2.1, 2.05, 2.0, 2.0])
    traces = dict(y=y, u=y - r, r=r)
    clean = SUMMARIZE(t, traces["y"], traces["r"], traces["u"], jnp.zeros(8, jnp.int32), p)
    assert not bool(clean["nonfinite"]) and np.isfinite(clean["rise_time"])
    traces[field] = traces[field].at[6].set(jnp.nan)
    s = SUMMARIZE(t, traces["y"], traces["r"], traces["u"], jnp.zeros(8, jnp.int32), p)
    assert bool(s["nonfinite"])
    for k in ("rise_time", "settling_time", "t10", "t90"):
        assert np.isnan(s[k]), k


def test_rmse_late_window_starts_at_late_after_inclusive():
    """Samples every 0.5 s: the sample at exactly 20 s is late. A 20 s run (its last
    sample at 20 s) is not shorter than LATE_AFTER: its late window is that one sample."""
    step = R.make_reference("step", a1=0.0)
    t = jnp.arange(81) * 0.5  # 0 .. 40 s
    r = jnp.where(t == 20.0, 1.0, 0.0)
    z, nr = jnp.zeros_like(t), jnp.zeros(t.shape, jnp.int32)
    s = SUMMARIZE(t, z, r, z, nr, step)
    assert float(s["rmse_late"]) == pytest.approx(math.sqrt(1 / 41), rel=1e-12)
    t20 = t[:41]  # 0 .. 20 s
    r20 = jnp.where(t20 == 20.0, 1.0, 0.0)
    s = SUMMARIZE(t20, z[:41], r20, z[:41], nr[:41], step)
    assert float(s["rmse_late"]) == 1.0


class _Trace(NamedTuple):
    t: jax.Array
    y: jax.Array
    r: jax.Array
    u: jax.Array
    n_rules: jax.Array
    sum_e2: jax.Array | None = None
    n_steps: jax.Array | None = None


def test_summarize_trace_exact_rmse_needs_both_accumulators():
    """sum_e2 and n_steps give the exact whole-run RMSE sqrt(sum_e2 / n_steps); with only
    one of them the recorded samples decide."""
    t = jnp.arange(4.0)
    y = jnp.zeros((4, 1))
    r = jnp.ones((4, 1))
    nr = jnp.zeros((4, 1), jnp.int32)
    p = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], R.make_reference("step", a1=1.0))
    exact = M.summarize_trace(_Trace(t, y, r, y, nr, jnp.asarray([8.0]), jnp.asarray(2)), p)
    assert float(exact["rmse"][0]) == 2.0
    half = M.summarize_trace(_Trace(t, y, r, y, nr, jnp.asarray([8.0]), None), p)
    assert float(half["rmse"][0]) == 1.0
