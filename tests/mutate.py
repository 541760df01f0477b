"""Mutation testing: plant one small bug at a time and run the tests that should catch it.

    python tests/mutate.py                         # every module in TARGETS
    python tests/mutate.py gcjax/_adapt.py --jobs 2 --report mutants.md

Each mutant is one AST edit of one module (a comparison's boundary, an arithmetic or
boolean operator, a sign, a float constant, `where`'s branches, min/max, any/all, a
clip dropped) written into a private copy of the tree; the module's tests run there
with `pytest -x`. A mutant is killed when they fail (or exceed the time limit) and
survives when they pass. Survivors are listed with their line so each can be killed
by a new test or argued equivalent (docs/testing.md). Needs only the test extra.

The tests run in the order most likely to kill soon (`KillOrder`: those that reach the
mutated line in a traced unmutated run, and those that killed earlier mutants, first),
and mutants argued equivalent (tests/mutants_equivalent.py) are skipped unless `--all`:
every mutant that is run faces every test before it counts as a survivor. Each worker
folder's mutants run in children of one fork server (tests/mutate_fork.py) that has
imported JAX and pytest once; `--no-fork` starts a new interpreter for each.
"""

import argparse
import ast
import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

from mutants_equivalent import EQUIVALENT
from mutate_fork import Server

ROOT = Path(__file__).resolve().parents[1]
TREE = ("gcjax", "plants_jax", "sweeps", "tests", "configs", "pyproject.toml")
CONTROLLER_TESTS = (
    "tests/test_agreement_learning.py",
    "tests/test_agreement.py",
    "tests/test_controller_invariants.py",
)
#: module -> the test files (or test ids) that should catch a bug in it
TARGETS = {
    "gcjax/_adapt.py": CONTROLLER_TESTS,
    # the step-by-step agreement on growth, pruning and merging decides most mutants
    "gcjax/_structure.py": (
        "tests/test_agreement.py",
        "tests/test_agreement_learning.py",
        "tests/test_controller_invariants.py",
    ),
    "gcjax/_rules.py": CONTROLLER_TESTS,
    "gcjax/_linalg.py": (
        "tests/test_linalg.py",
        "tests/test_controller_invariants.py",
        "tests/test_agreement.py",
    ),
    "gcjax/g_controller.py": ("tests/test_bad_samples.py",) + CONTROLLER_TESTS,
    "gcjax/pid.py": ("tests/test_baselines.py", "tests/test_bad_samples.py"),
    # blown_up, frozen_since and LATE_AFTER are held by the failed-run tests
    "gcjax/metrics.py": ("tests/test_metrics.py", "tests/test_failed_runs.py"),
    "plants_jax/integrate.py": ("tests/test_integrate.py", "tests/test_loop.py"),
    "plants_jax/wind.py": ("tests/test_wind.py",),
    "sweeps/execution.py": (
        "tests/test_folder_faults.py",
        "tests/test_execution.py",
        "tests/test_time_chunks.py",
    ),
    # the time-segmented chunk loop is held by test_time_chunks.py
    "sweeps/chunk_loop.py": (
        "tests/test_folder_faults.py",
        "tests/test_execution.py",
        "tests/test_time_chunks.py",
    ),
    "sweeps/ledger.py": (
        "tests/test_folder_faults.py",
        "tests/test_execution.py",
        "tests/test_time_chunks.py",
    ),
    "sweeps/files.py": ("tests/test_folder_faults.py", "tests/test_execution.py"),
    "sweeps/folders.py": (
        "tests/test_folder_faults.py",
        "tests/test_execution.py",
        "tests/test_bad_inputs.py",
    ),
    "sweeps/devices.py": ("tests/test_execution.py",),
    # the paper job's and the ablation's --resume DIR (test ids: the other paper tests
    # need a git checkout, and the tree's copy is none)
    "sweeps/resume.py": (
        "tests/test_paper.py::test_resume_refuses_a_folder_without_a_paper_study",
        "tests/test_paper.py::test_resume_takes_the_config_and_options_from_the_folder",
        "tests/test_paper.py::test_a_killed_paper_study_resumes_with_its_finished_kinds_kept",
        "tests/test_paper.py::test_a_new_study_takes_its_plant_config_and_folder_from_the_flags",
    ),
}
SWAP_OPS = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
    ast.BitAnd: ast.BitOr,
    ast.BitOr: ast.BitAnd,
    ast.And: ast.Or,
    ast.Or: ast.And,
}
SWAP_CALLS = {
    "maximum": "minimum",
    "minimum": "maximum",
    "any": "all",
    "all": "any",
    "max": "min",
    "min": "max",
}


