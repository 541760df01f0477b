"""The lowest RMSE any controller can reach on a reference with bounded acceleration.

A vehicle whose vertical acceleration lies in [acc_min, acc_max] (thrust limits and
gravity) cannot follow a reference that asks for more: a 1 Hz sine of 1 m needs
(2π)²·1 = 39.5 m/s², a square wave an unbounded one. `rmse_floor` solves the convex
problem min_y RMS(y - r) over every trajectory y with ÿ in [acc_min, acc_max] and a
free initial position and velocity (so it bounds any window of a run from below), by
accelerated projected gradient on the accelerations. Host-side NumPy: a report tool.
"""

import numpy as np
import numpy.typing as npt


def _positions(acc, y0, v0, dt):
    v = v0 + dt * np.concatenate([[0.0], np.cumsum(acc[:-1])])
    return y0 + dt * np.concatenate([[0.0], np.cumsum(v[:-1])])


def rmse_floor(
    r: npt.ArrayLike, dt: float, acc_min: float, acc_max: float, iters: int = 4000
) -> tuple[float, np.ndarray]:
    """(floor RMSE, the optimal y) for samples r of step dt (acc_min < 0 < acc_max)."""
    r = np.asarray(r, float)
    n = r.size
    t = dt * np.arange(n)
    basis = np.stack([np.ones(n), t], 1)  # free y0, v0: eliminated by least squares
    proj = basis @ np.linalg.pinv(basis)

    def resid(acc):
        y = _positions(acc, 0.0, 0.0, dt)
        d = y - r
        return d - proj @ d  # best y0, v0 for these accelerations

    def grad(acc):
        d = resid(acc)
        # adjoint of the double cumulative sum (reversed cumulative sums)
        g1 = dt * np.concatenate([np.cumsum(d[::-1])[::-1][1:], [0.0]])
        return dt * np.concatenate([np.cumsum(g1[::-1])[::-1][1:], [0.0]])

    step = 1.0 / ((n * dt) ** 4 / 4.0 + 1e-12)  # 1 / (a bound on the Lipschitz constant)
    acc = np.clip(np.zeros(n), acc_min, acc_max)
    z, k_prev = acc.copy(), acc.copy()
    for k in range(1, iters + 1):
        k_new = np.clip(z - step * grad(z), acc_min, acc_max)
        z = k_new + (k - 1) / (k + 2) * (k_new - k_prev)
        k_prev = k_new
    d = resid(k_prev)
    return float(np.sqrt(np.mean(d**2))), r + d


def rmse_floor_windows(
    r: npt.ArrayLike,
    dt: float,
    acc_min: float,
    acc_max: float,
    window_steps: int = 250,
    iters: int = 4000,
) -> float:
    """A lower bound on a whole run's RMSE: √(mean of the window floors²) over windows of
    `window_steps` samples, each with its own free initial state (any trajectory of the
    run is feasible in every window, so each window's floor bounds its share)."""
    r = np.asarray(r, float)
    sq = []
    for start in range(0, r.size, window_steps):
        seg = r[start : start + window_steps]
        f, _ = rmse_floor(seg, dt, acc_min, acc_max, iters)
        sq.append(f**2 * seg.size)
    return float(np.sqrt(np.sum(sq) / r.size))
