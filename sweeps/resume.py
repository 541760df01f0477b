"""The command line of the jobs that own one folder (paper, ablation): a new study's config,
options and folder from `--plant`, `--config`, `--set`, `--quick`, `--out`, or, with
`--resume DIR`, the config and options that folder records (config.json, study.json), so
nothing that would change it may be given beside the flag; and the `Study` of such a job
(`folder_study`)."""

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from sweeps import build, config, execution, files, folders, plotting
from sweeps.config import ConfigError, load, packaged
from sweeps.study import Study

#: the flags a resumed job takes from its folder
FROM_FOLDER = ("config", "set", "quick", "out")


def add_argument(p: argparse.ArgumentParser, command: str) -> None:
    p.add_argument(
        "--resume",
        default=None,
        metavar="DIR",
        help=f"continue the {command} study in DIR with its own config and options "
        f"(what it finished is kept)",
    )


def study_of(
    args: argparse.Namespace, command: str, schema: dict[str, Any]
) -> tuple[dict[str, Any], bool, Path, Path]:
    """(config, quick, config file, output folder) of the `command` study the arguments
    name: the one in `--resume DIR`, else a new one (default plant fwmav, its packaged
    `COMMAND_PLANT.toml`, `runs/COMMAND_PLANT`)."""
    if args.resume:
        return (*resumed(args, command, schema), Path(args.resume))
    plant = args.plant or "fwmav"
    path = args.config or packaged(f"{command}_{plant}.toml")
    cfg = load(schema, path, args.set)
    build.check_plant_matches(cfg, plant)
    return cfg, args.quick, path, Path(args.out or f"runs/{command}_{plant}")


def resumed(
    args: argparse.Namespace, command: str, schema: dict[str, Any]
) -> tuple[dict[str, Any], bool, Path]:
    """(config, quick, config.json) of the `command` study in `--resume DIR`, checked."""
    where = f"--resume {args.resume}"
    for name in FROM_FOLDER:
        if getattr(args, name):
            raise ConfigError(
                f"{where}: --{name} cannot be given (the study's folder holds "
                f"its config, options and outputs)"
            )
    folders.stop_on_exists(args.resume, True)
    record_path, cfg_path = Path(args.resume) / "study.json", Path(args.resume) / "config.json"
    if not record_path.exists() or not cfg_path.exists():
        raise ConfigError(f"{where}: no study.json and config.json there (not a {command} study)")
    record = files.read_json_checked(record_path, f"{where}: study.json")
    if record.get("command") != command:
        raise ConfigError(
            f"{where}: holds a {record.get('command')!r} study, not a {command} study"
        )
    cfg = config.merge(schema, files.read_json_checked(cfg_path, f"{where}: config.json"))
    if args.plant:
        build.check_plant_matches(cfg, args.plant)
    quick = bool(record.get("quick", False))
    if files.study_id(command, cfg, quick=quick) != record.get("study_id"):
        raise ConfigError(
            f"{where}: study.json's study_id does not match its config.json "
            f"(edited by hand?); use a new --out"
        )
    return cfg, quick, cfg_path


class Folder(NamedTuple):
    """An opened folder study: config, quick, config file, folder, what `prepare` built."""

    cfg: dict[str, Any]
    quick: bool
    config_file: Path
    out: Path
    prepared: Any


def folder_study(
    command: str,
    schema: dict[str, Any],
    prepare: Callable[..., Any],
    run_study: Callable[..., dict[str, Any]],
    add_arguments: Callable[[argparse.ArgumentParser], None],
    report: Callable[[Folder, dict[str, Any]], None],
) -> Study:
    """A job that owns one folder (`study_of`): `prepare(cfg, quick=)` runs before the
    folder is claimed; `run_study(cfg, out, ...)` returns summary.json's content;
    `report(folder, summary)` prints unless --quiet."""

    def open_(args):
        cfg, quick, path, out = study_of(args, command, schema)
        prepared = execution.claim_out_dir(str(out), lambda: prepare(cfg, quick=quick))
        return Folder(cfg, quick, path, out, prepared)

    def execute(f, args):
        return run_study(
            f.cfg,
            f.out,
            quick=f.quick,
            plots=not args.no_plots,
            say=(lambda *a: None) if args.quiet else print,
            config_file=f.config_file,
            prepared=f.prepared,
            resume=bool(args.resume),
        )

    def report_(f, summary, args):
        if not args.quiet:
            report(f, summary)
            if not args.no_plots:
                plotting.available()  # one line where matplotlib is missing

    return Study(add_arguments, open_, execute, report_, schema)
