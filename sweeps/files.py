"""The study folders' files: atomic writes (temporary file, fsync, `os.replace`), JSON
and .npz readers that name a damaged file, content fingerprints, the run's versions and
git revision, and the one summary.json shape every command writes."""

import hashlib
import io
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from sweeps.config import ConfigError
from sweeps.devices import is_writer

#: a study folder's layout: the chunk files and their index under CHUNK_DIR
INDEX = "index.json"
CHUNK_DIR = "chunks"

# --------------------------------------------------------------------------- files


def _fsync_dir(path):
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path | str, write: Callable[[Any], Any], mode: str = "wb") -> None:
    """Write `path` through `write(file)` into a temporary file in the same folder, then
    `os.replace` it into place: readers see the old file or the whole new one."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f"{TEMP_PREFIX}{os.getpid()}-{os.path.basename(path)}")
    try:
        with open(tmp, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(folder)


def atomic_write_text(path: Path | str, text: str) -> None:
    atomic_write(path, lambda f: f.write(text), mode="w")


def atomic_write_json(path: Path | str, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def atomic_savez(path: Path | str, arrays: dict) -> str:
    """Save `arrays` as an .npz atomically; returns the file's SHA-256 (for the index)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    atomic_write(path, lambda f: f.write(data))
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path | str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


TEMP_PREFIX = ".tmp-"


def remove_temp_files(out_dir: Path | str) -> list:
    """Remove the temporary files an interrupted write left in `out_dir` and its chunk
    folder (only the folder's lock holder calls this, so none is being written)."""
    removed = []
    for folder in (out_dir, os.path.join(out_dir, CHUNK_DIR)):
        try:
            names = os.listdir(folder)
        except OSError:
            continue
        for name in names:
            if name.startswith(TEMP_PREFIX):
                try:
                    os.remove(os.path.join(folder, name))
                    removed.append(name)
                except OSError:
                    pass
    if removed:
        note(
            f"removed {len(removed)} leftover temporary file(s) of an interrupted write "
            f"in {out_dir} ({', '.join(sorted(removed)[:3])})"
        )
    return removed


def note(line: str) -> None:
    """One line on stderr about the folder (a damaged file recomputed, a stale lock)."""
    if is_writer():
        print(f"note: {line}", file=sys.stderr)


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def read_json(path: Path | str) -> Any:
    with open(path) as f:
        return json.load(f)


def read_json_checked(path: Path | str, what: str) -> dict[str, Any]:
    """A JSON object from a study folder; a damaged file is one line naming it."""
    try:
        with open(path) as f:
            obj = json.load(f)
    except (ValueError, UnicodeDecodeError):
        raise ConfigError(f"{what} {path}: damaged (not valid JSON)") from None
    except OSError as exc:
        raise ConfigError(f"{what} {path}: cannot be read ({exc.strerror})") from None
    if not isinstance(obj, dict):
        raise ConfigError(f"{what} {path}: damaged (not a JSON object)")
    return obj


def load_npz(path: Path | str) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def fingerprint(obj: Any) -> str:
    """A stable hash of a JSON-able object (the resolved config of a study)."""
    text = json.dumps(obj, sort_keys=True, default=_json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- run info


def _git_revision(here=None):
    """{commit, dirty} of the checkout at `here` (default: this package's), None outside one."""
    here = here or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10
        )
        if rev.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return {"commit": rev.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return None


def _version(module):
    try:
        from importlib import metadata

        return metadata.version(module)
    except Exception:  # noqa: BLE001 - not installed as a distribution
        mod = sys.modules.get(module)
        return getattr(mod, "__version__", None)


def run_info() -> dict:
    """Versions, git revision, devices and processes of this run (for summary.json)."""
    import jaxlib

    return {
        "python": platform.python_version(),
        "versions": {
            "jax": jax.__version__,
            "jaxlib": jaxlib.__version__,
            "numpy": np.__version__,
            "optax": _version("optax"),
            "gcjax": _version("gcjax"),
        },
        "git": _git_revision(),
        "devices": [str(d) for d in jax.devices()],
        "platform": jax.devices()[0].platform,
        "process_count": jax.process_count(),
        "process_index": jax.process_index(),
        "x64": bool(jax.config.jax_enable_x64),
        "host": platform.node(),
    }


def study_id(command: str, cfg: dict[str, Any], **options: Any) -> str:
    """A study's identity: its command, config and the command-line options that change
    what it computes (where it writes and whether it plots are not part of it)."""
    return fingerprint(
        {"command": command, **options, "config": {k: v for k, v in cfg.items() if k != "output"}}
    )


def write_study_record(
    out_dir: Path | str, command: str, cfg: dict[str, Any], **options: Any
) -> str:
    """config.json (the resolved config) and study.json (command, options, study id), the
    first files of every study's folder; returns the study id."""
    sid = study_id(command, cfg, **options)
    atomic_write_json(os.path.join(out_dir, "config.json"), cfg)
    atomic_write_json(
        os.path.join(out_dir, "study.json"), {"command": command, **options, "study_id": sid}
    )
    return sid


def summary(
    command: str,
    cfg: dict[str, Any],
    results: dict[str, Any],
    timings: dict[str, Any],
    traces: dict[str, int],
    **run: Any,
) -> dict[str, Any]:
    """The summary.json of every command: `results` (what was computed) and `run` (the
    command, its config, `run_info`, wall and compile times, trace counts, and `run`'s
    extra keys)."""
    return {
        "results": results,
        "run": {
            "command": command,
            "config": cfg,
            **run_info(),
            "timings_s": timings,
            "traces": traces,
            **run,
        },
    }
