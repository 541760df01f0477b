"""Scenario events (issue 14): plant randomisation, payload change, actuator faults, latency,
noise, dropouts and rate limits as per-run pytree leaves of `loop.Scenario.events`.

The bit-for-bit comparisons with the nominal program lay the nominal batch out as the
scenario batch (plant params per row, as randomisation makes them): XLA:CPU vectorises
a program differently when the plant params are shared by the rows, which changes the
last bits (docs/scenarios.md). Comparisons inside one program (an event row against a
neutral row) need no such care.
"""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gcjax import loop, pid, references, sensing, xla_flags
import plants_jax
from plants_jax import _hexa_model, events, fwmav, hexacopter, rigid_body, wind
from plants_jax.altitude_references import REFERENCES as ALT_REFS
from sweeps.execution import TraceCounter

DT = jnp.float64
STEPS = {"fwmav": 60, "hexacopter": 80}  # 1.2 s and 0.4 s
K_EVENT = {"fwmav": 30, "hexacopter": 40}  # the event's control step (mid-run)
HEXA_GAINS = [
    (30.0, 9.54, 9.54),
    (20.5, 0.046, 0.97),
    (16.9, 0.54, 0.54),
    (16.9, 0.54, 0.54),
    (20.5, 0.046, 0.97),
]


def _cast(tree):
    return jax.tree_util.tree_map(
        lambda x: (
            jnp.asarray(x, DT)
            if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
            else jnp.asarray(x)
        ),
        tree,
    )


def _case(name):
    """(plant, params, PID params, base scenario), float32."""
    if name == "fwmav":
        plant = fwmav.fwmav()
        cp = loop.stack([pid.make_pid_params(kp=0.85866, ki=6.35479, kd=0.668592, dt=plant.dt)])
        ref = loop.stack([references.make_reference("const10", ALT_REFS)])
    else:
        plant = hexacopter.hexacopter()
        cp = loop.stack(
            [pid.make_pid_params(kp=a, ki=b, kd=c, dt=plant.dt) for a, b, c in HEXA_GAINS]
        )
        zero = references.make_reference("step", a1=0.0, a2=0.0)
        ref = loop.stack(
            [references.make_reference("hexa_alt_step2", hexacopter.REFERENCES)] + [zero] * 4
        )
    n_ch = len(plant.channels)
    sc = loop.Scenario(ref, wind.dryden("light"), jax.random.PRNGKey(3), jnp.full((n_ch,), 0.01))
    return plant, _cast(plant.make_params()), _cast(cp), _cast(sc)


def _events(plant, pp, t_event, **kind):
    """ScenarioEvents (float32) of one class; kind: fault=(index, gain), payload=(m, pos),
    scale={field: factor}, latency, drop=(start, stop), rate, noise."""
    n_ch = len(plant.channels)
    pe = events.neutral(plant, pp)
    if "fault" in kind:
        i, g = kind["fault"]
        gain = np.array(pe.fault_gain)
        gain[i] = g
        pe = pe._replace(fault_t=np.float64(t_event), fault_gain=gain)
    if "payload" in kind:
        m, pos = kind["payload"]
        pe = pe._replace(
            payload_t=np.float64(t_event),
            payload_mass=np.float64(m),
            payload_pos=np.asarray(pos, np.float64),
        )
    if "scale" in kind:
        pe = pe._replace(
            scale=pe.scale._replace(
                **{
                    f: np.full(np.shape(getattr(pe.scale, f)), v, np.float64)
                    for f, v in kind["scale"].items()
                }
            )
        )
    se = sensing.neutral(n_ch, DT)
    if "latency" in kind:
        se = se._replace(latency=jnp.asarray(kind["latency"], jnp.int32))
    if "drop" in kind:
        se = se._replace(
            drop_start=jnp.asarray(kind["drop"][0], DT), drop_stop=jnp.asarray(kind["drop"][1], DT)
        )
    if "rate" in kind:
        se = se._replace(rate_limit=jnp.full((n_ch,), kind["rate"], DT))
    if "noise" in kind:
        se = se._replace(noise_std=jnp.full((n_ch,), kind["noise"], DT))
    return loop.ScenarioEvents(_cast(pe), _cast(se))


