"""Small modules: no file over 400 lines, no function over 60, in gcjax/, plants_jax/
and sweeps/ (docs/architecture.md), each exception named with its reason."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("gcjax", "plants_jax", "sweeps")
MAX_FILE, MAX_FUNCTION = 400, 60
#: (package/file, function) allowed to be longer, and why
LONG = {
    ("sweeps/numba_step.py", "step"): "the Numba peer's step: split into inlined stages "
    "it ran 5-25 % slower, which would flatter our ratio"
}
#: files allowed to be longer, and why
LONG_FILES = {
    "gcjax/numpy_reference.py": "the list-based reference is one class, read "
    "against docs/controller.md step by step",
    "sweeps/numba_step.py": "the Numba peer's step (in LONG) is the whole module",
}


def _name(path):
    return f"{path.parent.name}/{path.name}"


def _functions(tree):
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.end_lineno - node.lineno + 1


def long_functions(path):
    return [
        (name, n)
        for name, n in _functions(ast.parse(path.read_text()))
        if n > MAX_FUNCTION and (_name(path), name) not in LONG
    ]


@pytest.mark.parametrize(
    "path", sorted(p for pkg in PACKAGES for p in (ROOT / pkg).glob("*.py")), ids=_name
)
def test_module_size(path):
    n = len(path.read_text().splitlines())
    if _name(path) not in LONG_FILES:
        assert n <= MAX_FILE, f"{_name(path)}: {n} lines (at most {MAX_FILE}; split it by concern)"
    assert long_functions(path) == [], f"{_name(path)}: functions over {MAX_FUNCTION} lines"


def test_the_scan_finds_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION))
    f = tmp_path / "planted.py"
    f.write_text(f"def short():\n    return 1\n\n\ndef planted():\n{body}\n")
    assert long_functions(f) == [("planted", MAX_FUNCTION + 1)]


def test_every_exception_is_still_needed():
    for (file, name), why in LONG.items():
        lengths = dict(_functions(ast.parse((ROOT / file).read_text())))
        assert lengths.get(name, 0) > MAX_FUNCTION, f"{file}:{name} is short now: drop it ({why})"
    for file, why in LONG_FILES.items():
        n = len((ROOT / file).read_text().splitlines())
        assert n > MAX_FILE, f"{file} is {n} lines now: drop it ({why})"