def _docstrings(tree):
    """Nodes of docstrings (never mutated)."""
    out = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(body, list)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
        ):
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
                    yield (
                        (node, i),
                        "cmp",
                        line,
                        f"{type(op).__name__} -> {SWAP_OPS[type(op)].__name__}",
                    )
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.Invert, ast.Not)):
            yield node, "unary", line, f"drop {type(node.op).__name__}"
        elif isinstance(node, ast.Constant) and type(node.value) is float and id(node) not in skip:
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


class Mutant(NamedTuple):
    line: int
    desc: str
    text: str  # the mutated line of the original, stripped: what names it in EQUIVALENT
    nth: int  # 1-based, among the mutants with this text and description
    index: int  # its place among the module's candidates (`mutated` builds it)


def mutants(source):
    """All mutants of a module's source, in a fixed order."""
    lines = source.splitlines()
    out, seen = [], {}
    for i, (_, _, line, desc) in enumerate(_candidates(ast.parse(source))):
        text = lines[line - 1].strip()
        seen[text, desc] = nth = seen.get((text, desc), 0) + 1
        out.append(Mutant(line, desc, text, nth, i))
    return out


def mutated(source, mutant):
    """The whole module's source with `mutant` applied."""
    fresh = ast.parse(source)
    node, kind, _, _ = list(_candidates(fresh))[mutant.index]
    return ast.unparse(ast.fix_missing_locations(_Apply(node, kind).visit(fresh)))


def _copy_tree(src_root, dest):
    for name in TREE:
        src = src_root / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(src, dest / name)


def _env(workdir, cache, **extra):
    # one XLA cache for the whole run, every program in it: a program a mutant leaves
    # unchanged is compiled once (a changed one has another key)
    return {
        **os.environ,
        "PYTHONPATH": f"{workdir}{os.pathsep}{workdir / 'tests'}",
        "PYTHONDONTWRITEBYTECODE": "1",
        "JAX_COMPILATION_CACHE_DIR": str(cache),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        **extra,
    }