def _classes(plant, pp, t_event):
    """Every class, neutral first; the 100 % and 0 rows are the neutral-valued ones."""
    payload = (0.006, (0.01, 0.0, 0.0)) if plant.name == "fwmav" else (0.3, (0.05, 0.0, -0.02))
    mass = "mass" if plant.name == "fwmav" else "mass_body"
    return {
        "neutral": _events(plant, pp, t_event),
        "severity_100": _events(plant, pp, t_event, fault=(0, 1.0)),
        "latency_0_drop_0": _events(plant, pp, t_event, latency=0, drop=(0.0, 0.5)),
        "fault": _events(plant, pp, t_event, fault=(0, 0.6)),
        "payload": _events(plant, pp, t_event, payload=payload),
        "randomised": _events(plant, pp, t_event, scale={mass: 1.1}),
        "latency": _events(plant, pp, t_event, latency=2),
        "dropout": _events(plant, pp, t_event, drop=(0.2, 0.5)),
        "rate": _events(plant, pp, t_event, rate=0.5),
        "combined": _events(
            plant,
            pp,
            t_event,
            fault=(1, 0.7),
            payload=payload,
            latency=1,
            drop=(0.05, 0.5),
            rate=2.0,
            noise=0.01,
        ),
    }


def _mixed(name):
    """One vmapped run of every class, and the nominal program's run, for one plant."""
    plant, pp, cp, sc = _case(name)
    steps = STEPS[name]
    sim = loop.build_simulate(
        plant,
        pid.pid_controller(),
        physics=plants_jax.physics,
        horizon_steps=steps,
        dt=plant.dt,
        max_latency=3,
    )
    t_event = K_EVENT[name] * plant.dt
    classes = _classes(plant, pp, t_event)
    n = len(classes)
    rows = loop.stack([sc._replace(events=ev) for ev in classes.values()])
    counter = TraceCounter()
    batched = jax.jit(jax.vmap(counter.wrap(sim), in_axes=(None, None, 0)))(pp, cp, rows)
    # the nominal program in the batch's layout: plant params per row (randomisation makes
    # them so; XLA vectorises shared and per-row params differently)
    nominal = jax.jit(jax.vmap(sim, in_axes=(0, None, 0)))(
        loop.stack([pp] * n), cp, loop.stack([sc] * n)
    )
    return dict(
        plant=plant,
        pp=pp,
        cp=cp,
        sc=sc,
        sim=sim,
        names=list(classes),
        rows=rows,
        batched=batched,
        nominal=nominal,
        counter=counter,
        k_event=K_EVENT[name],
    )


@pytest.fixture(scope="module", params=["fwmav", "hexacopter"])
def mixed(request):
    return _mixed(request.param)


def _row(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _same(a, b, fields=loop.Records._fields + ("sum_e2", "max_abs_u", "sum_u2", "diverged")):
    for f in fields:
        np.testing.assert_array_equal(
            np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), err_msg=f
        )


def check_neutral_rows(name):
    """Latency 0, dropout rate 0 and severity 100 % (and all-neutral events) give the run
    without scenario events, bit for bit."""
    mixed = _mixed(name)
    for row in ("neutral", "severity_100", "latency_0_drop_0"):
        i = mixed["names"].index(row)
        _same(_row(mixed["batched"], i), _row(mixed["nominal"], i))
        s = _row(mixed["batched"], i).sense
        assert int(s.n_dropped) == 0 and not np.any(np.asarray(s.n_limited))


CHILD = """import sys
sys.path.insert(0, {tests!r})
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
import test_scenarios
test_scenarios.check_neutral_rows({name!r})
"""


@pytest.mark.parametrize("name", ["fwmav", "hexacopter"])
def test_neutral_values_reproduce_the_nominal_run_bit_for_bit(name):
    """`check_neutral_rows` under the codegen users run (XLA's default with the project's
    flags, `gcjax.xla_flags`): the two programs are compiled apart, and under the suite's
    quick codegen (conftest.py) they differ in the last bits. A child process, as XLA's
    flags are per process."""
    env = dict(os.environ, XLA_FLAGS=xla_flags.with_recommended(""))
    child = CHILD.format(tests=os.path.dirname(os.path.abspath(__file__)), name=name)
    proc = subprocess.run(
        [sys.executable, "-c", child], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-4000:]


def test_an_event_changes_nothing_before_its_time(mixed):
    """Fault and payload rows equal the neutral row bit for bit up to the event's step (the
    record at step k is the state before step k is integrated), and differ after it."""
    b, k = mixed["batched"], mixed["k_event"]
    base = _row(b, mixed["names"].index("neutral"))
    for name in ("fault", "payload"):
        run = _row(b, mixed["names"].index(name))
        for f in ("y", "u", "e"):
            np.testing.assert_array_equal(
                np.asarray(getattr(run, f))[: k + 1],
                np.asarray(getattr(base, f))[: k + 1],
                err_msg=f,
            )
        assert np.any(np.asarray(run.y)[k + 1 :] != np.asarray(base.y)[k + 1 :]), name


