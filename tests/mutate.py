"""Mutation testing: plant one small bug at a time and run the tests that should catch it.

    python tests/mutate.py                         # every module in TARGETS
    python tests/mutate.py gcjax/_adapt.py --jobs 2 --report mutants.md

Each mutant is one AST edit of one module (a comparison's boundary, an arithmetic or
boolean operator, a sign, a float constant, `where`'s branches, min/max, any/all, a
clip dropped) written into a private copy of the tree; the module's tests run there
with `pytest -x`. A mutant is killed when they fail (or exceed the time limit) and
survives when they pass. Survivors are listed with their line so each can be killed
by a new test or argued equivalent (docs/testing.md). Needs only the test extra.
"""
import argparse
import ast
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TREE = ("gcjax", "plants_jax", "sweeps", "tests", "configs", "pyproject.toml")
CONTROLLER_TESTS = ("tests/test_agreement_learning.py", "tests/test_agreement.py",
                    "tests/test_controller_invariants.py")
#: module -> the tests that should catch a bug in it (fastest first: runs stop at a failure)
TARGETS = {
    "gcjax/_adapt.py": CONTROLLER_TESTS,
    # the step-by-step agreement on growth, pruning and merging decides most mutants
    "gcjax/_structure.py": ("tests/test_agreement.py", "tests/test_agreement_learning.py",
                            "tests/test_controller_invariants.py"),
    "gcjax/_rules.py": CONTROLLER_TESTS,
    "gcjax/_linalg.py": ("tests/test_linalg.py", "tests/test_controller_invariants.py",
                         "tests/test_agreement.py"),
    "gcjax/g_controller.py": ("tests/test_bad_samples.py",) + CONTROLLER_TESTS,
    "gcjax/pid.py": ("tests/test_baselines.py", "tests/test_bad_samples.py"),
    # blown_up, frozen_since and LATE_AFTER are held by the failed-run tests
    "gcjax/metrics.py": ("tests/test_metrics.py", "tests/test_failed_runs.py"),
    "plants_jax/integrate.py": ("tests/test_integrate.py", "tests/test_loop.py"),
    "plants_jax/wind.py": ("tests/test_wind.py",),
    # the time-segmented chunk loop is held by test_time_chunks.py
    "sweeps/execution.py": ("tests/test_folder_faults.py", "tests/test_execution.py",
                            "tests/test_time_chunks.py"),
    "sweeps/ledger.py": ("tests/test_folder_faults.py", "tests/test_execution.py",
                         "tests/test_time_chunks.py"),
    "sweeps/files.py": ("tests/test_folder_faults.py", "tests/test_execution.py"),
    "sweeps/folders.py": ("tests/test_folder_faults.py", "tests/test_execution.py",
                          "tests/test_bad_inputs.py"),
    "sweeps/devices.py": ("tests/test_execution.py",),
}
SWAP_OPS = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt,
            ast.Eq: ast.NotEq, ast.NotEq: ast.Eq, ast.Add: ast.Sub, ast.Sub: ast.Add,
            ast.Mult: ast.Div, ast.Div: ast.Mult, ast.BitAnd: ast.BitOr, ast.BitOr: ast.BitAnd,
            ast.And: ast.Or, ast.Or: ast.And}
SWAP_CALLS = {"maximum": "minimum", "minimum": "maximum", "any": "all", "all": "any",
              "max": "min", "min": "max"}


def _docstrings(tree):
    """Nodes of docstrings (never mutated)."""
    out = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) \
                and isinstance(body[0].value, ast.Constant):
            out.add(id(body[0].value))
    return out


def _candidates(tree):
    """Every (node, kind, description) a mutant can change, in a fixed order."""
    skip = _docstrings(tree)
    for node in ast.walk(tree):
        line = getattr(node, "lineno", 0)
        if isinstance(node, (ast.BinOp, ast.BoolOp)) and type(node.op) in SWAP_OPS:
            swap = SWAP_OPS[type(node.op)].__name__
            yield node, "op", line, f"{type(node.op).__name__} -> {swap}"
        elif isinstance(node, ast.Compare):
            for i, op in enumerate(node.ops):
                if type(op) in SWAP_OPS:
                    yield (node, i), "cmp", line, \
                        f"{type(op).__name__} -> {SWAP_OPS[type(op)].__name__}"
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.Invert,
                                                                   ast.Not)):
            yield node, "unary", line, f"drop {type(node.op).__name__}"
        elif (isinstance(node, ast.Constant) and type(node.value) is float
              and id(node) not in skip):
            yield node, "const", line, f"{node.value!r} -> {_new_const(node.value)!r}"
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            name = node.func.attr
            if name in SWAP_CALLS:
                yield node, "call", line, f"{name} -> {SWAP_CALLS[name]}"
            elif name == "where" and len(node.args) == 3:
                yield node, "where", line, "where(c, a, b) -> where(c, b, a)"
            elif name == "clip" and node.args:
                yield node, "clip", line, "clip(x, ...) -> x"


def _new_const(v):
    return 1.0 if v == 0.0 else -v if v != 1.0 else 2.0


