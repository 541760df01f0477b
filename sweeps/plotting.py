"""matplotlib where it is installed (the optional `plot` extra): every job asks
`available()` before drawing, which says in one line that the plots are skipped when
matplotlib is missing, so a job never ends in an ImportError nor skips them silently."""

import importlib.util
from types import ModuleType
from typing import Any, Callable

SKIPPED = "plots skipped: matplotlib is not installed (pip install 'gcjax[plot]')"


def _installed():
    return importlib.util.find_spec("matplotlib") is not None


def available(say: Callable[..., Any] = print) -> bool:
    """True when matplotlib can be imported; otherwise `say(SKIPPED)` and False."""
    if _installed():
        return True
    say(SKIPPED)
    return False


def pyplot() -> ModuleType:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
