"""Capacity buckets (gcjax.capacity): a run at a small capacity that did not overflow,
padded, is the run at the configured capacity; one that overflowed moves up a bucket."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax import capacity
from gcjax._types import Obs
from gcjax.validate import InputError
from sweeps.bench_workloads import g_params_overrides, scripted_signal

STEPS = 1500  # 30 s of the scripted signal: 5-7 rules under the paper's parameters


def _runner(spec_kw, steps=STEPS, scale=1.0):
    """run(c) -> final GState of the scripted signal at capacity c (jit, one per c)."""
    e, edot, sat = scripted_signal(steps)
    xs = (jnp.asarray(e) * scale, jnp.asarray(edot) * scale, jnp.asarray(sat))

    def run(c):
        spec = gcjax.GSpec(capacity=c, **spec_kw)
        ctrl = gcjax.g_controller(spec)
        p = gcjax.make_params(spec, **{**g_params_overrides(), "dt": 0.02})
        zero = jnp.zeros(())

        def body(st, x):
            st, u, _ = ctrl.update(st, Obs(x[0], x[1], zero, zero, x[2]), p)
            return st, u

        return jax.jit(lambda: jax.lax.scan(body, ctrl.init(p), xs))(), spec, p

    return run


def _assert_same_state(a, b, rtol=0.0, atol=0.0):
    for f in a._fields:
        np.testing.assert_allclose(
            np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), rtol=rtol, atol=atol, err_msg=f
        )


#: a smaller capacity sums over fewer slots in another order: the same run to rounding
CLOSE = dict(rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    "spec_kw",
    [
        dict(g_mode="global"),
        dict(g_mode="local"),
        dict(g_mode="global", prune=True, merge=True, consequent_inputs=("e", "edot", "rdot")),
    ],
    ids=["global", "local", "prune_merge_ff"],
)
def test_a_run_that_did_not_overflow_is_the_run_at_the_configured_capacity(spec_kw):
    run = _runner(spec_kw)
    (small, u_small), _, _ = run(8)
    (big, u_big), spec16, p16 = run(16)
    assert int(small.n_overflow) == 0 and 2 <= int(jnp.sum(small.active)) <= 8
    assert int(small.n_grown) >= 3
    np.testing.assert_allclose(np.asarray(u_small), np.asarray(u_big), **CLOSE)
    _assert_same_state(capacity.pad_state(small, spec16, p16), big, **CLOSE)


def test_an_overflowed_bucket_is_left_and_the_next_one_equals_a_direct_run():
    run = _runner(dict(g_mode="global"))
    results = {}

    def run_at(c):
        (st, u), _, _ = run(c)
        results[c] = st
        return (st, u), capacity.overflowed(st)

    (st, u), used, left = capacity.run_bucketed(run_at, (2, 4, 8, 16))
    assert int(results[2].n_overflow) > 0 and left[0] == 2
    assert used == left[-1] * 2 and used <= 8 and int(st.n_overflow) == 0
    (again, u_again), _, _ = run(used)  # started at the bucket it ended in
    np.testing.assert_array_equal(np.asarray(u), np.asarray(u_again))
    _assert_same_state(st, again)
    (direct, u_direct), spec16, p16 = run(16)
    np.testing.assert_allclose(np.asarray(u), np.asarray(u_direct), **CLOSE)
    _assert_same_state(capacity.pad_state(st, spec16, p16), direct, **CLOSE)


def test_the_last_bucket_keeps_its_own_overflow():
    run = _runner(dict(g_mode="local"))
    calls = []

    def run_at(c):
        calls.append(c)
        (st, _), _, _ = run(c)
        return st, capacity.overflowed(st)

    st, used, left = capacity.run_bucketed(run_at, (1, 2))
    assert calls == [1, 2] and used == 2 and left == [1]
    assert int(st.n_overflow) > 0  # the configured capacity's overflow, counted


def test_pad_state_vmaps_over_a_batch():
    run = _runner(dict(g_mode="global"), steps=400)
    (st, _), _, _ = run(8)
    (big, _), spec16, p16 = run(16)
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), st)
    padded = jax.vmap(capacity.pad_state, in_axes=(0, None, None))(batch, spec16, p16)
    _assert_same_state(jax.tree_util.tree_map(lambda x: x[1], padded), big, **CLOSE)


def test_ladder():
    assert capacity.ladder(16) == (8, 16)
    assert capacity.ladder(32) == (8, 16, 32)
    assert capacity.ladder(12) == (8, 12)
    assert capacity.ladder(5) == (5,)
    assert capacity.ladder(64, smallest=4) == (4, 8, 16, 32, 64)
    with pytest.raises(InputError, match="capacity"):
        capacity.ladder(0)
