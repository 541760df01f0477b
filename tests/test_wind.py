"""Wind: 1-cosine gust profile, exact Dryden discretisation and statistics, keys, batching,
errors."""

import functools
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plants_jax import wind

DTS = (1e-3, 1e-2, 0.1)
N_KEYS = 1024
N_STEPS = 1000
N_SIM = 60
TS = np.linspace(0.0, 8.0, 8001)  # gust sample times, 1 ms apart


def _run(ws, p, dt, n):
    """Wind over n steps from `ws`: (final state, v_air [n, 3])."""

    def body(s, k):
        return wind.step(s, k * dt, dt, p)

    return jax.lax.scan(body, ws, jnp.arange(n, dtype=jnp.float64))


@functools.partial(jax.jit, static_argnames="n")
def simulate(keys, params, dt, n=N_SIM):
    """v_air [B, n, 3] for a batch of keys and params (one compile per batch size)."""
    return jax.vmap(lambda k, p: _run(wind.init(k, p), p, dt, n)[1])(keys, params)


@jax.jit
def at_times(p):
    """v_air at each of TS from one fresh state (the gust is time-based)."""
    ws = wind.init(jax.random.PRNGKey(0), p)
    return jax.vmap(lambda t: wind.step(ws, t, 1e-3, p)[1])(jnp.asarray(TS))


# --- gust ---------------------------------------------------------------------------------


def _jsbsim_profile(t, start, up, hold, down):
    """Independent piecewise reference (JSBSim's CosineGustProfile on elapsed time)."""
    e = t - start
    if 0 <= e <= up:
        return (1 - math.cos(math.pi * e / up)) / 2
    if up < e <= up + hold:
        return 1.0
    if up + hold < e <= up + hold + down:
        return (1 - math.cos(math.pi * (1 - (e - up - hold) / down))) / 2
    return 0.0


def test_gust_profile_peak_timing_and_bounds():
    p = wind.gust(
        amplitude=40.0, direction=(0.0, 0.0, 2.0), start=2.0, ramp_up=1.0, hold=2.0, ramp_down=0.5
    )
    v_air = np.asarray(at_times(p))
    assert np.all(v_air[:, :2] == 0.0)
    z, ts = v_air[:, 2], TS
    assert np.all(z[ts <= 2.0] == 0.0)
    assert np.all(z[ts >= 5.5] == 0.0)
    assert z.max() <= 40.0 * (1 + 1e-12)
    assert abs(z[np.argmin(abs(ts - 3.0))] - 40.0) < 1e-12  # peak reached at start + ramp_up
    assert abs(z[np.argmin(abs(ts - 2.5))] - 20.0) < 1e-9  # half way up
    hold = (ts >= 3.0) & (ts <= 5.0)
    np.testing.assert_allclose(z[hold], 40.0, rtol=0, atol=1e-12)
    rise = z[(ts >= 2.0) & (ts <= 3.0)]
    assert np.all(np.diff(rise) > 0)
    ref = np.array([40.0 * _jsbsim_profile(t, 2.0, 1.0, 2.0, 0.5) for t in ts])
    np.testing.assert_allclose(z, ref, rtol=0, atol=1e-9)
    # a ramp-up other than 1 s: the ramp is in units of its own length
    p2 = wind.gust(amplitude=1.0, start=2.0, ramp_up=0.5, hold=1.0, ramp_down=2.0)
    ref2 = np.array([_jsbsim_profile(t, 2.0, 0.5, 1.0, 2.0) for t in ts])
    np.testing.assert_allclose(np.asarray(at_times(p2))[:, 0], ref2, rtol=0, atol=1e-9)


def test_gust_defaults_are_the_papers_case():
    p = wind.gust()
    assert float(p.gust_amplitude) == 40.0 and float(p.gust_start) == 2.0
    np.testing.assert_array_equal(p.gust_direction, [1.0, 0.0, 0.0])
    assert float(p.w20) == 0.0
    assert float(p.gust_start + p.gust_ramp_up) == 3.0
    np.testing.assert_allclose(at_times(p)[3000], [40.0, 0.0, 0.0], atol=1e-12)


def test_gust_direction_is_normalised():
    p = wind.gust(amplitude=10.0, direction=(3.0, 4.0, 0.0), start=0.0, ramp_up=1.0)
    np.testing.assert_allclose(p.gust_direction, [0.6, 0.8, 0.0], rtol=1e-15)
    np.testing.assert_allclose(at_times(p)[1500], [6.0, 8.0, 0.0], atol=1e-12)


# --- Dryden: exact discretisation -----------------------------------------------------------

