"""The public API of gcjax, plants_jax and sweeps carries type hints: every public function
and public method of a public module (and every function or class a package re-exports
from a private module) annotates its parameters and its return."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: the Numba peer's kernels: numba compiles them from their arguments' types
NOT_API = {
    "sweeps/numba_step.py",
    "sweeps/numba_linalg.py",
    "sweeps/numba_batch.py",
    "sweeps/__main__.py",
}


def _reexported(package):
    """{private module: names the package's __init__ imports from it}."""
    names = {}
    for node in ast.parse((ROOT / package / "__init__.py").read_text()).body:
        if isinstance(node, ast.ImportFrom) and node.module:
            stem = node.module.split(".")[-1]
            if stem.startswith("_"):
                names.setdefault(stem, set()).update(a.name for a in node.names)
    return names


def _unannotated(fn):
    args = [a for a in fn.args.args + fn.args.kwonlyargs if a.arg not in ("self", "cls")]
    args += [a for a in (fn.args.vararg, fn.args.kwarg) if a]
    return fn.returns is None or any(a.annotation is None for a in args)


def missing_hints(source, only=None):
    """Lines `NAME` of the public functions and methods lacking annotations; `only`: the
    top-level names to look at (None: every public one)."""
    found = []
    for node in ast.parse(source).body:
        if node.name.startswith("_") if hasattr(node, "name") else True:
            continue
        if only is not None and node.name not in only:
            continue
        if isinstance(node, ast.FunctionDef) and _unannotated(node):
            found.append(node.name)
        elif isinstance(node, ast.ClassDef):
            found += [
                f"{node.name}.{m.name}"
                for m in node.body
                if isinstance(m, ast.FunctionDef) and not m.name.startswith("_") and _unannotated(m)
            ]
    return found


def _modules():
    for package in ("gcjax", "plants_jax", "sweeps"):
        private = _reexported(package)
        for path in sorted((ROOT / package).glob("*.py")):
            rel = str(path.relative_to(ROOT))
            if rel in NOT_API:
                continue
            if path.stem.startswith("_") and path.name != "__init__.py":
                if path.stem in private:
                    yield rel, frozenset(private[path.stem])
                continue
            yield rel, None


@pytest.mark.parametrize("rel,only", list(_modules()), ids=[rel for rel, _ in _modules()])
def test_public_functions_are_annotated(rel, only):
    assert missing_hints((ROOT / rel).read_text(), only) == []


def test_the_scan_finds_a_missing_hint():
    source = (
        "def ok(x: int) -> int:\n    return x\n\n\ndef bare(x, y: int):\n    return x\n\n\n"
        "def _private(x):\n    return x\n\n\nclass Thing:\n"
        "    def method(self, a: int):\n        return a\n\n"
        "    def fine(self) -> None:\n        pass\n"
    )
    assert missing_hints(source) == ["bare", "Thing.method"]
    assert missing_hints(source, only={"ok", "Thing"}) == ["Thing.method"]
