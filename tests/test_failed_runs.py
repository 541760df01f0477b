"""Honest metrics for failed runs: a diverged run's error metrics are NaN with the time its
plant froze; a run far off its reference is flagged `blown_up` (metrics.BLOWUP_FACTOR)."""

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import loop, metrics, pid, references
import plants_jax
from plants_jax import small, wind
from plants_jax.altitude_references import REFERENCES as ALT_REFS
from sweeps import studies

BOUND = 20.0


def _runs():
    plant = small.vertical_mass()
    pp = plant.make_params()
    gains = [(-40.0, 0.0, 0.0), (40.0, 10.0, 10.0)]  # positive feedback; the tuned PID
    cp = loop.stack(
        [
            loop.stack([pid.make_pid_params(kp=kp, ki=ki, kd=kd, dt=plant.dt, u_max=15.0)])
            for kp, ki, kd in gains
        ]
    )
    sc = loop.Scenario(
        loop.stack([references.make_reference("const10", ALT_REFS)]),
        wind.none(),
        jax.random.PRNGKey(0),
        jnp.zeros((1,)),
    )

    def batch(record_every, bound):
        sim = loop.build_simulate(
            plant,
            pid.pid_controller(),
            physics=plants_jax.physics,
            horizon_steps=300,
            dt=plant.dt,
            record_every=record_every,
            diverge_bound=bound,
        )
        return jax.jit(jax.vmap(lambda c: sim(pp, c, sc)))(cp), sc

    return batch


def test_diverged_run_has_nan_metrics_and_its_divergence_time():
    batch = _runs()
    tr, sc = batch(3, BOUND)
    assert np.asarray(tr.diverged).tolist() == [True, False]
    m = jax.vmap(metrics.summarize_trace, in_axes=(0, None))(tr, sc.ref)
    for k in metrics.DIVERGED_NAN:
        assert np.isnan(np.asarray(m[k])[0]).all(), k
    assert np.isfinite(np.asarray(m["rmse"])[1]).all()
    rmse = np.asarray(loop.rmse(tr))
    assert np.isnan(rmse[0, 0]) and np.isfinite(rmse[1, 0])
    assert np.asarray(m["blown_up"]).tolist() == [[True], [False]]
    # the divergence time: the step whose integration first left the bound, per the same
    # runs without a bound (fine records), to within the stride of 3 steps
    free, _ = batch(1, 1e30)
    z = np.asarray(free.y)[0, :, 0]
    zdot = -np.asarray(free.edot)[0, :, 0]  # const reference: rdot = 0
    first_out = int(np.argmax((np.abs(z) > BOUND) | (np.abs(zdot) > BOUND)))
    t_true = float(np.asarray(free.t)[0, first_out - 1])
    t_div = float(np.asarray(m["diverged_at"])[0, 0])
    assert 0 < t_div < 3.0 and abs(t_div - t_true) <= 3 * 0.01 + 1e-9, (t_div, t_true)
    assert np.isnan(np.asarray(m["diverged_at"])[1, 0])
    # the studies' per-run metrics (every output: results.csv, stats, points)
    out = jax.vmap(lambda t, r: studies.run_metrics(t, r, 0.01, False), in_axes=(0, None))(
        tr, sc.ref
    )
    for k in ("rmse", "ise", "effort", "settling_time", "max_abs_u"):
        assert np.isnan(np.asarray(out[k])[0]).all() and np.isfinite(np.asarray(out[k])[1]).all()
    res = {k: np.asarray(v) for k, v in out.items()}
    assert studies.failed_runs(res).tolist() == [True, False]


def test_blown_up_threshold():
    r = jnp.asarray([[0.0], [4.0], [-4.0]])  # scale: max(8, 4) = 8
    f = metrics.BLOWUP_FACTOR
    assert not bool(metrics.blown_up(jnp.asarray([f * 8.0]), r)[0])
    assert bool(metrics.blown_up(jnp.asarray([f * 8.0 * 1.01]), r)[0])
    assert not bool(metrics.blown_up(jnp.asarray([jnp.nan]), r)[0])
    # a channel held at 0 has no scale: never blown up by the rule
    assert not bool(metrics.blown_up(jnp.asarray([1e9]), jnp.zeros((3, 1)))[0])
