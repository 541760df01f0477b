"""Host-side checks of user input: one-line ValueErrors that name field, value and what is allowed.

Run before anything is traced. Shared by `gcjax` and `plants_jax`; it imports only the
standard library and NumPy, so `gcjax` needs nothing of `plants_jax`.
"""

import functools
import inspect
import math
from collections.abc import Collection, Mapping, Sequence
from typing import Any, Callable, NoReturn, TypeVar

import numpy as np

_F = TypeVar("_F", bound=Callable[..., Any])


def _fmt(value):
    arr = np.asarray(value)
    if arr.ndim == 0:
        return repr(arr.item())
    return np.array2string(arr, separator=", ", max_line_width=10_000).replace("\n", "")


class InputError(ValueError):
    """Bad user input; the message is one line naming the field, the value and what is allowed."""


def fail(field: str, value: Any, allowed: str) -> NoReturn:
    """Raise the project's one-line error."""
    raise InputError(f"{field} = {_fmt(value)}: must be {allowed}")


def _as_float_array(field, value):
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        fail(field, value, "a number")
    return arr


def finite(field: str, value: Any) -> np.ndarray:
    """Every entry finite; returns the value as a float ndarray."""
    arr = _as_float_array(field, value)
    if not np.all(np.isfinite(arr)):
        fail(field, value, "finite")
    return arr


def in_range(
    field: str,
    value: Any,
    lo: float = -math.inf,
    hi: float = math.inf,
    lo_open: bool = False,
    hi_open: bool = False,
) -> np.ndarray:
    """Every entry within [lo, hi] (or open at either end); returns the float ndarray."""
    arr = finite(field, value)
    bad_lo = (arr <= lo) if lo_open else (arr < lo)
    bad_hi = (arr >= hi) if hi_open else (arr > hi)
    if np.any(bad_lo) or np.any(bad_hi):
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        fail(field, value, f"in {left}{lo:g}, {hi:g}{right}")
    return arr


def positive(field: str, value: Any) -> np.ndarray:
    return in_range(field, value, 0.0, lo_open=True)


def nonnegative(field: str, value: Any) -> np.ndarray:
    return in_range(field, value, 0.0)


def shape(field: str, value: Any, expected: Sequence[int]) -> np.ndarray:
    """Exact shape check (after finiteness)."""
    arr = finite(field, value)
    if arr.shape != tuple(expected):
        fail(field, value, f"of shape {tuple(expected)} (got shape {arr.shape})")
    return arr


def ordered(field_lo: str, lo: Any, field_hi: str, hi: Any) -> None:
    """lo < hi entrywise."""
    lo_a, hi_a = finite(field_lo, lo), finite(field_hi, hi)
    if np.any(lo_a >= hi_a):
        raise InputError(
            f"{field_lo} = {_fmt(lo)}, {field_hi} = {_fmt(hi)}: "
            f"must satisfy {field_lo} < {field_hi}"
        )


def choice(field: str, value: Any, allowed: Collection[Any]) -> Any:
    if value not in allowed:
        fail(field, value, f"one of {', '.join(map(repr, allowed))}")
    return value


def integer(field: str, value: Any, lo: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        fail(field, value, "an integer")
    if lo is not None and value < lo:
        fail(field, value, f"an integer >= {lo}")
    return int(value)


def known_fields(where: str, fields: Collection[str], overrides: Mapping[str, Any]) -> None:
    """Refuse an override that names no field of a params NamedTuple: one line naming it,
    its value and the fields (every params factory checks its overrides with this, so a
    typo in a config or a call is the same error everywhere)."""
    for name, value in overrides.items():
        if name not in fields:
            fail(
                f"{where}.{name}",
                value,
                f"a field of {where} (unknown name; the fields are {', '.join(fields)})",
            )


def checked_fields(where: str) -> Callable[[_F], _F]:
    """Decorator of a params factory with keyword arguments: an unknown keyword is
    `known_fields`' one-line input error, not Python's TypeError."""

    def wrap(fn):
        names = tuple(inspect.signature(fn).parameters)

        @functools.wraps(fn)
        def factory(*args, **overrides):
            known_fields(where, names, overrides)
            return fn(*args, **overrides)

        return factory

    return wrap