class _Apply(ast.NodeTransformer):
    """Replace the one target node (found by identity in a deep copy) by its mutant."""

    def __init__(self, target, kind):
        self.target, self.kind = target, kind

    def visit(self, node):
        node = self.generic_visit(node)
        t = self.target
        if self.kind == "cmp" and node is t[0]:
            node.ops[t[1]] = SWAP_OPS[type(node.ops[t[1]])]()
        elif node is not t:
            return node
        elif self.kind == "op":
            node.op = SWAP_OPS[type(node.op)]()
        elif self.kind == "unary":
            return node.operand
        elif self.kind == "const":
            node.value = _new_const(node.value)
        elif self.kind == "call":
            node.func.attr = SWAP_CALLS[node.func.attr]
        elif self.kind == "where":
            node.args[1], node.args[2] = node.args[2], node.args[1]
        elif self.kind == "clip":
            return node.args[0]
        return node


def mutants(source):
    """All mutants of a module's source: [(line, description, mutated source)]."""
    tree = ast.parse(source)
    out = []
    for i, (_, kind, line, desc) in enumerate(_candidates(tree)):
        fresh = ast.parse(source)
        target = list(_candidates(fresh))[i][0]
        new = _Apply(target, kind).visit(fresh)
        out.append((line, desc, ast.unparse(ast.fix_missing_locations(new))))
    return out


def _copy_tree(dest):
    for name in TREE:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(src, dest / name)


def _run_tests(workdir, tests, timeout, cache):
    # one XLA cache for every run of a module: a program a mutant leaves unchanged is
    # compiled once (a changed one has another key)
    env = {**os.environ, "PYTHONPATH": str(workdir), "PYTHONDONTWRITEBYTECODE": "1",
           "JAX_COMPILATION_CACHE_DIR": str(cache)}
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests]
    t0 = time.perf_counter()
    try:
        rc = subprocess.run(cmd, cwd=workdir, env=env, capture_output=True,
                            timeout=timeout).returncode
    except subprocess.TimeoutExpired:
        rc = "timeout"
    return rc, time.perf_counter() - t0


def run_module(module, jobs, log):
    """Mutate one module; returns (n, killed, survivors [(line, desc)], seconds)."""
    tests = TARGETS[module]
    source = (ROOT / module).read_text()
    todo = mutants(source)
    with tempfile.TemporaryDirectory(prefix="gcjax-mutate-") as tmp:
        dirs = [Path(tmp) / f"w{j}" for j in range(jobs)]
        for d in dirs:
            _copy_tree(d)
        cache = Path(tmp) / "xla-cache"
        rc, base = _run_tests(dirs[0], tests, None, cache)
        if rc != 0:
            raise SystemExit(f"{module}: the unmutated tests fail (rc {rc}); fix them first")
        limit = max(60.0, 4 * base)
        log(f"{module}: {len(todo)} mutants, tests {base:.0f} s unmutated")

        def one(job):
            k, (line, desc, text) = job
            work = dirs[k % jobs]
            (work / module).write_text(text)
            rc, sec = _run_tests(work, tests, limit, cache)
            (work / module).write_text(source)
            log(f"  {k + 1}/{len(todo)} {module}:{line} {desc}: "
                f"{'survived' if rc == 0 else 'killed'} ({sec:.0f} s)")
            return line, desc, rc, sec

        # each worker folder holds one mutant at a time: worker j takes jobs j, j+jobs, ...
        t0 = time.perf_counter()
        results = []
        with ThreadPoolExecutor(jobs) as pool:
            for lane in pool.map(lambda j: [one(x) for x in list(enumerate(todo))[j::jobs]],
                                 range(jobs)):
                results.extend(lane)
    survivors = sorted((line, desc) for line, desc, rc, _ in results if rc == 0)
    for line, desc in survivors:
        log(f"  survived {module}:{line}  {desc}")
    return len(todo), len(todo) - len(survivors), survivors, time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("modules", nargs="*", default=list(TARGETS),
                    help="modules to mutate (default: all in TARGETS)")
    ap.add_argument("--jobs", type=int, default=1, help="mutants run at once")
    ap.add_argument("--report", type=Path, help="write the markdown report here")
    args = ap.parse_args(argv)
    bad = [m for m in args.modules if m not in TARGETS]
    if bad:
        ap.error(f"module {bad[0]!r}: must be one of {', '.join(TARGETS)}")
    rows, lines = [], []
    for module in args.modules:
        n, killed, survivors, sec = run_module(module, max(args.jobs, 1),
                                               lambda m: print(m, flush=True))
        rows.append(f"| `{module}` | {n} | {killed} | {100 * killed / max(n, 1):.0f} % | "
                    f"{sec / 60:.1f} |")
        lines += [f"- `{module}:{line}` {desc}" for line, desc in survivors]
        print(rows[-1], flush=True)
    n_all = sum(int(r.split("|")[2]) for r in rows)
    k_all = sum(int(r.split("|")[3]) for r in rows)
    text = "\n".join(["| module | mutants | killed | score | minutes |", "|---|---|---|---|---|",
                      *rows, f"| all | {n_all} | {k_all} | {100 * k_all / max(n_all, 1):.0f} % | |",
                      "", "Survivors:", "", *(lines or ["- none"])]) + "\n"
    if args.report:
        args.report.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
