"""A Numba port of the list-based NumPy reference controller (gcjax/numpy_reference.py).

The bench's peer: what a user would write instead of gcjax for a CPU batch. Written
from docs/controller.md and the reference, not from the JAX code. Fixed arrays per
trajectory, active rules packed at the front (a pruned or merged rule's slot is
closed up, like `del` in the reference's list), every loop over the active rules
only, so its cost follows the active rules, not the capacity. float64.

Covered: every option and parameter the reference has: `capacity`, `features`, `g_mode`
("global": one G over the active prefix; "local": one n x n block per rule), `prune`,
`merge`, `width_init` ("kfs", "distance"), `consequent_inputs` (with `x_scale`, `rdot`,
`rddot`), `g_law` ("paper", "leak" with `g_leak`), `alpha_law` ("paper", "gradient"), the
hold on a non-finite sample, and the parameters in `PORTED`. A reference parameter
missing from `PORTED` is accepted only at its reference default. To port a new one: add
it to `_SCALARS` (or `_VECTORS`) in sweeps/numba_layout.py with an index constant beside
the others, read `p[THAT_INDEX]` in `step` (sweeps/numba_step.py), and give the agreement
test (tests/test_numba_peer.py) a scenario using it. A new option: a flag in `self.opts`
(passed by `_call_opts`), added to the argument lists of `step`, `serial` and `parallel`
and to the `opts` tuple that `serial` and `parallel` give `run_one`.

Modules: this one (the interface; numba needed only by `kernels()`, which imports the
kernels), sweeps/numba_layout.py (the array layout's index constants, the one home),
sweeps/numba_step.py (`step`), sweeps/numba_linalg.py (k x k algebra, rule slots),
sweeps/numba_batch.py (the batch runners). numba's disk cache checks only a kernel's own
file, and `step` compiles the others into itself: `kernels()` drops every cached kernel
when any of these files changed.

`NumbaController(...).step(e, edot, y, r, saturated) -> (u, info)` mirrors
`RefController.step`; `NumbaController(..., batch=B).run(e, edot, saturated, scale,
parallel=...)` steps B trajectories (inputs scaled per trajectory) in one compiled loop,
`prange` over the batch when `parallel`.
"""

import hashlib
from pathlib import Path
from typing import Any, Callable

import numpy as np
import numpy.typing as npt

try:
    import numba
except ImportError:  # the optional extra: pip install -e ".[bench]"
    numba = None

from gcjax import numpy_reference as _ref

# the array layout: sweeps/numba_layout.py
from sweeps.numba_layout import (
    _IX,
    _SCALARS,
    _VECTORS,
    ACTIVE,
    ALPHA_INIT,
    BAD_OBS,
    COUNTERS,
    FEATURES,
    GROWN,
    INT_E,
    INTO_PARTNER,
    MERGED,
    N_P,
    OVERFLOW,
    PORTED,
    PRUNE_KEPT,
    PRUNED,
    REPAIRS,
)


def pack_params(k: int, nx: int, **params: Any) -> np.ndarray:
    """The float64 parameter vector of the kernel; reference defaults for what is not given."""
    unknown = set(params) - set(_ref.DEFAULTS)
    if unknown:
        raise ValueError(f"params {sorted(unknown)!r}: unknown, allowed {sorted(_ref.DEFAULTS)}")
    for name in set(params) - PORTED:
        if not np.all(np.asarray(params[name], float) == np.asarray(_ref.DEFAULTS[name], float)):
            raise ValueError(
                f"param {name}={params[name]!r}: not ported to the Numba peer "
                f"(only its default {_ref.DEFAULTS[name]!r})"
            )
    p = {**_ref.DEFAULTS, **params}
    out = np.zeros(N_P)
    for name in _SCALARS:
        out[_IX[name]] = float(np.asarray(p[name]))
    for name, size in _VECTORS:
        n = k if name == "z_scale" else nx if name == "x_scale" else size
        out[_IX[name] : _IX[name] + n] = np.broadcast_to(np.asarray(p[name], float), (n,))
    return out


_KERNELS = None


def kernels() -> tuple[Callable[..., float], Callable[..., None], Callable[..., None]]:
    """(step, run serial, run with prange); compiled on first use."""
    global _KERNELS
    if numba is None:
        raise ImportError("numba is not installed: pip install -e '.[bench]'")
    if _KERNELS is None:  # import here: the kernel modules import numba at top level
        _drop_stale_cache()
        from sweeps import numba_batch, numba_step

        _KERNELS = (numba_step.step, numba_batch.serial, numba_batch.parallel)
    return _KERNELS


def _drop_stale_cache():
    """Delete numba's cached kernels unless they were compiled from these very sources
    (a digest of sweeps/numba_*.py stamped beside them)."""
    here = Path(__file__).parent
    digest = hashlib.sha256(
        b"".join(f.read_bytes() for f in sorted(here.glob("numba_*.py")))
    ).hexdigest()
    cache = here / "__pycache__"
    stamp = cache / "numba_kernels.sha256"
    try:
        if stamp.read_text() == digest:
            return
    except OSError:
        pass
    try:
        for f in [*cache.glob("numba_*.nbi"), *cache.glob("numba_*.nbc")]:
            f.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:  # a read-only install: numba caches elsewhere, nobody edits it
        pass


def scratch_size(R: int, k: int, n: int) -> int:
    """Length of a trajectory's scratch vector X (its views: the top of numba_step.step)."""
    return 3 * R + 1 + 2 * R * n + 2 * k + n + 4 * k * k + 2 * k + R


