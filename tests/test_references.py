"""References: the spec's values, analytic ṙ, mixed-kind vmap, validation."""

import csv
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gcjax import references as R
from plants_jax import altitude_references as ALT
from plants_jax import hexacopter

REF = jax.jit(R.reference)  # one compile per input shape, reused by every test
HEXA = hexacopter.REFERENCES  # the hexacopter's own presets, beside the plant
PRESETS = {**ALT.REFERENCES, **HEXA}  # with the altitude set of the fwmav and vertical mass


def r_at(name, t, **kw):
    r, rdot = REF(jnp.asarray(t, float), R.make_reference(name, PRESETS, **kw))
    return float(r), float(rdot)


@pytest.mark.parametrize(
    "name, t, expected",
    [
        ("const10", 0.0, 10.0),
        ("const10", 73.0, 10.0),
        ("step_0_10", 19.99, 0.0),
        ("step_0_10", 20.0, 10.0),
        ("step_0_10", 50.0, 10.0),
        ("step_5_10", 0.0, 5.0),
        ("step_5_10", 10.0, 5.0),
        ("step_5_10", 30.0, 10.0),
        ("step_m5_5", 0.0, -5.0),
        ("step_m5_5", 19.9, -5.0),
        ("step_m5_5", 25.0, 5.0),
        ("sq01_a4", 2.0, 4.0),
        ("sq01_a4", 7.0, 0.0),
        ("sq01_a4", 12.0, 4.0),
        ("sq01_a4", 5.0, 0.0),
        ("sq01_a1", 4.9, 1.0),
        ("sq01_a10", 96.0, 0.0),
        ("sq01_a10", 91.0, 10.0),
        ("sq1_a1", 0.25, 1.0),
        ("sq1_a1", 0.75, 0.0),
        ("sq1_a4", 10.2, 4.0),
        ("sq1_a4", 10.7, 0.0),
        ("saw1", 0.25, 0.25),
        ("saw1", 3.75, 0.75),
        ("sine1", 0.25, 1.0),
        ("sine1", 0.75, -1.0),
        ("sine1", 10.0, 0.0),
        ("custom", 0.0, 0.0),
        ("custom", 1.25, 1.0),
        ("custom", 10.0, 2.0),
        ("custom", 25.0, 1.5),
        ("custom", 55.0, 1.25),
        ("custom", 100.0, 0.0),
        ("custom", 150.0, 0.0),
        ("hexa_roll_step5", 1.0, 0.0),
        ("hexa_roll_step5", 3.0, 5.0),
        ("hexa_pitch_sq02_pm5", 1.0, 5.0),
        ("hexa_pitch_sq02_pm5", 3.0, -5.0),
        ("hexa_alt_step_1_2", 5.0, 1.0),
        ("hexa_alt_step_1_2", 25.0, 2.0),
    ],
)
def test_values(name, t, expected):
    assert r_at(name, t)[0] == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize(
    "name, t, expected",
    [
        ("step_5_10", 10.0, 0.0),
        ("step_5_10", 20.0, 0.0),
        ("sq01_a4", 5.0, 0.0),
        ("saw1", 0.3, 1.0),
        ("sine1", 0.0, 2 * math.pi),
        ("sine1", 0.25, 0.0),
        ("custom", 1.0, 0.8),
        ("custom", 25.0, -0.1),
        ("custom", 40.0, 0.0),
        ("custom", 70.0, -0.06),
        ("custom", 120.0, 0.0),
    ],
)
def test_rdot_values(name, t, expected):
    assert r_at(name, t)[1] == pytest.approx(expected, abs=1e-9)


def test_missing_shared_data_skips_locally_and_fails_in_ci(tmp_path):
    from shared_data import shared_file

    (tmp_path / "paper").mkdir()
    (tmp_path / "paper" / "t.csv").write_text("x\n")
    assert shared_file("paper/t.csv", root=tmp_path, environ={"CI": "true"}).exists()
    with pytest.raises(pytest.skip.Exception, match="missing"):
        shared_file("paper/absent.csv", root=tmp_path, environ={})
    for ci in ("", "0", "false"):
        with pytest.raises(pytest.skip.Exception):
            shared_file("paper/absent.csv", root=tmp_path, environ={"CI": ci})
    with pytest.raises(pytest.fail.Exception, match="CI must run"):
        shared_file("paper/absent.csv", root=tmp_path, environ={"CI": "true"})