_P = np.array([[0.5, 0.25], [0.25, 0.25]])
_C = np.array([math.sqrt(3.0), 1.0 - math.sqrt(3.0)])


_EPS = (1e-6, 1e-4, 1e-2, 0.3, 0.499, 0.5, 0.501, 1.0, 4.0, 30.0, 1e3)


@jax.jit
def _so_matrices(eps):
    """Φ and chol(Q) of the second-order step, read off by stepping unit vectors, per eps."""
    eye = jnp.eye(2, dtype=eps.dtype)
    zero = jnp.zeros(2, eps.dtype)

    def one(e):
        phi = jax.vmap(lambda x: wind._so_step(x, e, zero))(eye).T
        chol = jax.vmap(lambda n: wind._so_step(zero, e, n))(eye).T
        return phi, chol

    return jax.vmap(one)(eps)


@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-13), (jnp.float32, 2e-6)])
def test_second_order_step_keeps_the_stationary_covariance(dtype, tol):
    """Φ P Φᵀ + L Lᵀ = P (σ exact for any dt), unit output variance, Dryden autocorrelation."""
    assert abs(_C @ _P @ _C - 1.0) < 1e-15
    chol_p = np.asarray(wind._P_CHOL)
    np.testing.assert_allclose(chol_p @ chol_p.T, _P, atol=1e-15)
    assert np.all(np.diag(chol_p) > 0)  # the Cholesky factor, not another square root
    phis, chols = (np.asarray(x, np.float64) for x in _so_matrices(jnp.asarray(_EPS, dtype)))
    for eps, phi, chol in zip(_EPS, phis, chols):
        np.testing.assert_allclose(phi @ _P @ phi.T + chol @ chol.T, _P, rtol=0, atol=tol)
        assert np.allclose(np.triu(chol, 1), 0.0) and np.all(np.diag(chol) > 0)
        # R(τ) = σ² e^(-τ V/L) (1 - τ V/(2L)), MIL-F-8785C's lateral/vertical correlation.
        r = _C @ phi @ _P @ _C
        assert abs(r - math.exp(-eps) * (1 - eps / 2)) < tol


def test_first_order_step_keeps_unit_variance():
    for eps in (1e-6, 1e-2, 1.0, 50.0):
        a = float(wind._ou_step(1.0, eps, 0.0))
        b = float(wind._ou_step(0.0, eps, 1.0))
        assert abs(a - math.exp(-eps)) < 1e-15
        assert abs(a * a + b * b - 1.0) < 1e-14
        assert b > 0.0  # the innovation enters with its own sign


