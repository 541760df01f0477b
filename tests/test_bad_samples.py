"""Bad sensor samples in every controller kind: a non-finite e or edot is a held step.

A run with a NaN (or inf) burst mid-run must end in the same state, bit for bit (apart
from the counter `n_bad_obs`), as a run of the same sequence with the bad samples left
out, and its outputs after the burst must be those of that run.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax import sliding_law
from gcjax import ts_fuzzy as TS
from gcjax._types import Obs
from gcjax.pid import make_pid_params, pid_controller

T, BURST = 40, slice(15, 21)


def _scan(ctrl, params, e, edot, sat):
    def body(state, x):
        state, u, _ = ctrl.update(state, Obs(x[0], x[1], 0 * x[0], 0 * x[0], x[2]), params)
        return state, u

    return jax.lax.scan(body, ctrl.init(params), (e, edot, sat))


def _controllers():
    rng = np.random.default_rng(0)
    ts_params = TS.make_ts_params(
        5, 3, conseq=rng.normal(size=(5, 4)), dt=0.05, z_scale=(2.0, 3.0, 1.0), u_max=4.0
    )
    return {
        "pid": (
            pid_controller(),
            make_pid_params(kp=2.0, ki=0.7, kd=0.3, dt=0.05, tau_d=0.1, u_max=3.0),
        ),
        "ts": (TS.ts_controller(5, 3), ts_params),
        "sliding": (
            sliding_law.sliding_controller(),
            sliding_law.make_sliding_params(alpha=(1.0, 0.3, 0.5), u_arc_max=3.0, dt=0.05),
        ),
        "g": (
            gcjax.g_controller(gcjax.GSpec(capacity=4, g_law="leak")),
            gcjax.make_params(
                gcjax.GSpec(capacity=4, g_law="leak"),
                dt=0.05,
                g_leak=0.5,
                alpha_init=(1.0, 0.3, 0.5),
                nu=0.1,
                alpha_max=(5.0, 3.0, 3.0),
                u_arc_max=3.0,
            ),
        ),
    }


KINDS = ["pid", "ts", "sliding", "g"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("field", ["e", "edot", "both"])
def test_burst_is_a_hold(kind, bad, field):
    ctrl, params = _controllers()[kind]
    t = np.arange(T) * 0.05
    e = np.sin(1.3 * t) + 0.2
    edot = 1.3 * np.cos(1.3 * t)
    sat = (np.arange(T) % 7) == 3
    e_bad, edot_bad = e.copy(), edot.copy()
    if field in ("e", "both"):
        e_bad[BURST] = bad
    if field in ("edot", "both"):
        edot_bad[BURST] = bad
    keep = np.ones(T, bool)
    keep[BURST] = False
    run = jax.jit(lambda a, b, c: _scan(ctrl, params, a, b, c))
    s_bad, u_bad = run(jnp.asarray(e_bad), jnp.asarray(edot_bad), jnp.asarray(sat))
    s_skip, u_skip = run(jnp.asarray(e[keep]), jnp.asarray(edot[keep]), jnp.asarray(sat[keep]))
    n_burst = BURST.stop - BURST.start
    assert int(s_bad.n_bad_obs) == n_burst and int(s_skip.n_bad_obs) == 0
    for f in s_bad._fields:
        if f != "n_bad_obs":
            np.testing.assert_array_equal(
                np.asarray(getattr(s_bad, f)), np.asarray(getattr(s_skip, f)), err_msg=f
            )
    u_bad, u_skip = np.asarray(u_bad), np.asarray(u_skip)
    assert np.all(np.isfinite(u_bad))
    # during the burst: the last output before it; after it: the run without the burst
    np.testing.assert_array_equal(u_bad[BURST], u_bad[BURST.start - 1])
    np.testing.assert_array_equal(u_bad[keep], u_skip)
    assert np.ptp(u_skip[BURST.start :]) > 0  # the outputs move: the check can fail


@pytest.mark.parametrize("kind", ["pid", "ts"])
def test_held_step_has_finite_gradient(kind):
    ctrl, params = _controllers()[kind]
    e = jnp.asarray([0.5, np.nan, 0.3, 0.1])

    def cost(kp_or_scale):
        p = (
            params._replace(kp=kp_or_scale)
            if kind == "pid"
            else params._replace(conseq=params.conseq * kp_or_scale)
        )
        _, u = _scan(ctrl, p, e, 0 * e + 0.2, jnp.zeros(4, bool))
        return jnp.sum(u**2)

    g = jax.grad(cost)(jnp.asarray(1.5))
    assert np.isfinite(float(g)) and float(g) != 0.0
