"""A study's output folder: its layout, the checks before anything is written, the
single-writer lock (a live writer refuses, a stale lock is replaced), the refusal to
overwrite a finished study, and what has been kept so far (the Ctrl-C line)."""

import atexit
import json
import os
import platform
import time
from pathlib import Path
from typing import Any, Callable

from sweeps.config import ConfigError
from sweeps.files import CHUNK_DIR, INDEX, note, remove_temp_files


class _Progress:
    """What a study has kept so far, for the one line printed on Ctrl-C."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.out_dir, self.done, self.total, self.unit = None, None, None, "chunks"

    def note(self, out_dir=None, done=None, total=None, unit=None):
        """Where the study writes; how many of how many units it has kept (a total of None:
        the count alone)."""
        if out_dir is not None:
            self.out_dir = out_dir
        if done is not None:
            self.done, self.total = done, total
        if unit is not None:
            self.unit = unit

    def interrupted_line(self):
        if self.out_dir is None:
            return "interrupted; nothing kept"
        resume = f"resume with --resume {self.out_dir}"
        if not self.done and self.total is None:
            return f"interrupted; nothing computed kept yet; {resume}"
        of = "" if self.total is None else f" of {self.total}"
        return f"interrupted; {self.done}{of} {self.unit} kept; {resume}"


progress = _Progress()


# --------------------------------------------------------------------------- folders


def check_out_dir(out_dir: Path | str, flag: str = "--out") -> None:
    """The output folder can be made and written: not a file, not under a file, writable."""
    path = os.path.abspath(out_dir)
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"{flag} {out_dir}: is a file, not a folder")
    parent = path
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ConfigError(f"{flag} {out_dir}: lies under {parent}, which is a file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {out_dir}: {parent} is not writable")
    chunks = os.path.join(path, CHUNK_DIR)
    if os.path.exists(chunks) and not os.path.isdir(chunks):
        raise ConfigError(f"{flag} {out_dir}: {chunks} is a file, not a folder")


LOCK = ".lock"
_held_locks = []


def _start_time(pid):
    """The process's start time (Linux /proc; None elsewhere): a reused pid differs."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _owner(path):
    """The lock's owner {pid, host, start}, or None if the file is unreadable."""
    try:
        with open(path) as f:
            owner = json.load(f)
        return owner if isinstance(owner, dict) and isinstance(owner.get("pid"), int) else None
    except (OSError, ValueError):
        return None


def _alive(owner):
    if owner.get("host") != platform.node():
        return True  # another host's process cannot be checked from here
    pid = owner["pid"]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    start = _start_time(pid)
    return owner.get("start") is None or start is None or start == owner.get("start")


def _live_owner(path):
    """The owner of a live lock at `path`, or None (no lock, or a stale one)."""
    if not os.path.exists(path):
        return None
    owner = _owner(path)
    if owner is None:  # being written this instant, or garbage
        try:
            young = time.time() - os.path.getmtime(path) < 5.0
        except OSError:
            return None
        return {"pid": "?", "host": "?"} if young else None
    return owner if _alive(owner) else None


def check_unlocked(out_dir: Path | str, flag: str = "--out") -> None:
    """Refuse a folder whose lock is held by a live process (another writer)."""
    owner = _live_owner(os.path.join(out_dir, LOCK))
    if owner is not None:
        raise ConfigError(
            f"{flag} {out_dir}: in use by process {owner['pid']} on "
            f"{owner['host']} (lock {os.path.join(out_dir, LOCK)}); wait for it "
            f"to finish"
        )


def acquire_lock(out_dir: Path | str, flag: str = "--out") -> str:
    """Take `out_dir/.lock` for this process (O_EXCL); a stale lock of a process that is no
    longer running is replaced (one note line); a live one refuses with one line."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, LOCK)
    me = {"pid": os.getpid(), "host": platform.node(), "start": _start_time(os.getpid())}
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            check_unlocked(out_dir, flag)
            owner = _owner(path) or {}
            note(
                f"{path}: stale lock of process {owner.get('pid', '?')} (no longer running) "
                f"replaced"
            )
            try:
                os.remove(path)
            except FileNotFoundError:
                pass
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        _held_locks.append(path)
        return path
    raise ConfigError(f"{flag} {out_dir}: could not take the lock {path}")


def claim_out_dir(out_dir: Path | str, prepare: Callable[[], Any]) -> Any:
    """The single-folder jobs' order (paper, ablation): the folder can be written and is
    not another writer's, then `prepare()` (every other check, nothing compiled), then
    the lock is taken and stale temp files removed. Returns what `prepare` returned."""
    check_out_dir(out_dir)
    check_unlocked(out_dir)
    prepared = prepare()
    acquire_lock(out_dir)
    remove_temp_files(out_dir)
    progress.note(out_dir)
    return prepared


def release_locks() -> None:
    """Remove the locks this process holds (at the end of a command, and at exit)."""
    while _held_locks:
        path = _held_locks.pop()
        owner = _owner(path)
        if owner is not None and owner.get("pid") == os.getpid():
            try:
                os.remove(path)
            except OSError:
                pass


atexit.register(release_locks)


def stop_on_exists(out_dir: Path | str, resume: bool) -> None:
    """Refuse to overwrite a folder that already holds a study unless resuming it."""
    if resume:
        if not os.path.isdir(out_dir):
            why = "no such folder" if not os.path.exists(out_dir) else "not a folder"
            raise ConfigError(f"--resume {out_dir}: {why}")
        return
    # `studies.open_study` writes study.json before a study writes anything of its own
    markers = ("study.json", os.path.join(CHUNK_DIR, INDEX), "summary.json")
    if any(os.path.exists(os.path.join(out_dir, m)) for m in markers):
        raise ConfigError(
            f"--out {out_dir}: already holds a study (pass --resume {out_dir} "
            f"to continue it, or choose another folder)"
        )
