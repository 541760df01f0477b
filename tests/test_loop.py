"""The closed loop: vmapped batch == one by one, tracking on the small plant, counters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax import loop, metrics, pid, references
import plants_jax
from plants_jax import small, wind
from plants_jax.altitude_references import REFERENCES as ALT_REFS

STEPS = 400


@pytest.fixture(scope="module")
def setup():
    plant = small.vertical_mass()
    pp = plant.make_params()
    spec = gcjax.GSpec(capacity=4)
    gp = loop.stack(
        [
            gcjax.make_params(
                spec,
                dt=plant.dt,
                z_scale=(10.0, 10.0),
                u_arc_max=2.0,
                alpha_init=(0.3, 0.3, 0.1),
                alpha_max=(2.0, 2.0, 2.0),
                gamma=(0.01, 0.01, 0.0),
            )
        ]
    )
    refs = ["const10", "sq01_a1", "sine1", "step_5_10"]
    winds = [
        wind.none(),
        wind.gust(amplitude=2.0, direction=(0, 0, 1), start=1.0),
        wind.dryden("light"),
        wind.none(),
    ]
    sc = loop.stack(
        [
            loop.Scenario(
                loop.stack([references.make_reference(r, ALT_REFS)]),
                w,
                jax.random.PRNGKey(i),
                jnp.full((1,), 0.01 * i),
            )
            for i, (r, w) in enumerate(zip(refs, winds))
        ]
    )
    return plant, pp, gcjax.g_controller(spec), gp, sc


def test_vmapped_batch_equals_one_by_one(setup):
    plant, pp, ctrl, gp, sc = setup
    sim = loop.build_simulate(
        plant, ctrl, physics=plants_jax.physics, horizon_steps=STEPS, dt=plant.dt, record_every=4
    )
    batched = jax.jit(jax.vmap(sim, in_axes=(None, None, 0)))(pp, gp, sc)
    single = jax.jit(sim)
    for i in range(sc.key.shape[0]):
        one = single(pp, gp, jax.tree_util.tree_map(lambda x: x[i], sc))
        for a, b in zip(
            jax.tree_util.tree_leaves(one),
            jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[i], batched)),
        ):
            np.testing.assert_allclose(
                np.asarray(a, float), np.asarray(b, float), rtol=1e-12, atol=1e-12
            )


def test_vmapped_over_params_equals_one_by_one(setup):
    plant, pp, ctrl, gp, sc = setup
    sim = loop.build_simulate(
        plant, ctrl, physics=plants_jax.physics, horizon_steps=200, dt=plant.dt
    )
    s0 = jax.tree_util.tree_map(lambda x: x[1], sc)
    # rho_b and the first sliding gain: rho_b alone leaves this 200-step run unchanged
    rho = jnp.asarray([0.005, 0.02, 0.08])
    a0 = jnp.asarray([0.1, 0.3, 0.6])
    gps = jax.vmap(
        lambda r, a: gp._replace(
            rho_b=jnp.broadcast_to(r, gp.rho_b.shape), alpha_init=gp.alpha_init.at[..., 0].set(a)
        )
    )(rho, a0)
    batched = jax.jit(jax.vmap(sim, in_axes=(None, 0, None)))(pp, gps, s0)
    for i in range(3):
        one = jax.jit(sim)(pp, jax.tree_util.tree_map(lambda x: x[i], gps), s0)
        for a, b in zip(
            jax.tree_util.tree_leaves(one),
            jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[i], batched)),
        ):
            np.testing.assert_allclose(
                np.asarray(a, float), np.asarray(b, float), rtol=1e-12, atol=1e-12
            )
    assert len({float(batched.sum_e2[i, 0]) for i in range(3)}) == 3  # the batch differs


def test_record_stride_keeps_exact_accumulators(setup):
    plant, pp, ctrl, gp, sc = setup
    s0 = jax.tree_util.tree_map(lambda x: x[2], sc)
    full = jax.jit(
        loop.build_simulate(
            plant, ctrl, physics=plants_jax.physics, horizon_steps=STEPS, dt=plant.dt
        )
    )(pp, gp, s0)
    strided = jax.jit(
        loop.build_simulate(
            plant,
            ctrl,
            physics=plants_jax.physics,
            horizon_steps=STEPS,
            dt=plant.dt,
            record_every=8,
        )
    )(pp, gp, s0)
    assert strided.t.shape == (STEPS // 8,)
    np.testing.assert_allclose(strided.sum_e2, full.sum_e2, rtol=1e-12)
    np.testing.assert_allclose(strided.y[:, 0], full.y[::8, 0], rtol=1e-12)
    np.testing.assert_allclose(
        loop.rmse(full)[0], metrics.rmse(full.r[:, 0], full.y[:, 0]), rtol=1e-12
    )


def test_g_controller_tracks_constant_from_empty_rule_base(setup):
    plant, pp, ctrl, gp, _ = setup
    sc = loop.Scenario(
        loop.stack([references.make_reference("const10", ALT_REFS, offset=2.0)]),
        wind.none(),
        jax.random.PRNGKey(0),
        jnp.zeros((1,)),
    )
    steps = 3000
    tr = jax.jit(
        loop.build_simulate(
            plant, ctrl, physics=plants_jax.physics, horizon_steps=steps, dt=plant.dt
        )
    )(pp, gp, sc)
    e = np.asarray(tr.r[:, 0] - tr.y[:, 0])
    settled = np.sqrt(np.mean(e[steps // 2 :] ** 2))
    assert settled < 0.02, settled  # measured 0.0013 m with one rule
    n_rules = int(tr.n_rules[-1, 0])
    assert 1 <= n_rules < 4
    assert not bool(tr.diverged)


def test_g_controller_tracks_sine_from_empty_rule_base(setup):
    plant, pp, ctrl, gp, _ = setup
    ref = references.make_reference("sine", amp=1.0, freq=0.2, offset=2.0)
    sc = loop.Scenario(loop.stack([ref]), wind.none(), jax.random.PRNGKey(0), jnp.zeros((1,)))
    steps = 3000
    tr = jax.jit(
        loop.build_simulate(
            plant, ctrl, physics=plants_jax.physics, horizon_steps=steps, dt=plant.dt
        )
    )(pp, gp, sc)
    e = np.asarray(tr.r[:, 0] - tr.y[:, 0])
    settled = np.sqrt(np.mean(e[steps // 2 :] ** 2))
    assert settled < 0.2, settled  # measured 0.105 m (amplitude 1 m) with two rules
    assert 1 <= int(tr.n_rules[-1, 0]) < 4


def test_pid_tracks_small_plant():
    plant = small.vertical_mass()
    pp = plant.make_params()
    cp = loop.stack([pid.make_pid_params(kp=0.3, ki=0.1, kd=0.3, dt=plant.dt)])
    ref = references.make_reference("step", t1=1.0, a1=2.0, t2=1.0, a2=0.0)
    sc = loop.Scenario(loop.stack([ref]), wind.none(), jax.random.PRNGKey(0), jnp.zeros((1,)))
    tr = jax.jit(
        loop.build_simulate(
            plant, pid.pid_controller(), physics=plants_jax.physics, horizon_steps=3000, dt=plant.dt
        )
    )(pp, cp, sc)
    e = np.asarray(tr.r[:, 0] - tr.y[:, 0])
    assert np.sqrt(np.mean(e[2000:] ** 2)) < 0.02
    m = metrics.summarize_trace(tr, sc.ref)
    assert np.isfinite(m["settling_time"][0]) and m["settling_time"][0] < 15.0


def test_diverged_run_is_flagged_and_frozen():
    plant = small.vertical_mass()
    pp = plant.make_params(a_min=-1.0)
    cp = loop.stack([pid.make_pid_params(kp=-50.0, dt=plant.dt)])  # unstable on purpose
    sc = loop.Scenario(
        loop.stack([references.make_reference("const10", ALT_REFS)]),
        wind.none(),
        jax.random.PRNGKey(0),
        jnp.zeros((1,)),
    )
    # 800 steps test what 3,000 did: z falls past the bound at step 623 (measured)
    tr = jax.jit(
        loop.build_simulate(
            plant,
            pid.pid_controller(),
            physics=plants_jax.physics,
            horizon_steps=800,
            dt=plant.dt,
            diverge_bound=100.0,
        )
    )(pp, cp, sc)
    assert bool(tr.diverged)
    leaves = jax.tree_util.tree_leaves(tr.plant_state)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    # frozen at the last state inside the bound: the output stops moving after it moved
    assert all(np.all(np.abs(np.asarray(x)) <= 100.0) for x in leaves)
    y = np.asarray(tr.y[:, 0])
    frozen = np.flatnonzero(np.diff(y) != 0)[-1] + 1
    assert 500 < frozen < 750 and abs(y[frozen] - y[0]) > 1.0, (frozen, y[frozen])
    e = np.asarray(tr.r[:, 0] - tr.y[:, 0])
    assert float(tr.sum_e2[0]) < float(np.sum(e * e))  # stopped accumulating


def test_bad_build_arguments():
    plant = small.vertical_mass()
    with pytest.raises(ValueError, match="record_every = 3: must be a divisor"):
        loop.build_simulate(
            plant,
            pid.pid_controller(),
            physics=plants_jax.physics,
            horizon_steps=100,
            dt=0.01,
            record_every=3,
        )
    with pytest.raises(ValueError, match="dt = 0"):
        loop.build_simulate(
            plant, pid.pid_controller(), physics=plants_jax.physics, horizon_steps=100, dt=0.0
        )


def test_simulator_is_its_three_stages_and_holds_its_structure(setup):
    """`build_simulate` returns a frozen `Simulator`: a call equals start + advance over all
    blocks + finish, it records what it was built with, and it cannot be changed."""
    import dataclasses

    plant, pp, ctrl, gp, sc = setup
    sim = loop.build_simulate(
        plant, ctrl, physics=plants_jax.physics, horizon_steps=12, dt=plant.dt, record_every=4
    )
    assert isinstance(sim, loop.Simulator)
    assert (
        sim.horizon_steps,
        sim.dt,
        sim.n_channels,
        sim.record_every,
        sim.n_blocks,
        sim.max_latency,
    ) == (12, plant.dt, 1, 4, 3, 0)
    one = jax.tree_util.tree_map(lambda x: x[0], sc)
    whole = sim(pp, gp, one)
    c, rec = sim.advance(sim.start(pp, gp, one), pp, gp, one, sim.n_blocks)
    staged = sim.finish(c, rec)
    for a, b in zip(jax.tree_util.tree_leaves(whole), jax.tree_util.tree_leaves(staged)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(dataclasses.FrozenInstanceError):
        sim.dt = 0.5


def test_controller_params_at_another_dt_are_one_line(setup):
    """The loop owns dt: params made for another step (make_params' default 1e-3 in a
    10 ms loop) stop a concrete call with one line naming both; a matching channel does
    not hide a mismatched one; under jit the builder answers for dt (nothing raised)."""
    plant, pp, ctrl, gp, sc = setup
    sim = loop.build_simulate(
        plant, ctrl, physics=plants_jax.physics, horizon_steps=10, dt=plant.dt
    )
    one = jax.tree_util.tree_map(lambda x: x[0], sc)
    spec = gcjax.GSpec(capacity=4)
    wrong = loop.stack([gcjax.make_params(spec)])
    with pytest.raises(
        ValueError,
        match=r"^ctrl_params.dt = 0.001: must be the loop's dt = "
        r"0.01 s \(make the controller's params with "
        r"dt=0.01\)$",
    ):
        sim(pp, wrong, one)
    with pytest.raises(ValueError, match=r"ctrl_params.dt = 0.02"):
        sim.start(pp, gp._replace(dt=jnp.asarray([0.02])), one)
    mixed = loop.stack([pid.make_pid_params(dt=0.01), pid.make_pid_params(dt=0.005)])
    with pytest.raises(ValueError, match=r"ctrl_params.dt = 0.005"):
        loop.check_dt(mixed, 0.01)
    loop.check_dt(mixed._replace(dt=jnp.full((2,), 0.01)), 0.01)
    assert int(sim(pp, gp, one).n_steps) == 10
    assert int(jax.jit(sim)(pp, wrong, one).n_steps) == 10


def _ignoring_saturation(ctrl):
    """The same controller told the actuator is never saturated (anti-windup defeated)."""

    def update(state, obs, params):
        return ctrl.update(state, obs._replace(saturated=jnp.zeros_like(obs.saturated)), params)

    return ctrl._replace(update=update)


def test_loop_does_not_wind_up_with_tight_actuator(setup):
    plant, _, ctrl, gp, _ = setup
    pp = plant.make_params(a_max=0.8)  # barely above the hover trim 0.707
    sc = loop.Scenario(
        loop.stack([references.make_reference("step", t1=0.0, a1=10.0, t2=15.0, a2=-10.0)]),
        wind.none(),
        jax.random.PRNGKey(0),
        jnp.zeros((1,)),
    )
    steps = 3000

    def run(c):
        tr = jax.jit(
            loop.build_simulate(
                plant, c, physics=plants_jax.physics, horizon_steps=steps, dt=plant.dt
            )
        )(pp, gp, sc)
        y = np.asarray(tr.y[:, 0])
        under = float(-y[np.asarray(tr.t) >= 15.0].min())  # the reference is back at 0
        return float(loop.rmse(tr)[0]), under, abs(float(np.asarray(tr.ctrl_state.int_e)[0]))

    rmse, under, int_e = run(ctrl)
    rmse_wound, under_wound, int_e_wound = run(_ignoring_saturation(ctrl))
    # measured: 2.48 m RMSE, 0.77 m undershoot, |∫e| 0.005 vs 133 m, 275 m, 3.8e3 without
    assert rmse < 3.0 and under < 1.0, (rmse, under)
    assert rmse_wound > 10 * rmse and under_wound > 10 * under
    assert int_e < 1.0 < int_e_wound


def test_gcjax_needs_nothing_of_plants_jax():
    import subprocess
    import sys

    code = (
        "import sys, gcjax, gcjax.loop, gcjax.numpy_reference, gcjax.validate; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'plants_jax'))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


class _Calm:
    """A disturbance of our own: no state, still air."""

    @staticmethod
    def init(key, params):
        return ()

    @staticmethod
    def step(state, t, dt, params):
        return state, jnp.zeros((3,))


def test_the_loop_flies_in_the_physics_it_is_given(setup):
    plant, pp, ctrl, gp, sc = setup
    s0 = jax.tree_util.tree_map(lambda x: x[0], sc)  # still air in plants_jax too

    def run(physics):
        return jax.jit(
            loop.build_simulate(plant, ctrl, physics=physics, horizon_steps=200, dt=plant.dt)
        )(pp, gp, s0)

    ours = run(plants_jax.physics)
    calm = run(loop.Physics(disturbance=_Calm, integrator=plants_jax.step))
    np.testing.assert_array_equal(np.asarray(calm.y), np.asarray(ours.y))
    frozen = run(loop.Physics(plants_jax.wind, lambda plant, state, *_: state))
    assert np.ptp(np.asarray(frozen.y)) == 0.0 < np.ptp(np.asarray(ours.y))


def test_plant_events_need_an_event_model():
    from plants_jax import events, hexacopter

    plant = hexacopter.hexacopter()
    pp = plant.make_params()
    ctrl = pid.pid_controller()
    cp = loop.stack([pid.make_pid_params(dt=plant.dt)] * len(plant.channels))
    ev = loop.ScenarioEvents(plant=events.neutral(plant, pp))
    ref = references.make_reference("const10", ALT_REFS)
    sc = loop.Scenario(
        loop.stack([ref] * len(plant.channels)),
        wind.none(),
        jax.random.PRNGKey(0),
        jnp.zeros((len(plant.channels),)),
        events=ev,
    )
    sim = loop.build_simulate(
        plant, ctrl, physics=loop.Physics(wind, plants_jax.step), horizon_steps=2, dt=plant.dt
    )
    with pytest.raises(ValueError, match="physics.events = None"):
        sim(pp, cp, sc)
