"""Test-wide JAX settings (float64, loud rank promotion: diffrax's habit) and the harness:
the `slow` marker on subprocess, study and bench tests, the shared/ paper data fixture.

`python -m pytest -q -n 2 -m "not slow"` is the quick loop; the full suite is CI's.
"""

import inspect
import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# XLA's quick CPU codegen (LLVM at -O0, the elemental IR emitters): the suite is
# compile-bound, and this codegen compiles about 2.5x faster. Results move in the last
# bits; the one guarantee that depends on the codegen is checked under the default one
# in a child process (test_scenarios.py). The project's own flags (gcjax.xla_flags, which
# `python -m sweeps` applies) are in it, so the suite's processes and the command-line
# children it starts compile alike. XLA_FLAGS= (empty) runs all at XLA's default.
QUICK_CODEGEN = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
os.environ.setdefault("XLA_FLAGS", QUICK_CODEGEN)
if os.environ["XLA_FLAGS"]:
    from gcjax import xla_flags  # noqa: E402

    xla_flags.apply()
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    # one XLA cache for this run, shared by the xdist workers and the subprocesses they
    # start (they inherit the environment): a program compiled twice is compiled once
    import atexit
    import shutil
    import tempfile

    _cache = tempfile.mkdtemp(prefix="gcjax-test-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

sys.path.insert(0, os.path.dirname(__file__))
from shared_data import shared_file  # noqa: E402

#: modules whose every test runs a study, the bench, an installed wheel or a subprocess
SLOW_MODULES = {
    "test_studies.py",
    "test_bench.py",
    "test_execution.py",
    "test_installed.py",
    "test_time_chunks.py",
}
#: a test (or a fixture it uses, defined in its module) that calls one of these is slow
SLOW_CALLS = ("subprocess.", "cli.main(", "_cli(", "paper.run_study(", "bench.main(")


def _sources(item):
    """Source of the test function and of the fixtures it requests (where readable)."""
    funcs = [getattr(item, "function", None)]
    info = getattr(item, "_fixtureinfo", None)
    module = getattr(getattr(item, "module", None), "__name__", None)
    for defs in info.name2fixturedefs.values() if info else ():
        funcs.extend(d.func for d in defs if getattr(d.func, "__module__", None) == module)
    for fn in funcs:
        try:
            yield inspect.getsource(fn)
        except (OSError, TypeError):
            continue


def is_slow(item):
    if item.path.name in SLOW_MODULES:
        return True
    return any(call in src for src in _sources(item) for call in SLOW_CALLS)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("slow") is None and is_slow(item):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def paper_csv():
    """shared/paper/bifw_table.csv: skipped where absent, a failure where CI is set."""
    return shared_file("paper/bifw_table.csv")
