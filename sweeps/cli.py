"""Argument parsing and dispatch for `python -m sweeps COMMAND`.

Each command is one module exposing `STUDY` (a `sweeps.study.Study`: its flags, then
open, execute, report) and one entry of `COMMANDS`; only the chosen module is imported.
Bad input (any `InputError`, or a bad argument) exits with status 2 and one line on
stderr; Ctrl-C exits with status 130 and one line saying what was kept and how to resume.
"""

import argparse
import importlib
import sys
from collections.abc import Sequence

from gcjax.validate import InputError

#: command -> (module, help)
COMMANDS = {
    "paper": ("sweeps.paper", "the paper's comparison: PID, TS fuzzy and the G-controller"),
    "tune-pid": ("sweeps.tune", "find the PID baseline's gains offline (vmapped grid)"),
    "tune-gamma": (
        "sweeps.tune_gamma",
        "find the G-controller's adaptation rates offline, by the PID's procedure and budget",
    ),
    "grid": ("sweeps.grid", "hyperparameter sweep over a grid, one compile"),
    "montecarlo": ("sweeps.montecarlo", "Monte Carlo wind robustness over N keys"),
    "scenarios": (
        "sweeps.scenarios",
        "robustness suite: randomised plants, payload changes, faults, latency and dropouts",
    ),
    "grad": ("sweeps.grad", "gradients of a tracking cost w.r.t. the sliding gains, and tuning"),
    "ablation": (
        "sweeps.ablation",
        "what each learning part is worth: variants, tuned baselines, held-out references",
    ),
    "bench": ("sweeps.bench", "throughput benchmark against the NumPy reference"),
}


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line (no usage block): exit 2."""

    def error(self, message):
        first = " ".join(str(message).split())
        print(f"error: {first} (python -m sweeps {self._command()}--help)", file=sys.stderr)
        sys.exit(2)

    def _command(self):
        parts = self.prog.split()
        return f"{parts[-1]} " if len(parts) > 3 else ""


def _parser(chosen):
    """The parser; only the chosen command's module is imported (the others stay cheap)."""
    p = _Parser(prog="python -m sweeps", description="gcjax experiments and batch studies")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, (module, helptext) in COMMANDS.items():
        sp = sub.add_parser(name, help=helptext, description=helptext)
        if name == chosen:
            importlib.import_module(module).STUDY.add_arguments(sp)
    return p


def _one_line(exc):
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    args = _parser(chosen if chosen in COMMANDS else None).parse_args(argv)
    from sweeps import execution

    execution.progress.reset()
    try:
        from sweeps import study

        return study.run(importlib.import_module(COMMANDS[args.command][0]).STUDY, args)
    except InputError as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(execution.progress.interrupted_line(), file=sys.stderr)
        return 130
    finally:
        execution.release_locks()