def _pytest(workdir, args, env, timeout, stop_first=True, server=None):
    """(return code or "timeout", the first failing test's id or None, seconds); in a
    child of `server` (a `mutate_fork.Server`) where given, else in a new interpreter."""
    pargs = ["-q", *(["-x"] if stop_first else []), "-rfE", "-p", "no:cacheprovider", *args]
    cmd = [sys.executable, "-m", "pytest", *pargs]
    t0 = time.perf_counter()
    if server is not None:
        out = workdir / "pytest.out"
        rc = server.run(workdir, pargs, env, timeout, out)
        return rc, _first_failure(out.read_text()), time.perf_counter() - t0
    try:
        done = subprocess.run(
            cmd, cwd=workdir, env=env, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return "timeout", None, time.perf_counter() - t0
    return done.returncode, _first_failure(done.stdout), time.perf_counter() - t0


def _first_failure(output):
    for line in output.splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            return line.split(" ", 1)[1].split(" - ", 1)[0].strip()
    return None


def trace_tests(workdir, modules, cache, jobs, log):
    """One traced run of every test the modules name, unmutated, spread over `jobs`
    pytest workers: {test id: {"seconds": s, "lines": {module: [line, ...]}}}. Stops
    the run if any of them fails."""
    tests = list(dict.fromkeys(t for m in modules for t in TARGETS[m]))
    out = workdir / "trace"
    env = _env(
        workdir,
        cache,
        MUTATE_TRACE_ROOT=str(workdir),
        MUTATE_TRACE_FILES=os.pathsep.join(modules),
        MUTATE_TRACE_OUT=str(out),
    )
    spread = ["-n", str(jobs)] if jobs > 1 else []
    rc, failed, sec = _pytest(
        workdir, ["-p", "mutate_trace", *spread, *tests], env, None, stop_first=False
    )
    if rc != 0:
        raise SystemExit(f"the unmutated tests fail (rc {rc}, first {failed}); fix them first")
    record = {}
    for part in sorted(workdir.glob("trace.*.json")):
        record.update(json.loads(part.read_text()))
    log(f"traced {len(record)} tests of {len(tests)} files, unmutated, in {sec:.0f} s")
    return record


class KillOrder:
    """The order a mutant's tests run in, fastest kill first: the tests that reach the
    mutated line (from the unmutated run's trace), then the others; within each, the
    expected time to a kill, a test's seconds over one plus the mutants it has killed."""

    def __init__(self, record, module):
        self.seconds = {t: r["seconds"] for t, r in record.items()}
        self.lines = {t: set(r["lines"].get(module, ())) for t, r in record.items()}
        self.kills = dict.fromkeys(record, 0)

    def tests_for(self, line):
        return sorted(
            self.seconds,
            key=lambda t: (line not in self.lines[t], self.seconds[t] / (1 + self.kills[t])),
        )

    def killed_by(self, test):
        if test in self.kills:
            self.kills[test] += 1


def split_listed(module, todo, listed):
    """(the mutants to run, the listed-equivalent ones, stale list entries): a mutant is
    listed when its line's text, its description and its `nth` (unless 0) match an
    entry of `listed`."""

    def matches(m, entry):
        text, desc, nth, _ = entry
        return (m.text, m.desc) == (text, desc) and nth in (0, m.nth)

    run, skipped = [], []
    for m in todo:
        (skipped if any(matches(m, e) for e in listed) else run).append(m)
    stale = [
        f"{module}: {e[0]!r} {e[1]}" for e in listed if not any(matches(m, e) for m in skipped)
    ]
    return run, skipped, stale


def _module_tests(record, module):
    """The part of the traced record that belongs to the module's test files and ids (a
    test id names every parametrisation of the test)."""

    def named(test, entry):
        return test.split("::", 1)[0] == entry or test.split("[", 1)[0] == entry

    return {t: r for t, r in record.items() if any(named(t, e) for e in TARGETS[module])}


def run_module(module, dirs, record, cache, log, run_listed=False, servers=None):
    """Mutate one module in the worker folders `dirs` (copies of one tree); returns a
    `Result`. `record`: `trace_tests`' record of the unmutated tests; `servers`: {folder:
    its fork server} (else each mutant's tests start a new interpreter)."""
    source = (dirs[0] / module).read_text()
    todo, listed, stale = split_listed(module, mutants(source), EQUIVALENT.get(module, ()))
    if run_listed:
        todo, listed = todo + listed, []
    t0 = time.perf_counter()
    mine = _module_tests(record, module)
    order = KillOrder(mine, module)
    limit = max(60.0, 4 * sum(r["seconds"] for r in mine.values()))
    log(f"{module}: {len(todo)} mutants to run, {len(listed)} listed equivalent, {len(mine)} tests")
    free = queue.SimpleQueue()
    for d in dirs:
        free.put(d)

    def one(job):
        k, m = job
        work = free.get()  # a folder holds one mutant at a time
        try:
            (work / module).write_text(mutated(source, m))
            rc, failed, sec = _pytest(
                work,
                order.tests_for(m.line),
                _env(work, cache),
                limit,
                server=(servers or {}).get(work),
            )
        finally:
            (work / module).write_text(source)
            free.put(work)
        order.killed_by(failed)
        log(
            f"  {k + 1}/{len(todo)} {module}:{m.line} {m.desc}: "
            f"{'survived' if rc == 0 else 'killed'} ({sec:.0f} s"
            f"{', ' + failed if failed else ''})"
        )
        return m, rc

    with ThreadPoolExecutor(len(dirs)) as pool:
        results = list(pool.map(one, enumerate(todo)))
    survivors = sorted((m.line, m.desc) for m, rc in results if rc == 0)
    for line, desc in survivors:
        log(f"  survived {module}:{line}  {desc}")
    return Result(
        len(todo) + len(listed),
        len(todo) - len(survivors),
        survivors,
        sorted((m.line, m.desc) for m in listed),
        stale,
        time.perf_counter() - t0,
    )


class Result(NamedTuple):
    n: int
    killed: int
    survivors: list
    listed: list
    stale: list
    seconds: float


def log(message):
    print(message, flush=True)


def report(results, seconds):
    """The markdown table (minutes per module, and in all with the traced run), the
    unlisted survivors and any stale list entries."""
    rows, lines, stale = [], [], []
    for module, r in results.items():
        rows.append(
            f"| `{module}` | {r.n} | {r.killed} | {len(r.listed)} | "
            f"{len(r.survivors)} | {100 * r.killed / max(r.n, 1):.0f} % | "
            f"{r.seconds / 60:.1f} |"
        )
        lines += [f"- `{module}:{line}` {desc}" for line, desc in r.survivors]
        stale += r.stale
    n = sum(r.n for r in results.values())
    k = sum(r.killed for r in results.values())
    eq = sum(len(r.listed) for r in results.values())
    sv = sum(len(r.survivors) for r in results.values())
    minutes = seconds / 60
    out = [
        "| module | mutants | killed | listed equivalent (not run) | survived | score | minutes |",
        "|---|---|---|---|---|---|---|",
        *rows,
        f"| all | {n} | {k} | {eq} | {sv} | {100 * k / max(n, 1):.0f} % | {minutes:.1f} |",
        "",
        "Survivors not listed in tests/mutants_equivalent.py:",
        "",
        *(lines or ["- none"]),
    ]
    if stale:
        out += [
            "",
            "Entries of tests/mutants_equivalent.py that match no mutant:",
            "",
            *(f"- {s}" for s in stale),
        ]
    return "\n".join(out) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "modules",
        nargs="*",
        default=list(TARGETS),
        help="modules to mutate (default: all in TARGETS)",
    )
    ap.add_argument("--jobs", type=int, default=1, help="mutants run at once")
    ap.add_argument("--all", action="store_true", help="run the mutants listed as equivalent too")
    ap.add_argument("--report", type=Path, help="write the markdown report here")
    ap.add_argument(
        "--no-fork",
        action="store_true",
        help="start a new interpreter for every mutant (no fork server)",
    )
    args = ap.parse_args(argv)
    bad = [m for m in args.modules if m not in TARGETS]
    if bad:
        ap.error(f"module {bad[0]!r}: must be one of {', '.join(TARGETS)}")
    results = {}
    jobs = max(args.jobs, 1)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gcjax-mutate-") as tmp:
        # copies of the tree taken once: edits made meanwhile change nothing
        dirs = [Path(tmp) / f"w{j}" for j in range(jobs)]
        for d in dirs:
            _copy_tree(ROOT, d)
        cache = Path(tmp) / "xla-cache"
        record = trace_tests(dirs[0], args.modules, cache, jobs, log)
        servers = {} if args.no_fork else {d: Server(_env(d, cache)) for d in dirs}
        try:
            for module in args.modules:
                r = run_module(
                    module, dirs, record, cache, log, run_listed=args.all, servers=servers
                )
                results[module] = r
                log(
                    f"{module}: {r.killed} of {r.n} killed, {len(r.listed)} listed "
                    f"equivalent, {len(r.survivors)} survived, {r.seconds / 60:.1f} min"
                )
        finally:
            for s in servers.values():
                s.close()
    text = report(results, time.perf_counter() - t0)
    if args.report:
        args.report.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