class NumbaController:
    """The reference controller in fixed arrays; `batch` independent trajectories."""

    def __init__(
        self,
        capacity,
        features=("e", "edot"),
        g_mode="global",
        prune=False,
        merge=False,
        width_init="kfs",
        consequent_inputs=None,
        g_law="paper",
        alpha_law="paper",
        batch=1,
        **params,
    ):
        features, consequent_inputs, _ = _ref.check_options(
            capacity, features, g_mode, width_init, consequent_inputs, g_law, alpha_law
        )
        R, k, B = int(capacity), len(features), int(batch)
        ci = () if consequent_inputs is None else consequent_inputs
        n = 1 + (len(ci) if consequent_inputs is not None else k)
        self.capacity, self.features, self.g_mode, self.batch = R, features, g_mode, B
        self.p = pack_params(k, n - 1, **params)
        self.fidx = np.array([FEATURES.index(f) for f in features], np.int64)
        self.cidx = np.array([_ref.CONSEQUENT_INPUTS.index(c) for c in ci], np.int64)
        self.opts = (
            g_mode == "local",
            bool(prune),
            bool(merge),
            width_init == "distance",
            g_law == "leak",
            alpha_law == "gradient",
        )
        local = self.opts[0]
        self.C = np.zeros((B, R, k))
        self.P = np.zeros((B, R, k, k))
        self.N = np.zeros((B, R))
        self.W = np.zeros((B, R, n))
        self.G = np.zeros((B, 1, 1) if local else (B, R * n, R * n))
        self.GL = np.zeros((B, R, n, n) if local else (B, 1, 1, 1))
        self.A = np.tile(self.p[ALPHA_INIT : ALPHA_INIT + 3], (B, 1))
        self.S = np.zeros((B, 5))
        self.K = np.zeros((B, 9), np.int64)
        self.X = np.zeros((B, scratch_size(R, k, n)))
        self._info = np.zeros(7)

    def _arrays(self):
        return (self.C, self.P, self.N, self.W, self.G, self.GL, self.A, self.S, self.K, self.X)

    def copy(self) -> "NumbaController":
        new = object.__new__(NumbaController)
        new.__dict__.update(self.__dict__)
        for name in ("C", "P", "N", "W", "G", "GL", "A", "S", "K", "X", "_info"):
            setattr(new, name, getattr(self, name).copy())
        return new

    def _call_opts(self):
        return (self.p, self.fidx, self.cidx, *self.opts)

    def step(
        self,
        e: float,
        edot: float,
        y: float = 0.0,
        r: float = 0.0,
        saturated: bool = False,
        rdot: float = 0.0,
        rddot: float = 0.0,
        b: int = 0,
    ) -> tuple[float, dict[str, float | int | bool]]:
        """One step of trajectory b; (u, info) as `RefController.step`."""
        st = kernels()[0]
        arrays = tuple(a[b] for a in self._arrays())
        u = st(
            *arrays,
            *self._call_opts(),
            float(e),
            float(edot),
            float(y),
            float(r),
            bool(saturated),
            float(rdot),
            float(rddot),
            self._info,
        )
        i = self._info
        return u, dict(
            u_arc=i[0],
            u_g=i[1],
            n_rules=int(i[2]),
            case=int(i[3]),
            grew=bool(i[4]),
            pruned=bool(i[5]),
            merged=bool(i[6]),
        )

    def run(
        self,
        e: npt.ArrayLike,
        edot: npt.ArrayLike,
        saturated: npt.ArrayLike,
        scale: npt.ArrayLike | None = None,
        parallel: bool = False,
    ) -> np.ndarray:
        """Step every trajectory over the signal in one compiled call; returns Σ_t u per
        trajectory. `parallel`: prange over the batch (numba.set_num_threads sets threads)."""
        _, serial, par = kernels()
        scale = np.ones(self.batch) if scale is None else np.asarray(scale, float)
        acc = np.zeros(self.batch)
        (par if parallel else serial)(
            *self._arrays(),
            *self._call_opts(),
            np.asarray(e, float),
            np.asarray(edot, float),
            np.asarray(saturated, np.bool_),
            scale,
            acc,
        )
        return acc

    # ------------------------------------------------------------ read-out
    def n_rules(self, b: int = 0) -> int:
        return int(self.K[b, ACTIVE])

    def counters(self, b: int = 0) -> dict[str, int]:
        return {
            name: int(self.K[b, i])
            for name, i in zip(COUNTERS, (GROWN, PRUNED, MERGED, OVERFLOW, REPAIRS))
        }

    def diagnostics(self, b: int = 0) -> dict[str, int]:
        return dict(
            n_prune_kept=int(self.K[b, PRUNE_KEPT]),
            n_bad_obs=int(self.K[b, BAD_OBS]),
            n_merge_into_partner=int(self.K[b, INTO_PARTNER]),
        )

    def rules(self, b: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(centres, precisions, counts, ω) of the active rules, in list order."""
        na = self.n_rules(b)
        return self.C[b, :na], self.P[b, :na], self.N[b, :na], self.W[b, :na]

    def global_G(self, b: int = 0) -> np.ndarray:
        na, n = self.n_rules(b), self.W.shape[2]
        return self.G[b, : na * n, : na * n]

    def local_G(self, b: int = 0) -> np.ndarray:
        return self.GL[b, : self.n_rules(b)]

    def alpha(self, b: int = 0) -> np.ndarray:
        return self.A[b]

    def int_e(self, b: int = 0) -> float:
        return float(self.S[b, INT_E])


__all__ = ["NumbaController", "PORTED", "pack_params", "kernels", "numba"]