def test_mixed_batch_equals_the_runs_one_by_one_and_traces_once(mixed):
    """Every class in one vmap: one trace, and each row equals its run alone."""
    assert mixed["counter"].count == 1
    single = jax.jit(mixed["sim"])
    for i, name in enumerate(mixed["names"]):
        one = single(mixed["pp"], mixed["cp"], _row(mixed["rows"], i))
        for f in ("y", "u", "sum_e2"):
            np.testing.assert_allclose(
                np.asarray(getattr(one, f)),
                np.asarray(getattr(_row(mixed["batched"], i), f)),
                rtol=1e-9,
                atol=1e-10,
                err_msg=f"{name}.{f}",
            )
        np.testing.assert_array_equal(
            np.asarray(one.sense.n_dropped), np.asarray(_row(mixed["batched"], i).sense.n_dropped)
        )


def test_sensing_is_counted_and_dropouts_are_held_samples(mixed):
    b, names = mixed["batched"], mixed["names"]
    drop = _row(b, names.index("dropout"))
    n_bad = np.asarray(drop.ctrl_state.n_bad_obs)
    assert int(drop.sense.n_dropped) > 0
    np.testing.assert_array_equal(n_bad, int(drop.sense.n_dropped))  # every channel held
    assert int(np.isnan(np.asarray(drop.e)[:, 0]).sum()) == int(drop.sense.n_dropped)
    rate = _row(b, names.index("rate"))
    assert np.asarray(rate.sense.n_limited).sum() > 0


def test_latency_delays_the_measurement_by_n_steps(mixed):
    """e seen at step k is r(k) - y(k - n) exactly (noise 0 here: y + 0 * n = y)."""
    if mixed["plant"].name != "fwmav":
        pytest.skip("one plant is enough")
    plant, pp, cp = mixed["plant"], mixed["pp"], mixed["cp"]
    sc = mixed["sc"]._replace(noise_std=jnp.zeros((1,), DT))
    sc = sc._replace(events=_events(plant, pp, 0.0, latency=2))
    tr = jax.jit(mixed["sim"])(pp, cp, sc)
    r, y, e = (np.asarray(x)[:, 0] for x in (tr.r, tr.y, tr.e))
    np.testing.assert_array_equal(e[2:], r[2:] - y[:-2])
    np.testing.assert_array_equal(e[:2], r[:2] - y[0])  # buffer filled with y(0)


def test_rate_limit_bounds_each_step():
    n = 3
    sp = sensing.neutral(n, DT)._replace(rate_limit=jnp.asarray([1.0, 10.0, jnp.inf], DT))
    ss = sensing.init(jnp.zeros(n, DT), jnp.zeros(n, DT), 0)
    us = jnp.asarray(np.random.default_rng(0).normal(size=(50, n)) * 2.0, DT)

    def body(s, ku):
        k, u = ku
        s, ua, _ = sensing.rate_limit(s, sp, k, k * 0.1, u, 0.1)
        return s, ua

    ss, ua = jax.lax.scan(body, ss, (jnp.arange(50), us))
    d = np.abs(np.diff(np.asarray(ua), axis=0))
    assert np.all(d[:, 0] <= 0.1 + 1e-6) and np.all(d[:, 1] <= 1.0 + 1e-6)
    np.testing.assert_array_equal(np.asarray(ua)[:, 2], np.asarray(us)[:, 2])  # inf: none
    assert int(ss.n_limited[0]) > 0 and int(ss.n_limited[2]) == 0


def test_rotor_fault_scales_that_rotors_thrust_by_exactly_k():
    """After t_f the failed rotor gives k x its thrust (the mixer unchanged): at hover, the
    vertical acceleration drops by (1 - k) k_f ω_i² / M and the yaw torque follows."""
    plant = hexacopter.hexacopter()
    pp = plant.make_params()
    s = plant.init_state(pp)
    cmd, _ = plant.actuator(hexacopter.hover_trim(pp), pp)
    ev = events.neutral(plant, pp)._replace(
        fault_t=np.asarray(1.0), fault_gain=np.asarray([1, 1, 0.6, 1, 1, 1.0])
    )
    before = events.at(0.99, ev)
    after = events.at(1.0, ev)
    np.testing.assert_array_equal(np.asarray(before.gain), np.ones(6))
    np.testing.assert_array_equal(np.asarray(after.gain), [1, 1, 0.6, 1, 1, 1])
    w = jnp.zeros(3)
    d0 = plant.dynamics(s, cmd, w, pp)
    d1 = plant.dynamics_ev(s, cmd, w, pp, after)
    np.testing.assert_array_equal(
        np.asarray(plant.dynamics_ev(s, cmd, w, pp, before).vel), np.asarray(d0.vel)
    )
    m = float(_hexa_model.total_mass(pp))
    thrust_i = float(pp.k_f) * float(s.rotor[2]) ** 2
    np.testing.assert_allclose(float(d0.vel[2] - d1.vel[2]), 0.4 * thrust_i / m, rtol=1e-12)
    alloc = _hexa_model.allocation(pp)
    np.testing.assert_allclose(
        np.asarray(_hexa_model.rotor_wrench(s.rotor, alloc, after.gain)),
        np.asarray(_hexa_model.rotor_wrench(s.rotor, alloc))
        - 0.4 * np.asarray(alloc[:, 2]) * float(s.rotor[2]) ** 2,
        rtol=1e-12,
        atol=1e-15,
    )
    np.testing.assert_array_equal(np.asarray(d1.rotor), np.asarray(d0.rotor))  # mixer not told


