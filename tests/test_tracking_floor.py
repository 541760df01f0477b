"""The RMSE floor under an acceleration range: zero where the range suffices, a true
lower bound (below a feasible trajectory's RMSE) where it does not."""

import numpy as np

from gcjax.tracking_floor import rmse_floor

DT = 0.02
T = DT * np.arange(100)


def test_reachable_reference_has_no_floor():
    f, y = rmse_floor(0.5 * np.sin(2 * np.pi * 0.1 * T), DT, -8.0, 6.0)
    assert f < 1e-4  # of a 0.5 m amplitude: zero up to the solver's tolerance


def test_floor_is_below_every_feasible_trajectory_and_positive():
    a = 6.0
    r = np.sin(2 * np.pi * T)  # needs 39.5 m/s²
    f, y = rmse_floor(r, DT, -a, a)
    b = a / (2 * np.pi) ** 2  # the largest feasible sine
    feasible = np.sqrt(np.mean((b * np.sin(2 * np.pi * T) - r) ** 2))
    assert 0.3 < f <= feasible + 1e-9
    acc = np.diff(y, 2) / DT**2  # the optimum respects the range
    assert acc.min() >= -a - 1e-6 and acc.max() <= a + 1e-6
    f_wide, _ = rmse_floor(r, DT, -10 * a, 10 * a)  # more authority, lower floor
    assert f_wide < 0.05 * f


def test_asymmetric_range_matters():
    r = np.where(np.sin(2 * np.pi * T) >= 0, 1.0, 0.0)
    f_sym, _ = rmse_floor(r, DT, -8.0, 8.0)
    f_weak_up, _ = rmse_floor(r, DT, -8.0, 2.0)
    assert f_weak_up > f_sym > 0.1
