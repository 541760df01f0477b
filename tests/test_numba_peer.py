"""The Numba peer (sweeps/numba_peer.py) agrees step by step with the NumPy reference."""

import numpy as np
import pytest

pytest.importorskip("numba")

from gcjax.numpy_reference import RefController  # noqa: E402
from scripted_inputs import T, scenarios  # noqa: E402
from sweeps.numba_peer import NumbaController  # noqa: E402

SCENARIOS = {s.name: s for s in scenarios()}
DISCRETE = ("case", "n_rules", "grew", "pruned", "merged")


def _variants():
    """(scenario, mode, extra options) of every scripted scenario in both G modes, plus the
    learning options (G leak, gradient α law, consequent inputs) on two of them."""
    out = [(name, mode, {}) for name in SCENARIOS for mode in ("global", "local")]
    opts = dict(
        g_law="leak", alpha_law="gradient", consequent_inputs=("e", "edot", "rdot", "rddot")
    )
    extra = dict(g_leak=2.0, x_scale=(1.0, 0.5, 2.0, 4.0))
    out += [("levels", "global", {**opts, **extra}), ("merge", "local", {**opts, **extra})]
    return out


def _run_both(name, mode, extra):
    scn = SCENARIOS[name]
    spec = {**scn.spec, "g_mode": mode}
    opt = {k: v for k, v in extra.items() if k in ("g_law", "alpha_law", "consequent_inputs")}
    par = {**scn.params, **{k: v for k, v in extra.items() if k not in opt}}
    ref = RefController(**spec, **opt, **par)
    nb = NumbaController(**spec, **opt, **par)
    inp = scn.inputs
    t = np.arange(T) * 1e-3
    rdot, rddot = np.cos(3 * t), -3 * np.sin(3 * t)
    rows = []
    for i in range(T):
        args = (
            inp["e"][i],
            inp["edot"][i],
            inp["y"][i],
            inp["r"][i],
            inp["saturated"][i],
            rdot[i],
            rddot[i],
        )
        rows.append((ref.step(*args), nb.step(*args)))
    return ref, nb, rows


@pytest.mark.parametrize(
    "name,mode,extra",
    _variants(),
    ids=[f"{n}-{m}{'-options' if e else ''}" for n, m, e in _variants()],
)
def test_numba_peer_agrees_step_by_step(name, mode, extra):
    ref, nb, rows = _run_both(name, mode, extra)
    u_ref = np.array([r[0][0] for r in rows])
    u_nb = np.array([r[1][0] for r in rows])
    np.testing.assert_allclose(u_nb, u_ref, rtol=1e-12, atol=1e-12)
    for key in DISCRETE:
        a = np.array([r[0][1][key] for r in rows])
        b = np.array([r[1][1][key] for r in rows])
        assert np.array_equal(a, b), (key, np.flatnonzero(a != b)[:5])
    assert nb.counters() == ref.counters()
    assert nb.diagnostics()["n_prune_kept"] == ref.n_prune_kept
    assert nb.diagnostics()["n_merge_into_partner"] == ref.n_merge_into_partner
    C, P, N, W = nb.rules()
    np.testing.assert_allclose(C, [r.center for r in ref.rules], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P, [r.prec for r in ref.rules], rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(N, [r.count for r in ref.rules])
    np.testing.assert_allclose(W, [r.omega for r in ref.rules], rtol=1e-10, atol=1e-12)
    G_ref = ref.G if mode == "global" else np.array([r.G for r in ref.rules])
    G_nb = nb.global_G() if mode == "global" else nb.local_G()
    np.testing.assert_allclose(G_nb, G_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(nb.alpha(), ref.alpha, rtol=1e-12, atol=1e-15)
    assert nb.int_e() == pytest.approx(ref.int_e, rel=1e-12, abs=1e-15)


def test_scripted_runs_grow_prune_and_merge():
    """The agreement above is not vacuous: the scenarios grow, overflow, prune and merge."""
    seen = {}
    for name in ("overflow", "prune", "merge"):
        _, nb, _ = _run_both(name, "global", {})
        for key, v in nb.counters().items():
            seen[key] = seen.get(key, 0) + v
    assert all(seen[k] > 0 for k in ("n_grown", "n_overflow", "n_pruned", "n_merged")), seen


def test_a_non_finite_sample_is_held_as_in_the_reference():
    ref, nb = RefController(8), NumbaController(8)
    for e in (0.3, 0.2, np.nan, 0.1, np.inf, -0.2):
        (u_r, i_r), (u_n, i_n) = ref.step(e, 0.1), nb.step(e, 0.1)
        assert u_n == pytest.approx(u_r, rel=1e-12, abs=1e-15) and i_n["case"] == i_r["case"]
    assert nb.diagnostics()["n_bad_obs"] == ref.n_bad_obs == 2


def test_batch_with_prange_equals_one_trajectory_at_a_time():
    """Each trajectory of a prange batch is exactly the same trajectory run alone."""
    import numba

    scn = SCENARIOS["merge"]
    inp = scn.inputs
    scale = np.array([1.0, 0.7, 1.3, 0.9])
    batch = NumbaController(**scn.spec, batch=4, **scn.params)
    numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
    acc = batch.run(inp["e"], inp["edot"], inp["saturated"], scale, parallel=True)
    for b, s in enumerate(scale):
        one = NumbaController(**scn.spec, **scn.params)
        us = [
            one.step(inp["e"][t] * s, inp["edot"][t] * s, 0.0, 0.0, inp["saturated"][t])[0]
            for t in range(T)
        ]
        assert acc[b] == sum(us)  # the kernel sums u in step order too
        assert one.counters() == batch.counters(b)
        np.testing.assert_array_equal(one.rules()[0], batch.rules(b)[0])


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="unknown"):
        NumbaController(8, no_such_param=1.0)
    with pytest.raises(ValueError, match="g_law"):
        NumbaController(8, g_law="nope")