def test_ids():
    assert ALT.BIFW_REFERENCES == (
        "const10",
        "step_5_10",
        "step_0_10",
        "step_m5_5",
        "sq01_a1",
        "sq01_a4",
        "sq01_a10",
        "sq1_a1",
        "sq1_a4",
        "custom",
        "saw1",
        "sine1",
    )


def test_ids_match_paper_table(paper_csv):
    with open(paper_csv) as f:
        ids = list(dict.fromkeys(row["reference"] for row in csv.DictReader(f)))
    assert set(ids) == set(ALT.BIFW_REFERENCES) and len(ALT.BIFW_REFERENCES) == 12
    assert set(hexacopter.REFERENCE_SETS) == {"altitude", "roll", "pitch"}
    assert all(k in HEXA for ids in hexacopter.REFERENCE_SETS.values() for k in ids)


def test_excursion_matches_paper_max_amplitude(paper_csv):
    """The table's 'maximum amplitude' is the Δ level the metrics use for non-step kinds."""
    with open(paper_csv) as f:
        amp = {row["reference"]: float(row["max_amplitude_m"]) for row in csv.DictReader(f)}
    for name in ALT.BIFW_REFERENCES:
        p = R.make_reference(name, PRESETS)
        if int(p.kind) != R.KIND_STEP:
            assert float(R.excursion_level(p)) == amp[name], name


@pytest.fixture(scope="module")
def batch():
    names = ALT.BIFW_REFERENCES + hexacopter.REFERENCE_SETS["roll"]
    return names, R.stack_references(names, PRESETS)


