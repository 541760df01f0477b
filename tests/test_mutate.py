"""The mutation harness itself (tests/mutate.py): which mutants it makes, which it skips
as argued equivalent, the order it runs a mutant's tests in, and its report."""

import ast
from pathlib import Path

import mutate
import pytest
from mutants_equivalent import EQUIVALENT

ROOT = Path(__file__).resolve().parents[1]

SOURCE = '''"""Docstring 1.0 is never mutated."""
import jax.numpy as jnp


def f(x, y):
    a = jnp.where(x > 0.0, x, 0.0)
    return jnp.maximum(a - y, 1.0) * 2.0
'''


def test_mutants_are_each_one_edit_in_a_fixed_order():
    ms = mutate.mutants(SOURCE)
    # breadth first over the tree: shallower nodes first
    assert [(m.line, m.desc) for m in ms] == [
        (6, "where(c, a, b) -> where(c, b, a)"),
        (7, "Mult -> Div"),
        (6, "Gt -> GtE"),
        (6, "0.0 -> 1.0"),
        (7, "maximum -> minimum"),
        (7, "2.0 -> -2.0"),
        (6, "0.0 -> 1.0"),
        (7, "Sub -> Add"),
        (7, "1.0 -> 2.0"),
    ]
    assert [m.nth for m in ms if m.desc == "0.0 -> 1.0"] == [1, 2]
    base = ast.unparse(ast.parse(SOURCE))
    for m in ms:
        assert m.text == SOURCE.splitlines()[m.line - 1].strip()
        new = mutate.mutated(SOURCE, m)
        assert new != base and "Docstring 1.0" in new
        ast.parse(new)
    assert mutate.mutants(SOURCE) == ms


def test_the_nth_mutant_of_a_line_is_the_one_listed():
    zeros = [m for m in mutate.mutants(SOURCE) if m.desc == "0.0 -> 1.0"]
    first, second = (mutate.mutated(SOURCE, m) for m in zeros)
    assert "x > 0.0, x, 1.0" in first and "x > 1.0, x, 0.0" in second


def test_listed_mutants_are_skipped_and_stale_entries_reported():
    ms = mutate.mutants(SOURCE)
    line6 = "a = jnp.where(x > 0.0, x, 0.0)"
    run, skipped, stale = mutate.split_listed(
        "m.py",
        ms,
        [
            (line6, "0.0 -> 1.0", 2, "why"),
            ("return jnp.maximum(a - y, 1.0) * 2.0", "Sub -> Add", 0, "why"),
            ("return jnp.maximum(a + y, 1.0) * 2.0", "Sub -> Add", 0, "an edited line"),
        ],
    )
    assert [(m.line, m.desc, m.nth) for m in skipped] == [
        (6, "0.0 -> 1.0", 2),
        (7, "Sub -> Add", 1),
    ]
    assert len(run) == len(ms) - 2 and (6, "0.0 -> 1.0", 1) in [
        (m.line, m.desc, m.nth) for m in run
    ]
    assert stale == ["m.py: 'return jnp.maximum(a + y, 1.0) * 2.0' Sub -> Add"]
    _, every, _ = mutate.split_listed("m.py", ms, [(line6, "0.0 -> 1.0", 0, "why")])
    assert [m.nth for m in every] == [1, 2]


@pytest.mark.parametrize("module", sorted(EQUIVALENT))
def test_every_listed_equivalent_mutant_exists(module):
    """An edit of a listed line makes its entry stale: re-run the module's mutants and
    argue the survivors again (docs/testing.md)."""
    assert module in mutate.TARGETS
    ms = mutate.mutants((ROOT / module).read_text())
    _, skipped, stale = mutate.split_listed(module, ms, EQUIVALENT[module])
    assert stale == [] and skipped


def test_kill_order_puts_the_tests_that_reach_the_line_and_kill_first():
    order = mutate.KillOrder(
        {
            "slow_reaches": {"seconds": 4.0, "lines": {"m.py": [7]}},
            "fast_reaches": {"seconds": 1.0, "lines": {"m.py": [6, 7]}},
            "fast_elsewhere": {"seconds": 0.5, "lines": {"m.py": [9], "other.py": [7]}},
            "slow_elsewhere": {"seconds": 3.0, "lines": {}},
        },
        "m.py",
    )
    assert order.tests_for(7) == [
        "fast_reaches",
        "slow_reaches",
        "fast_elsewhere",
        "slow_elsewhere",
    ]
    assert order.tests_for(6) == [
        "fast_reaches",
        "fast_elsewhere",
        "slow_elsewhere",
        "slow_reaches",
    ]
    for _ in range(4):
        order.killed_by("slow_reaches")  # 4 s over 5 kills: 0.8 s per kill
    order.killed_by("slow_elsewhere")
    order.killed_by(None)
    order.killed_by("tests/not_in_the_record.py::t")
    assert order.tests_for(7)[:2] == ["slow_reaches", "fast_reaches"]
    # seconds per (1 + kills): 0.5, 0.8, 1.0, 1.5
    assert order.tests_for(8) == [
        "fast_elsewhere",
        "slow_reaches",
        "fast_reaches",
        "slow_elsewhere",
    ]