def test_wing_fault_scales_that_wings_amplitude_by_exactly_k():
    """The failed wing strokes k x the commanded amplitude: the force and moment are those
    of the aerodynamics at that amplitude."""
    plant = fwmav.fwmav(attitude="free")
    pp = plant.make_params()
    s = rigid_body.rigid_state(pos=(0, 0, 1.0), vel=(0.1, 0.0, 0.2))
    act, _ = plant.actuator(jnp.asarray([0.1]), pp)
    gain = jnp.asarray([0.7, 1.0, 1.0, 1.0])
    ex = events.EventInputs(gain, jnp.asarray(0.0), jnp.zeros(3))
    d1 = plant.dynamics_ev(s, act, jnp.zeros(3), pp, ex)
    d_ref = plant.dynamics(s, act._replace(amplitude=act.amplitude * gain), jnp.zeros(3), pp)
    for a, b in zip(d1, d_ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-13)
    f0, _ = fwmav.forces_and_moments(s, act, jnp.zeros(3), pp)
    f1, _ = fwmav.forces_and_moments(
        s, act._replace(amplitude=act.amplitude * gain), jnp.zeros(3), pp
    )
    assert abs(float(f1[2])) < abs(float(f0[2]))


def test_payload_updates_mass_cg_and_inertia_by_the_parallel_axis_theorem():
    pp = fwmav.make_params(cg_x=0.002, cg_z=-0.001)
    m, r = 0.006, np.array([0.02, 0.0, 0.0])
    p = fwmav.payload_params(pp, jnp.asarray(m), jnp.asarray(r))
    M = float(pp.mass)
    c = np.array([0.002, 0.0, -0.001])
    c_new = (M * c + m * r) / (M + m)
    np.testing.assert_allclose([p.cg_x, p.cg_y, p.cg_z], c_new, rtol=1e-12, atol=1e-15)

    def point(mass, d):
        return mass * (d @ d * np.eye(3) - np.outer(d, d))

    tensor = (
        np.diag([pp.inertia_xx, pp.inertia_yy, pp.inertia_zz])
        + point(M, c - c_new)
        + point(m, r - c_new)
    )
    np.testing.assert_allclose(
        [p.inertia_xx, p.inertia_yy, p.inertia_zz], np.diag(tensor), rtol=1e-12
    )
    assert float(p.mass) == M + m
    assert np.all(np.linalg.eigvalsh(tensor) > 0)
    same = fwmav.payload_params(pp, jnp.asarray(0.0), jnp.asarray(r))
    for a, b in zip(same, pp):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # hexacopter: the payload is a point mass of the Newton-Euler about O
    plant = hexacopter.hexacopter()
    hp = plant.make_params()
    s = plant.init_state(hp)
    cmd, _ = plant.actuator(hexacopter.hover_trim(hp), hp)
    thrust = float(jnp.sum(hp.k_f * s.rotor**2))
    ex = events.EventInputs(jnp.ones(6), jnp.asarray(0.4), jnp.asarray([0.0, 0.0, 0.0]))
    d = plant.dynamics_ev(s, cmd, jnp.zeros(3), hp, ex)
    mt = float(_hexa_model.total_mass(hp)) + 0.4
    np.testing.assert_allclose(float(d.vel[2]), thrust / mt - float(hp.gravity), rtol=1e-12)


def test_one_trace_per_controller_kind_for_a_batch_of_every_class(mixed):
    """The G-controller's loop over the same mixed batch traces once too (traced by
    `jax.eval_shape`: a trace is what a compile costs; nothing is compiled here)."""
    import gcjax

    plant, pp = mixed["plant"], mixed["pp"]
    spec = gcjax.GSpec(capacity=4)
    n_ch = len(plant.channels)
    gp = _cast(
        loop.stack(
            [gcjax.make_params(spec, dt=plant.dt, z_scale=(10.0, 10.0)) for _ in range(n_ch)]
        )
    )
    sim = loop.build_simulate(
        plant,
        gcjax.g_controller(spec),
        physics=plants_jax.physics,
        horizon_steps=STEPS[plant.name],
        dt=plant.dt,
        max_latency=3,
    )
    counter = TraceCounter()
    out = jax.eval_shape(
        jax.vmap(counter.wrap(sim), in_axes=(None, None, 0)), pp, gp, mixed["rows"]
    )
    assert counter.count == 1 and out.y.shape[0] == len(mixed["names"])
