"""The experiment layer stays in small modules: no file in sweeps/ over 400 lines, no
function there over 60 lines (docs/architecture.md)."""
import ast
from pathlib import Path

import pytest

SWEEPS = Path(__file__).resolve().parent.parent / "sweeps"
MAX_FILE, MAX_FUNCTION = 400, 60
#: (file, function) allowed to be longer, and why
LONG = {("numba_step.py", "step"): "the Numba peer's step: split into inlined stages it "
                                   "ran 5-25 % slower, which would flatter our ratio"}


def _functions(tree):
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.end_lineno - node.lineno + 1


def long_functions(path):
    return [(name, n) for name, n in _functions(ast.parse(path.read_text()))
            if n > MAX_FUNCTION and (path.name, name) not in LONG]


@pytest.mark.parametrize("path", sorted(SWEEPS.glob("*.py")), ids=lambda p: p.name)
def test_module_size(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_FILE, f"{path.name}: {n} lines (at most {MAX_FILE}; split it by concern)"
    assert long_functions(path) == [], f"{path.name}: functions over {MAX_FUNCTION} lines"


def test_the_scan_finds_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION))
    f = tmp_path / "planted.py"
    f.write_text(f"def short():\n    return 1\n\n\ndef planted():\n{body}\n")
    assert long_functions(f) == [("planted", MAX_FUNCTION + 1)]


def test_every_exception_is_still_needed():
    for (file, name), why in LONG.items():
        lengths = dict(_functions(ast.parse((SWEEPS / file).read_text())))
        assert lengths.get(name, 0) > MAX_FUNCTION, f"{file}:{name} is short now: drop it ({why})"
