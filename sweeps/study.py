"""The one interface the command line drives: every command is a `Study`.

`sweeps.cli` parses a command's flags, then calls its study's phases in turn:

- `open(args)`: read and check the config and the flags, check the output folder (a study
  that owns one claims it only after every check), and build every host-side input.
  Bad input of any kind raises `InputError` here, before a file is written or anything
  compiles, so the command exits 2 with one line.
- `execute(opened, args)`: compute and write the artefacts (in resumable chunks where
  the study owns a folder); returns its results.
- `report(opened, results, args)`: the result on stdout.

A study is one module exposing `STUDY` and one entry of `sweeps.cli.COMMANDS`
(docs/architecture.md, "Adding a study"). `chunked` and `sweeps.resume.folder_study`
build the two common shapes.
"""

import argparse
from collections.abc import Callable
from typing import Any, NamedTuple

from sweeps import studies


class Study(NamedTuple):
    """A command: its flags, its three phases, and its config schema (None: no config)."""

    add_arguments: Callable[[argparse.ArgumentParser], None]
    open: Callable[[argparse.Namespace], Any]
    execute: Callable[[Any, argparse.Namespace], Any]
    report: Callable[[Any, Any, argparse.Namespace], None]
    schema: dict[str, Any] | None = None


def run(study: Study, args: argparse.Namespace) -> int:
    """Open, execute and report: exit status 0 (errors propagate to `sweeps.cli`)."""
    opened = study.open(args)
    study.report(opened, study.execute(opened, args), args)
    return 0


def chunked(
    command: str,
    schema: dict[str, Any],
    prepare: Callable[[dict[str, Any]], Any],
    run_study: Callable[..., Any],
    report: Callable[[Any, Any, argparse.Namespace], None],
    add_arguments: Callable[[argparse.ArgumentParser], None] = studies.add_common_arguments,
    flags: Callable[[argparse.Namespace], Callable[[dict[str, Any]], None] | None] | None = None,
    segments: bool = True,
) -> Study:
    """A study of a config that runs in chunks (`studies.open_study`, `studies.run_chunks`).

    `flags(args)` (optional) turns the command's own flags into `--set` overrides on
    `args` and may return a check of the loaded config, run before `prepare`. `run_study`
    takes the opened study and the progress options (`segment_delay` where `segments`)."""

    def open_(args):
        check = flags(args) if flags is not None else None

        def prepare_checked(cfg):
            if check is not None:
                check(cfg)
            return prepare(cfg)

        return studies.open_study(args, command, schema, prepare_checked)

    def execute(opened, args):
        kw = {"segment_delay": args.segment_delay} if segments else {}
        return run_study(opened, quiet=args.quiet, chunk_delay=args.chunk_delay, **kw)

    def report_(opened, results, args):
        if results is not None:  # None: another process of a cluster wrote them
            report(opened, results, args)

    return Study(add_arguments, open_, execute, report_, schema)


__all__ = ["Study", "run", "chunked"]
