"""The Numba peer's array layout: the one home of its index constants.

Imported by `sweeps.numba_peer` (which packs and reads the arrays) and by the kernel
modules (`numba_linalg`, `numba_step`, which freeze these module-level
ints into the compiled code). Needs NumPy only, never numba.
"""

from gcjax import numpy_reference as _ref

FEATURES = _ref.FEATURES

# ---------------------------------------------------------------- parameter vector p
_SCALARS = (
    "rho_a",
    "rho_b",
    "g",
    "k_fs",
    "volume_power",
    "prune_min_count",
    "k_win",
    "eps",
    "sigma_min",
    "k_e",
    "merge_threshold",
    "g0",
    "u_arc_max",
    "dt",
    "g_leak",
)
_VECTORS = (
    ("alpha_init", 3),
    ("gamma", 3),
    ("nu", 3),
    ("alpha_min", 3),
    ("alpha_max", 3),
    ("z_scale", len(FEATURES)),
    ("x_scale", len(_ref.CONSEQUENT_INPUTS)),
)
_IX = {name: i for i, name in enumerate(_SCALARS)}
_off = len(_SCALARS)
for _name, _size in _VECTORS:
    _IX[_name] = _off
    _off += _size
N_P = _off
PORTED = frozenset(_SCALARS) | {name for name, _ in _VECTORS}

# the kernels read p[NAME] (numba cannot read the dict _IX)
RHO_A, RHO_B, G_DS, K_FS = _IX["rho_a"], _IX["rho_b"], _IX["g"], _IX["k_fs"]
VOL_P, PRUNE_MIN, K_WIN, EPS = _IX["volume_power"], _IX["prune_min_count"], _IX["k_win"], _IX["eps"]
SIGMA_MIN, K_E, MERGE_T, G0 = _IX["sigma_min"], _IX["k_e"], _IX["merge_threshold"], _IX["g0"]
U_MAX, DT, G_LEAK = _IX["u_arc_max"], _IX["dt"], _IX["g_leak"]
ALPHA_INIT, GAMMA, NU = _IX["alpha_init"], _IX["gamma"], _IX["nu"]
ALPHA_MIN, ALPHA_MAX, Z_SCALE = _IX["alpha_min"], _IX["alpha_max"], _IX["z_scale"]
X_SCALE = _IX["x_scale"]

# counters K[...]: the active-rule count first, then the reference's counters
ACTIVE, GROWN, PRUNED, MERGED, OVERFLOW, REPAIRS, PRUNE_KEPT, INTO_PARTNER, BAD_OBS = range(9)
COUNTERS = ("n_grown", "n_pruned", "n_merged", "n_overflow", "n_repairs")
# scalars S[...]
INT_E, MU, M2, N_ERR, U_LAST = range(5)
# info[...] of one step
INFO = ("u_arc", "u_g", "n_rules", "case", "grew", "pruned", "merged")
