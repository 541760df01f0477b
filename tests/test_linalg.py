"""The unrolled small-matrix algebra of gcjax/_linalg.py against NumPy, on batches of
several leading axes and sizes up to the largest feature count."""

import jax.numpy as jnp
import numpy as np
import pytest

from gcjax._linalg import (
    chol_ok,
    cholesky,
    logdet_chol,
    masked_logsumexp,
    spd_inverse_diag_from_chol,
    spd_inverse_from_chol,
    sym,
    tril_inverse,
)


def _spd(shape, k, seed=0):
    rng = np.random.default_rng(seed)
    m = rng.normal(size=shape + (k, k))
    return m @ np.swapaxes(m, -1, -2) + k * np.eye(k)


@pytest.mark.parametrize("k", [1, 2, 4, 5])
def test_cholesky_and_inverses_on_a_two_axis_batch(k):
    a = _spd((2, 3), k)  # leading axes 2 x 3, and 3 != k
    L = np.asarray(cholesky(jnp.asarray(a)))
    np.testing.assert_allclose(L, np.linalg.cholesky(a), rtol=1e-12, atol=1e-12)
    assert np.all(np.triu(L, 1) == 0.0)  # nothing above the diagonal
    X = np.asarray(tril_inverse(jnp.asarray(L)))
    np.testing.assert_allclose(L @ X, np.broadcast_to(np.eye(k), L.shape), atol=1e-12)
    inv = np.linalg.inv(a)
    np.testing.assert_allclose(spd_inverse_from_chol(jnp.asarray(L)), inv, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(
        spd_inverse_diag_from_chol(jnp.asarray(L)), np.diagonal(inv, axis1=-2, axis2=-1), rtol=1e-10
    )
    np.testing.assert_allclose(logdet_chol(jnp.asarray(L)), np.linalg.slogdet(a)[1], rtol=1e-12)
    assert bool(jnp.all(chol_ok(jnp.asarray(L))))


def test_sym_on_a_batch():
    a = np.random.default_rng(1).normal(size=(3, 4, 4))
    np.testing.assert_array_equal(sym(jnp.asarray(a)), 0.5 * (a + np.swapaxes(a, -1, -2)))


def test_chol_ok_rejects_each_kind_of_bad_factor():
    good = np.linalg.cholesky(_spd((), 3))
    bad = []
    for i, j, v in (
        (1, 1, 0.0),  # zero pivot: A singular
        (2, 2, -0.5),  # negative pivot
        (2, 0, np.nan),  # a non-finite entry below a positive diagonal
        (1, 0, np.inf),
    ):
        L = good.copy()
        L[i, j] = v
        bad.append(L)
    got = np.asarray(chol_ok(jnp.asarray(np.stack([good] + bad))))
    np.testing.assert_array_equal(got, [True, False, False, False, False])
    # a non-positive-definite matrix gives a factor that chol_ok refuses
    not_pd = np.array([[1.0, 2.0], [2.0, 1.0]])
    assert not bool(chol_ok(cholesky(jnp.asarray(not_pd))))


def test_masked_logsumexp_is_stable_masked_and_empty():
    a = jnp.asarray([[1000.0, 1000.0, jnp.nan], [-1000.0, 3.0, jnp.inf], [1.0, 2.0, 3.0]])
    mask = jnp.asarray([[True, True, False], [True, False, False], [False, False, False]])
    got = np.asarray(masked_logsumexp(a, mask))
    np.testing.assert_allclose(got[:2], [1000.0 + np.log(2.0), -1000.0], rtol=1e-15)
    assert got[2] == -np.inf  # empty mask