def test_defaults_are_documented():
    """make_params() is no wind; the documented defaults of every field."""
    p = wind.make_params()
    want = dict(
        gust_amplitude=0.0,
        gust_start=2.0,
        gust_ramp_up=1.0,
        gust_hold=2.0,
        gust_ramp_down=1.0,
        w20=0.0,
        altitude=10.0,
        airspeed=5.0,
        heading=0.0,
    )
    assert {k: float(getattr(p, k)) for k in want} == want
    np.testing.assert_array_equal(p.mean, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(p.gust_direction, [1.0, 0.0, 0.0])
    assert float(wind.dryden("light").heading) == 0.0
    assert float(wind.gust(ramp_up=0.7).gust_ramp_down) == 0.7  # ramp_down = ramp_up


def test_step_adds_mean_gust_and_turbulence():
    """The air velocity is mean + amplitude·factor(t)·direction + turbulence(state),
    term by term, at the state the step starts from."""
    p = wind.make_params(
        mean=(1.0, -2.0, 0.5), gust_amplitude=5.0, gust_direction=(0, 1, 0), w20=15.0, heading=0.4
    )
    ws = wind.init(jax.random.PRNGKey(3), p)
    t = 3.5  # inside the gust's hold
    _, air = wind.step(ws, t, 0.01, p)
    want = (
        np.asarray(p.mean)
        + 5.0 * float(wind.gust_factor(t, p)) * np.array([0, 1, 0])
        + np.asarray(wind.turbulence(ws, p))
    )
    assert float(wind.gust_factor(t, p)) == 1.0 and np.abs(wind.turbulence(ws, p)).min() > 0
    np.testing.assert_allclose(air, want, rtol=1e-14, atol=1e-14)


def test_dryden_scales_mil_f_8785c():
    p = wind.dryden("light", altitude=50.0)
    su, sw, lu, lw = (float(x) for x in wind.dryden_scales(p))
    h_ft = 50.0 / 0.3048
    w20 = 15.0 * 1852.0 / 3600.0
    assert abs(sw - 0.1 * w20) < 1e-12
    assert abs(su - 0.1 * w20 / (0.177 + 0.000823 * h_ft) ** 0.4) < 1e-12
    assert abs(lu / 0.3048 - h_ft / (0.177 + 0.000823 * h_ft) ** 1.2) < 1e-9
    assert lw == 50.0
    np.testing.assert_allclose(float(p.airspeed), w20)
    for level, knots in (("moderate", 30.0), ("severe", 45.0)):
        np.testing.assert_allclose(float(wind.dryden(level).w20), knots * 1852.0 / 3600.0)


# --- Dryden: sample statistics --------------------------------------------------------------

# Short scales (h = 0.5 m, V = 40 m/s: T_u ≈ 0.1 s, T_w = 0.0125 s) so 1000 steps span
# many correlation times at every dt; ε = V dt / L runs from 1e-2 (u, 1 ms) to 8 (w, 0.1 s).
# L_w = h != 1 m, so a scale used the wrong way round (V dt · L) shows.
_STAT_PARAMS = dict(level="moderate", altitude=0.5, airspeed=40.0, heading=0.0)


def sample_moments(p, dts=DTS, n_keys=N_KEYS, n_steps=N_STEPS, seed=42):
    """Per dt: (mean v², mean v_k v_(k-1)) over keys and steps, per world axis."""

    @jax.jit
    def run(keys, dt):
        def one(key):
            ws = wind.init(key, p)
            ws, v0 = wind.step(ws, 0.0, dt, p)

            def body(c, k):
                s, prev, s2, lag = c
                s, vk = wind.step(s, k * dt, dt, p)
                return (s, vk, s2 + vk * vk, lag + vk * prev), None

            zero = jnp.zeros(3)
            (_, _, s2, lag), _ = jax.lax.scan(
                body, (ws, v0, v0 * v0, zero), jnp.arange(1, n_steps, dtype=jnp.float64)
            )
            return s2, lag

        s2, lag = jax.vmap(one)(keys)
        return jnp.sum(s2, 0) / (n_steps * n_keys), jnp.sum(lag, 0) / ((n_steps - 1) * n_keys)

    keys = jax.random.split(jax.random.PRNGKey(seed), n_keys)
    return {dt: tuple(np.asarray(x) for x in run(keys, dt)) for dt in dts}


@pytest.fixture(scope="module")
def stats():
    p = wind.dryden(**_STAT_PARAMS)
    return p, sample_moments(p)


@pytest.mark.parametrize("dt", DTS)
def test_dryden_sample_sigma_matches_at_any_dt(stats, dt):
    p, out = stats
    var, _ = out[dt]
    su, sw, _, _ = (float(x) for x in wind.dryden_scales(p))
    ratio = np.sqrt(var) / np.array([su, su, sw])
    assert np.all(np.abs(ratio - 1.0) < 0.05), ratio


@pytest.mark.parametrize("dt", DTS)
def test_dryden_lag_one_correlation(stats, dt):
    p, out = stats
    var, lag = out[dt]
    _, _, lu, lw = (float(x) for x in wind.dryden_scales(p))
    eu, ew = float(p.airspeed) * dt / lu, float(p.airspeed) * dt / lw
    expected = [math.exp(-eu), math.exp(-eu) * (1 - eu / 2), math.exp(-ew) * (1 - ew / 2)]
    np.testing.assert_allclose(lag / var, expected, atol=0.01)


def test_turbulence_builds_up_from_rest():
    """From zero filter states the exact step alone brings σ up (no help from init)."""
    p = wind.dryden(**_STAT_PARAMS)
    keys = jax.random.split(jax.random.PRNGKey(7), 2048)

    def one(key):
        ws = wind.init(key, p)
        ws = ws._replace(xu=0.0 * ws.xu, xv=0.0 * ws.xv, xw=0.0 * ws.xw)
        ws, _ = _run(ws, p, 0.2, 40)
        return wind.step(ws, 8.0, 0.2, p)[1]

    v_air = jax.jit(jax.vmap(one))(keys)
    su, sw, _, _ = (float(x) for x in wind.dryden_scales(p))
    ratio = np.asarray(jnp.std(v_air, axis=0)) / np.array([su, su, sw])
    assert np.all(np.abs(ratio - 1.0) < 0.06), ratio


def test_heading_rotates_the_horizontal_axes():
    p0 = wind.dryden("light", airspeed=10.0, heading=0.0)
    p1 = wind.dryden("light", airspeed=10.0, heading=math.pi / 2)
    keys = jnp.stack([jax.random.PRNGKey(3)] * 4)
    v0, v1 = np.asarray(simulate(keys, wind.stack([p0, p1, p0, p1]), 0.01))[:2]
    np.testing.assert_allclose(v1[:, 0], -v0[:, 1], atol=1e-12)
    np.testing.assert_allclose(v1[:, 1], v0[:, 0], atol=1e-12)
    np.testing.assert_allclose(v1[:, 2], v0[:, 2], atol=1e-12)


# --- keys, batching, transforms -------------------------------------------------------------


def test_same_key_same_wind_different_key_different_wind():
    p = wind.dryden("moderate", gust_amplitude=5.0)
    keys = jnp.stack([jax.random.PRNGKey(i) for i in (1, 1, 2, 3)])
    a, b, c, _ = np.asarray(simulate(keys, wind.stack([p] * 4), 0.01))
    np.testing.assert_array_equal(a, b)
    assert np.all(a != c)
    # New-style typed keys work too.
    ws, v_air = wind.step(wind.init(jax.random.key(1), p), 0.0, 0.01, p)
    assert v_air.shape == (3,) and np.all(np.isfinite(v_air))


def test_vmap_over_256_keys():
    p = wind.dryden("severe")
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    v_air = jax.jit(jax.vmap(lambda k: _run(wind.init(k, p), p, 0.01, 10)[1]))(keys)
    assert v_air.shape == (256, 10, 3)
    assert np.all(np.isfinite(v_air))
    assert len(np.unique(np.asarray(v_air[:, 0, 0]))) == 256


def test_mixed_batch_under_one_vmap():
    kinds = [
        wind.none(),
        wind.gust(start=0.0),
        wind.dryden("severe"),
        wind.dryden("severe", gust_amplitude=10.0, gust_start=0.0, mean=(1.0, 0.0, 0.0)),
    ]
    batch = wind.stack(kinds)
    assert batch.gust_direction.shape == (4, 3)
    k = jax.random.split(jax.random.PRNGKey(5), 3)
    keys = jnp.stack([k[0], k[1], k[2], k[2]])
    v_air = np.asarray(simulate(keys, batch, 0.05))
    assert np.all(v_air[0] == 0.0)
    profile = np.array([_jsbsim_profile(x, 0.0, 1.0, 2.0, 1.0) for x in np.arange(N_SIM) * 0.05])
    np.testing.assert_allclose(v_air[1, :, 0], 40.0 * profile, atol=1e-9)
    assert np.all(v_air[1, :, 1:] == 0.0)
    assert np.all(np.std(v_air[2], axis=0) > 0)
    # Same key and turbulence: the gust and the mean add on top of the same turbulence.
    np.testing.assert_allclose(v_air[3, :, 0] - v_air[2, :, 0], 1.0 + 10.0 * profile, atol=1e-9)
    np.testing.assert_allclose(v_air[3, :, 1:], v_air[2, :, 1:], atol=1e-12)


def test_batched_make_params():
    p = wind.make_params(gust_amplitude=[0.0, 10.0, 20.0], gust_direction=(0.0, 1.0, 0.0))
    assert p.gust_amplitude.shape == (3,) and p.gust_direction.shape == (3, 3)
    assert p.w20.shape == (3,)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    v_air = jax.jit(jax.vmap(lambda k, q: wind.step(wind.init(k, q), 3.5, 0.01, q)[1]))(keys, p)
    np.testing.assert_allclose(v_air[:, 1], [0.0, 10.0, 20.0], atol=1e-12)


def test_gradients_are_finite_and_right():
    base = wind.dryden(
        "moderate",
        gust_amplitude=20.0,
        gust_direction=(0.0, 0.0, 1.0),
        gust_start=0.053,
        gust_ramp_up=0.151,
        gust_hold=0.047,
        gust_ramp_down=0.102,
    )
    key = jax.random.PRNGKey(11)
    dt, n = 0.01, 40

    def cost(p):
        return jnp.sum(_run(wind.init(key, p), p, dt, n)[1] ** 2)

    value_and_grad = jax.jit(jax.value_and_grad(cost))  # one compile serves the FDs too
    _, g = value_and_grad(base)
    for name, val in g._asdict().items():
        assert np.all(np.isfinite(val)), name
    for name in ("gust_amplitude", "gust_start", "gust_ramp_up", "w20", "altitude", "airspeed"):
        h = 1e-6 * max(1.0, abs(float(getattr(base, name))))
        up = value_and_grad(base._replace(**{name: getattr(base, name) + h}))[0]
        dn = value_and_grad(base._replace(**{name: getattr(base, name) - h}))[0]
        fd = float(up - dn) / (2 * h)
        assert abs(float(getattr(g, name)) - fd) <= 1e-5 * max(1.0, abs(fd)), name
    # Off-switches keep finite gradients too (σ = 0, amplitude = 0).
    _, g0 = value_and_grad(wind.none())
    assert all(np.all(np.isfinite(x)) for x in g0)


def test_float32_params_give_float32_wind():
    p = jax.tree_util.tree_map(
        lambda x: x.astype(jnp.float32), wind.dryden("light", gust_amplitude=3.0)
    )
    ws = wind.init(jax.random.PRNGKey(0), p)
    ws, v_air = jax.jit(wind.step)(ws, 2.5, 0.01, p)
    assert v_air.dtype == jnp.float32 and ws.xv.dtype == jnp.float32
    assert np.all(np.isfinite(v_air))


# --- validation -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "call,pattern",
    [
        (
            lambda: wind.make_params(gust_amplitude=-1.0),
            r"^gust_amplitude = -1\.0: must be in \[0, inf\]$",
        ),
        (
            lambda: wind.make_params(gust_ramp_up=0.0),
            r"^gust_ramp_up = 0\.0: must be in \(0, inf\]$",
        ),
        (
            lambda: wind.make_params(gust_ramp_down=-2.0),
            r"^gust_ramp_down = -2\.0: must be in \(0, inf\]$",
        ),
        (lambda: wind.make_params(gust_hold=-0.5), r"^gust_hold = -0\.5: must be in \[0, inf\]$"),
        (lambda: wind.make_params(gust_start=float("nan")), r"^gust_start = nan: must be finite$"),
        (lambda: wind.make_params(w20=-3.0), r"^w20 = -3\.0: must be in \[0, inf\]$"),
        (lambda: wind.make_params(w20=float("inf")), r"^w20 = inf: must be finite$"),
        (lambda: wind.make_params(altitude=0.0), r"^altitude = 0\.0: must be in \(0, 304\.8\]$"),
        (
            lambda: wind.make_params(altitude=500.0),
            r"^altitude = 500\.0: must be in \(0, 304\.8\]$",
        ),
        (lambda: wind.make_params(airspeed=0.0), r"^airspeed = 0\.0: must be in \(0, inf\]$"),
        (
            lambda: wind.make_params(gust_direction=(0, 0, 0)),
            r"^gust_direction = \[0, 0, 0\]: must be a non-zero vector$",
        ),
        (
            lambda: wind.make_params(mean=(1.0, 2.0)),
            r"^mean = \[1\., 2\.\]: must be of shape \(3,\)",
        ),
        (lambda: wind.make_params(heading="north"), r"^heading = 'north': must be a number$"),
        (
            lambda: wind.make_params(gusts=1.0),
            r"^WindParams.gusts = 1.0: must be a field of WindParams "
            r"\(unknown name; the fields are mean, ",
        ),
        (
            lambda: wind.make_params(gust_amplitude=[1.0, 2.0], w20=[1.0, 2.0, 3.0]),
            r"^make_params batch shapes = gust_amplitude \(2,\), w20 \(3,\): "
            r"must broadcast together$",
        ),
        (
            lambda: wind.dryden("extreme"),
            r"^level = 'extreme': must be one of 'light', 'moderate', 'severe'$",
        ),
        (lambda: wind.dryden(w20=0.0), r"^airspeed = None: must be given \(> 0\) when w20 = 0$"),
        (lambda: wind.gust(amplitude=-40.0), r"^gust_amplitude = -40\.0: must be in \[0, inf\]$"),
        (
            lambda: wind.stack([]),
            r"^params_seq = \[\]: must be a non-empty sequence of WindParams$",
        ),
    ],
)
def test_bad_params_raise_one_line_value_errors(call, pattern):
    with pytest.raises(ValueError) as err:
        call()
    msg = str(err.value)
    assert "\n" not in msg
    assert re.search(pattern, msg), msg


def test_dryden_without_airspeed_refuses_any_zero_w20_in_a_batch():
    """A batch of W20 with one calm entry needs an airspeed (the field cannot move past)."""
    with pytest.raises(ValueError, match="airspeed = None: must be given"):
        wind.dryden(w20=np.array([0.0, 5.0]))
    assert np.asarray(wind.dryden(w20=np.array([3.0, 5.0])).airspeed).tolist() == [3.0, 5.0]


def test_scalar_gust_direction_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"^gust_direction = 1.0: must be of shape \(3,\)"):
        wind.make_params(gust_direction=1.0)


def test_a_zero_gust_direction_in_a_batch_is_refused():
    with pytest.raises(ValueError, match="must be a non-zero vector"):
        wind.make_params(gust_direction=np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))
