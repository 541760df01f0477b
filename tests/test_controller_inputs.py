"""Bad input to GSpec, make_params and g_controller: one-line ValueErrors that name the field."""

import jax.numpy as jnp
import numpy as np
import pytest

import gcjax

SPEC = gcjax.GSpec(4)


def check_message(exc, field):
    msg = str(exc.value)
    assert "\n" not in msg, msg
    assert msg.startswith(f"{field} = "), msg
    assert ": must be " in msg, msg


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(capacity=0), "capacity"),
        (dict(capacity=-3), "capacity"),
        (dict(capacity=2.5), "capacity"),
        (dict(capacity=True), "capacity"),
        (dict(capacity=4, features=()), "features"),
        (dict(capacity=4, features=("e", "x")), "features"),
        (dict(capacity=4, features=("e", "e")), "features"),
        (dict(capacity=4, features="e"), "features"),
        (dict(capacity=4, g_mode="blocks"), "g_mode"),
        (dict(capacity=4, width_init="wide"), "width_init"),
        (dict(capacity=4, prune=1), "prune"),
        (dict(capacity=4, merge="yes"), "merge"),
    ],
)
def test_bad_spec_raises_one_line_naming_the_field(kwargs, field):
    with pytest.raises(ValueError) as exc:
        gcjax.GSpec(**kwargs)
    check_message(exc, field)


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(dt=0.0), "dt"),
        (dict(dt=-1e-3), "dt"),
        (dict(rho_a=0.0), "rho_a"),
        (dict(rho_a=1.1), "rho_a"),
        (dict(rho_b=0.0), "rho_b"),
        (dict(rho_b=1.0), "rho_b"),
        (dict(g=1.5), "g"),
        (dict(g=-0.1), "g"),
        (dict(k_win=1.0), "k_win"),
        (dict(eps=0.0), "eps"),
        (dict(eps=1.0), "eps"),
        (dict(g0=0.0), "g0"),
        (dict(k_fs=-2.0), "k_fs"),
        (dict(u_arc_max=0.0), "u_arc_max"),
        (dict(z_scale=(1.0, 0.0)), "z_scale"),
        (dict(z_scale=(1.0, 2.0, 3.0)), "z_scale"),
        (dict(volume_power=0.0), "volume_power"),
        (dict(prune_min_count=-1.0), "prune_min_count"),
        (dict(sigma_min=0.0), "sigma_min"),
        (dict(k_e=-1e-3), "k_e"),
        (dict(merge_threshold=0.0), "merge_threshold"),
        (dict(merge_threshold=1.2), "merge_threshold"),
        (dict(gamma=(1.0, -0.1, 0.0)), "gamma"),
        (dict(nu=(0.0, 0.0, -1.0)), "nu"),
        (dict(alpha_init=(1e-2, 1e-3)), "alpha_init"),
        (dict(gamma=(1.0, 0.1)), "gamma"),
        (dict(nu=np.zeros(4)), "nu"),
        (dict(alpha_min=(1e-3, 0.0)), "alpha_min"),
        (dict(alpha_max=np.ones((3, 1))), "alpha_max"),
        (dict(alpha_min=(0.0, 0.0, 0.0)), "alpha_min"),
        (dict(alpha_init=(1e-4, 1e-3, 0.0)), "alpha_init"),  # below alpha_min
        (dict(alpha_init=(20.0, 1e-3, 0.0)), "alpha_init"),  # above alpha_max
        (dict(alpha_min=(1e-3, 2.0, 0.0)), "alpha_max"),  # alpha_min > alpha_max
        (dict(rho_a=float("nan")), "rho_a"),
        (dict(g0=float("inf")), "g0"),
        (dict(z_scale=(1.0, float("nan"))), "z_scale"),
        (dict(k_e="small"), "k_e"),
        (dict(dt=(1e-3, 1e-3)), "dt"),
        (dict(learning_rate=0.1), "GParams.learning_rate"),
    ],
)
def test_bad_params_raise_one_line_naming_the_field(overrides, field):
    with pytest.raises(ValueError) as exc:
        gcjax.make_params(SPEC, **overrides)
    check_message(exc, field)


def test_unknown_param_lists_the_allowed_names():
    with pytest.raises(ValueError, match="rho_a"):
        gcjax.make_params(SPEC, rhoa=0.9)


def test_bad_spec_argument():
    with pytest.raises(ValueError) as exc:
        gcjax.g_controller({"capacity": 4})
    check_message(exc, "spec")
    with pytest.raises(ValueError) as exc:
        gcjax.make_params("GSpec(4)")
    check_message(exc, "spec")


def test_defaults_and_broadcasts():
    spec = gcjax.GSpec(3, features=["e", "edot", "int_e"])
    assert spec.features == ("e", "edot", "int_e") and spec.k == 3 and spec.n == 4
    assert hash(spec) == hash(gcjax.GSpec(3, features=("e", "edot", "int_e")))
    p = gcjax.make_params(spec, z_scale=2.0, nu=0.0)
    dtype = jnp.asarray(0.0).dtype
    for name, leaf in zip(p._fields, p):
        assert isinstance(leaf, jnp.ndarray) and leaf.dtype == dtype, name
    assert p.z_scale.shape == (3,) and np.all(np.asarray(p.z_scale) == 2.0)
    assert p.alpha_init.shape == p.gamma.shape == p.nu.shape == (3,)
    assert p.prune_min_count.shape == ()
    assert set(p._fields) == set(gcjax.G_DEFAULTS)