def test_vmap_mixed_kinds_equals_single(batch):
    names, stacked = batch
    t = jnp.linspace(0.0, 100.0, 997)
    rb, db = jax.jit(jax.vmap(R.reference, in_axes=(None, 0)))(t, stacked)
    for i, name in enumerate(names):
        r1, d1 = REF(t, R.make_reference(name, PRESETS))
        # jit may fuse a sum of sines' terms in another order: equal to a few ulps
        np.testing.assert_allclose(rb[i], r1, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(db[i], d1, rtol=1e-13, atol=1e-13)
    # scalar t under vmap (the loop's use) agrees with the [T] evaluation
    per_run = jax.vmap(jax.vmap(R.reference, in_axes=(0, None)), in_axes=(None, 0))
    rs, _ = jax.jit(per_run)(t, stacked)
    np.testing.assert_allclose(rs, rb, atol=1e-12)


def test_rdot_is_derivative_of_r(batch):
    """Away from jumps and knots, the analytic ṙ equals autodiff of r."""
    names, stacked = batch
    t = jnp.asarray(np.random.default_rng(0).uniform(0.0, 100.0, 200))
    grad = jax.jit(
        jax.vmap(
            jax.vmap(jax.grad(lambda tt, p: R.reference(tt, p)[0]), in_axes=(0, None)),
            in_axes=(None, 0),
        )
    )(t, stacked)
    _, rdot = jax.jit(jax.vmap(R.reference, in_axes=(None, 0)))(t, stacked)
    np.testing.assert_allclose(rdot, grad, atol=1e-9)


def test_rdot_matches_finite_difference_on_smooth_kinds():
    t = jnp.linspace(0.013, 99.7, 301)
    h = 1e-6
    for name in ("saw1", "sine1", "custom", "hexa_alt_sine01_a1"):
        p = R.make_reference(name, PRESETS)
        rp, _ = REF(t + h, p)
        rm, _ = REF(t - h, p)
        _, d = REF(t, p)
        fd = (rp - rm) / (2 * h)
        smooth = np.abs(np.asarray(fd - d)) < 1.0  # exclude the saw's drops
        assert smooth.mean() > 0.9
        np.testing.assert_allclose(np.asarray(fd)[smooth], np.asarray(d)[smooth], atol=1e-5)


def test_square_duty_and_phase():
    p = R.make_reference("square", amp=2.0, freq=0.5, duty=0.25, t0=1.0, offset=1.0)
    t = jnp.asarray([0.9, 1.0, 1.49, 1.51, 2.9, 3.0])
    r, _ = REF(t, p)
    np.testing.assert_allclose(r, [1.0, 3.0, 3.0, 1.0, 1.0, 3.0])


def test_dtype_follows_inputs():
    p = jax.tree_util.tree_map(
        lambda x: x.astype(jnp.float32) if x.dtype == jnp.float64 else x,
        R.make_reference("custom", PRESETS),
    )
    r, rdot = REF(jnp.float32(3.0), p)
    assert r.dtype == jnp.float32 and rdot.dtype == jnp.float32
    r64, _ = REF(3.0, R.make_reference("sine1", PRESETS))
    assert r64.dtype == jnp.float64


def test_scale_reference_to_radians():
    p = R.scale_reference(R.make_reference("hexa_roll_sq02_pm5", HEXA), R.DEG)
    assert float(REF(1.0, p)[0]) == pytest.approx(5 * math.pi / 180)
    assert float(REF(3.0, p)[0]) == pytest.approx(-5 * math.pi / 180)


def test_short_knots_are_padded():
    p = R.make_reference("pwl", knots_t=[0.0, 10.0], knots_r=[0.0, 5.0])
    assert p.knots_t.shape == (R.N_KNOTS,)
    assert float(REF(5.0, p)[0]) == pytest.approx(2.5)
    assert float(REF(50.0, p)[0]) == pytest.approx(5.0)
    assert float(REF(50.0, p)[1]) == 0.0


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: R.make_reference("nope"), "name"),
        (lambda: R.make_reference("sine1", PRESETS, freq=0.0), "freq"),
        (lambda: R.make_reference("sq1_a1", PRESETS, duty=1.0), "duty"),
        (lambda: R.make_reference("sine1", PRESETS, amp=float("nan")), "amp"),
        (lambda: R.make_reference("sine1", PRESETS, amp=[1.0, 2.0]), "amp"),
        (lambda: R.make_reference("sine1", PRESETS, ampl=1.0), "RefParams.ampl"),
        (lambda: R.make_reference("sine1", PRESETS, kind="cosine"), "kind"),
        (lambda: R.make_reference("pwl", knots_t=[0.0, 2.0, 1.0], knots_r=[0, 1, 2]), "knots_t"),
        (lambda: R.make_reference("pwl", knots_t=[0.0, 1.0], knots_r=[0, 1, 2]), "knots_r"),
        (lambda: R.make_reference("pwl", knots_t=list(range(9)), knots_r=[0] * 9), "knots_t"),
        (lambda: R.stack_references([]), "params"),
    ],
)
def test_bad_input_one_line(call, field):
    with pytest.raises(ValueError) as err:
        call()
    msg = str(err.value)
    assert msg.startswith(field) and "\n" not in msg


def test_a_plants_presets_live_beside_it():
    """gcjax.references holds only the kinds: a preset id (the hexacopter's, the altitude
    set's) without its table is one line naming it. The experiments resolve every id
    through the plant registry; an id two plants share (the altitude set of the flapping
    MAV and the vertical mass) means one reference, and two meanings are refused."""
    from gcjax.validate import InputError
    from sweeps import plant_kinds

    for rid in ("hexa_alt_step2", "const10"):
        with pytest.raises(InputError, match=f"name = '{rid}': must be a kind"):
            R.make_reference(rid)
    assert set(plant_kinds.REFERENCES) == set(PRESETS)
    assert (
        plant_kinds.get("fwmav").references
        == plant_kinds.get("vertical_mass").references
        == ALT.REFERENCES
    )
    for rid in PRESETS:
        a, b = plant_kinds.reference(rid), R.make_reference(rid, PRESETS)
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
    a, b = plant_kinds.reference("sine", amp=2.0), R.make_reference("sine", amp=2.0)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    clash = plant_kinds.REGISTRY["vertical_mass"]._replace(
        references={"const10": dict(kind="step", offset=5.0)}
    )
    with pytest.raises(ValueError, match="'const10': two plants"):
        plant_kinds._merged([plant_kinds.REGISTRY["fwmav"], clash])