def test_a_module_is_ordered_among_its_own_test_files_and_ids():
    record = {
        "tests/test_integrate.py::a": {"seconds": 1.0, "lines": {}},
        "tests/test_loop.py::b[x::y]": {"seconds": 1.0, "lines": {}},
        "tests/test_wind.py::c": {"seconds": 1.0, "lines": {}},
    }
    assert list(mutate._module_tests(record, "plants_jax/integrate.py")) == [
        "tests/test_integrate.py::a",
        "tests/test_loop.py::b[x::y]",
    ]
    ids = mutate.TARGETS["sweeps/resume.py"]
    record = {
        f"{ids[1]}[q]": {},
        f"{ids[1]}_too": {},
        ids[0]: {},
        "tests/test_paper.py::test_outputs_written": {},
    }
    assert list(mutate._module_tests(record, "sweeps/resume.py")) == [f"{ids[1]}[q]", ids[0]]


def test_the_first_failing_test_is_read_from_pytest_output():
    out = (
        "..F\n=== short test summary info ===\n"
        "FAILED tests/test_a.py::test_x[global-1.0] - AssertionError: 1 - 2\n"
        "ERROR tests/test_b.py::test_y\n"
    )
    assert mutate._first_failure(out) == "tests/test_a.py::test_x[global-1.0]"
    assert mutate._first_failure("ERROR tests/test_b.py::test_y\n") == "tests/test_b.py::test_y"
    assert mutate._first_failure("3 passed in 1.0s\n") is None


def test_report_counts_every_mutant_once():
    results = {
        "a.py": mutate.Result(
            10, 7, [(3, "Add -> Sub")], [(1, "0.0 -> 1.0"), (2, "drop USub")], [], 60.0
        ),
        "b.py": mutate.Result(5, 5, [], [], ["b.py: 'x = 1.0' 1.0 -> 2.0"], 30.0),
    }
    text = mutate.report(results, 120.0)  # with the traced run
    assert "| `a.py` | 10 | 7 | 2 | 1 | 70 % | 1.0 |" in text
    assert "| all | 15 | 12 | 2 | 1 | 80 % | 2.0 |" in text
    assert "- `a.py:3` Add -> Sub" in text and "- b.py: 'x = 1.0' 1.0 -> 2.0" in text


def test_the_fork_server_runs_pytest_in_the_folder_with_the_given_environment(tmp_path):
    """A child per request: pytest's code, its output in `out`, the request's folder and
    environment (not the server's), and "timeout" once the limit is passed."""
    (tmp_path / "test_x.py").write_text(
        "import os, time\n"
        "def test_env():\n    assert os.environ['MUTATE_X'] == '1'\n"
        "def test_local():\n    import helper_x\n    assert helper_x.VALUE == 2\n"
        "def test_slow():\n    time.sleep(30)\n"
    )
    (tmp_path / "helper_x.py").write_text("VALUE = 2\n")
    env = {**mutate.os.environ, "PYTHONPATH": str(tmp_path)}
    server = mutate.Server(env)
    out = tmp_path / "out.txt"
    try:
        assert (
            server.run(
                tmp_path,
                ["-q", "-p", "no:cacheprovider", "-k", "env or local"],
                {**env, "MUTATE_X": "1"},
                60,
                out,
            )
            == 0
        )
        assert "2 passed" in out.read_text()
        assert (
            server.run(
                tmp_path,
                ["-q", "-rfE", "-p", "no:cacheprovider", "-k", "env"],
                {**env, "MUTATE_X": "0"},
                60,
                out,
            )
            == 1
        )
        assert mutate._first_failure(out.read_text()) == "test_x.py::test_env"
        assert (
            server.run(tmp_path, ["-q", "-p", "no:cacheprovider", "-k", "slow"], env, 1, out)
            == "timeout"
        )
    finally:
        server.close()
