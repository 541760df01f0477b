"""pytest plugin for tests/mutate.py: the lines of the mutated modules each test runs,
and its time.

    MUTATE_TRACE_ROOT=/abs/tree MUTATE_TRACE_FILES=gcjax/_adapt.py:gcjax/_rules.py \
        MUTATE_TRACE_OUT=out python -m pytest -p mutate_trace [-n 2] tests/...

writes out.<worker>.json (one per xdist worker): {test id: {"seconds": s, "lines":
{module: [line, ...]}}}. JAX runs a jitted function's Python only when it traces it, so
a test that reuses an earlier test's trace is not credited with its lines (clearing the
caches would fail the trace-count tests). The record only orders the tests a mutant
runs (those that reach its line first); a mutant still faces every test before it
survives.
"""

import json
import os
import sys
import time

import pytest

_ROOT = os.environ.get("MUTATE_TRACE_ROOT", "")
_FILES = {
    os.path.join(_ROOT, m): m
    for m in os.environ.get("MUTATE_TRACE_FILES", "").split(os.pathsep)
    if m
}
_OUT = os.environ.get("MUTATE_TRACE_OUT", "")
_record: dict[str, dict] = {}
_lines: dict[str, set[int]] = {}


def _tracer(module):
    seen = _lines.setdefault(module, set())

    def local(frame, event, arg):
        if event == "line":
            seen.add(frame.f_lineno)
        return local

    return local


def _global(frame, event, arg):
    module = _FILES.get(frame.f_code.co_filename)
    if module is None:
        return None
    _lines.setdefault(module, set()).add(frame.f_lineno)
    return _tracer(module)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _lines.clear()
    t0 = time.perf_counter()
    sys.settrace(_global)
    try:
        yield
    finally:
        sys.settrace(None)
        _record[item.nodeid] = {
            "seconds": time.perf_counter() - t0,
            "lines": {m: sorted(v) for m, v in _lines.items()},
        }


def pytest_sessionfinish(session, exitstatus):
    if _OUT and _record:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(f"{_OUT}.{worker}.json", "w") as f:
            json.dump(_record, f)
