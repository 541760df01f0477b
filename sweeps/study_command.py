"""The command-line plumbing of the batch studies (`grid`, `montecarlo`, `grad`, the
scenario suite; `sweeps.studies` re-exports it): their common flags, the config with its
overrides, `open_study` (every check and `prepare` before the folder is locked and a file
is written), summary.json and whether to plot.
"""

import argparse
import os
from collections.abc import Iterable
from typing import Any, Callable, NamedTuple

import jax

from sweeps import config, execution, files, plotting
from sweeps.config import ConfigError


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="TOML config file")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key (TOML value), repeatable",
    )
    parser.add_argument("--out", default=None, help="output folder (default: output.dir)")
    parser.add_argument(
        "--resume",
        default=None,
        metavar="DIR",
        help="continue the study in DIR, skipping finished chunks",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--no-plots", action="store_true", help="skip the plots")
    parser.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="rows per chunk (overrides execution.chunk_size)",
    )
    # seconds to sleep after each chunk: lets the tests kill a study between chunks
    parser.add_argument("--chunk-delay", type=float, default=0.0, help=argparse.SUPPRESS)
    # the same after each time segment (execution.time_chunk)
    parser.add_argument("--segment-delay", type=float, default=0.0, help=argparse.SUPPRESS)
    execution.add_distributed_arguments(parser)


def load_config(
    schema: dict[str, Any] | str, user: dict[str, Any], sets: Iterable[str] = ()
) -> dict[str, Any]:
    """`user` tables <- `--set` overrides, then checked against `schema` once."""
    return config.merge(schema, config.apply_sets(user, sets))


class Opened(NamedTuple):
    """An opened study: its checked config, folder, whether it resumes, its id and plan."""

    cfg: dict
    out_dir: str
    resume: bool
    study_id: str
    plan: Any = None  # what the command's `prepare(cfg)` built from the config


def open_study(
    args: argparse.Namespace,
    command: str,
    schema: dict[str, Any],
    prepare: Callable[[dict[str, Any]], Any] | None = None,
) -> Opened:
    """Load and check the config, check the output folder, set x64, join the cluster, run
    `prepare(cfg)` (the command's whole validation and host-side setup), and only then
    lock the folder and write config.json and study.json.

    So bad input of any kind exits with one line before a file is written or anything is
    compiled. x64 and the distributed init precede `prepare`: JAX must not have run yet.
    """
    resume = args.resume is not None
    cfg = load_config(schema, _user_tables(args, command, resume), args.set)
    if args.chunk_size is not None:
        cfg["execution"]["chunk_size"] = args.chunk_size
    if args.no_plots:
        cfg["output"]["plots"] = False
    if cfg["execution"]["chunk_size"] < 1:
        raise ConfigError(
            f"config key execution.chunk_size = {cfg['execution']['chunk_size']}: "
            f"must be an integer >= 1"
        )
    stem = os.path.splitext(os.path.basename(args.config))[0] if args.config else command
    out_dir = (
        args.resume or args.out or cfg["output"]["dir"] or os.path.join("runs", f"{command}_{stem}")
    )
    flag = "--resume" if resume else "--out"
    execution.check_out_dir(out_dir, flag)
    if not getattr(args, "distributed", False):  # a cluster checks on process 0, below
        execution.check_unlocked(out_dir, flag)
    study_id = files.study_id(command, cfg)
    if resume:
        _check_same_study(args.resume, study_id)
    execution.stop_on_exists(out_dir, resume)
    if cfg["execution"]["x64"]:
        jax.config.update("jax_enable_x64", True)
    execution.initialize_distributed(args)
    if execution.is_writer():  # the other processes of a cluster never lock
        execution.check_unlocked(out_dir, flag)
    plan = prepare(cfg) if prepare is not None else None
    if execution.is_writer():
        execution.acquire_lock(out_dir, flag)
        execution.remove_temp_files(out_dir)
        files.write_study_record(out_dir, command, cfg)
    execution.progress.note(out_dir)
    return Opened(cfg, out_dir, resume, study_id, plan)


def _user_tables(args, command, resume):
    """The config file's tables, unchecked; resuming without --config, the folder's
    config.json (the folder checked first)."""
    if args.config is None and not resume:
        raise ConfigError(f"{command}: --config FILE is required (or --resume DIR)")
    if resume:
        execution.stop_on_exists(args.resume, True)
    saved = os.path.join(args.resume, "config.json") if resume else None
    if args.config is not None:
        return config.read_toml(args.config)
    if saved and os.path.exists(saved):
        return execution.read_json_checked(saved, f"--resume {args.resume}:")
    raise ConfigError(f"--resume {args.resume}: no config.json there (pass --config)")


def _check_same_study(folder, study_id):
    """The study resumed in `folder` (its study.json, where there is one) is this one."""
    old = os.path.join(folder, "study.json")
    if (
        os.path.exists(old)
        and execution.read_json_checked(old, f"--resume {folder}:").get("study_id") != study_id
    ):
        raise ConfigError(
            f"--resume {folder}: the study there was run with a different config (use a new --out)"
        )


def write_summary(
    study: Opened,
    command: str,
    results: dict[str, Any],
    timings: dict[str, Any],
    traces: dict[str, int],
    chunks: dict[str, Any] | None = None,
) -> None:
    """summary.json: `results` (what was computed, identical on resume) and `run` (config,
    versions, git revision, devices, wall and compile times, trace counts, chunk counts)."""
    execution.atomic_write_json(
        os.path.join(study.out_dir, "summary.json"),
        execution.summary(
            command,
            study.cfg,
            results,
            timings,
            traces,
            study_id=study.study_id,
            resumed=study.resume,
            chunks=chunks,
        ),
    )


def plots_enabled(study: Opened) -> bool:
    """The config asks for plots, this process writes, and matplotlib is installed."""
    return bool(study.cfg["output"]["plots"]) and execution.is_writer() and plotting.available()


pyplot = plotting.pyplot
