"""Execution machinery of the batch studies: chunks, atomic files, resume, progress, sharding.

A study is one flat batch of independent runs (rows). `run_chunks` cuts it into
chunks of a fixed number of rows, runs each through ONE compiled function (the
last chunk is padded, the padding dropped), writes each chunk's results atomically
(temporary file, then `os.replace`) and records it in an index, so a study killed at
any moment resumes where it stopped: a chunk is either in the index with its file
complete, or it is computed again (deterministically, so nothing differs and
nothing is counted twice).

Long horizons are split in time as well (`TimeSplit`, `run_chunks(time_segments=S)`):
each chunk of rows runs S segments of its horizon, and after each one the loop's
carry and the segment's records go to a file and the index, so a kill inside a
chunk loses at most one segment (docs/scaling.md).

The rows of a chunk are placed on a `jax.sharding.Mesh` of every visible device
(`NamedSharding(mesh, P("batch"))`); shared inputs are replicated. Across hosts,
`jax.distributed.initialize` makes the same program run on every process: each host
builds the same inputs from the same config, the global arrays are assembled from
them, and process 0 writes the files (docs/scaling.md).
"""
import atexit
import hashlib
import io
import json
import math
import os
import platform
import subprocess
import sys
import time
from typing import Any, Callable, NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from sweeps.config import ConfigError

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


def atomic_write(path, write: Callable[[Any], None], mode="wb"):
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


def atomic_write_text(path, text):
    atomic_write(path, lambda f: f.write(text), mode="w")


def atomic_write_json(path, obj):
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def atomic_savez(path, arrays: dict) -> str:
    """Save `arrays` as an .npz atomically; returns the file's SHA-256 (for the index)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    atomic_write(path, lambda f: f.write(data))
    return hashlib.sha256(data).hexdigest()


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


TEMP_PREFIX = ".tmp-"


def remove_temp_files(out_dir) -> list:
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
        note(f"removed {len(removed)} leftover temporary file(s) of an interrupted write "
             f"in {out_dir} ({', '.join(sorted(removed)[:3])})")
    return removed


def note(line):
    """One line on stderr about the folder (a damaged file recomputed, a stale lock)."""
    if is_writer():
        print(f"note: {line}", file=sys.stderr)


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def read_json(path):
    with open(path) as f:
        return json.load(f)


def read_json_checked(path, what):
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


def load_npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def fingerprint(obj) -> str:
    """A stable hash of a JSON-able object (the resolved config of a study)."""
    text = json.dumps(obj, sort_keys=True, default=_json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- devices


def add_distributed_arguments(parser):
    g = parser.add_argument_group("multi-host (docs/scaling.md)")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize before anything runs")
    g.add_argument("--coordinator", default=None,
                   help="coordinator host:port (default: $JAX_COORDINATOR_ADDRESS, or auto-detect)")
    g.add_argument("--num-processes", type=int, default=None,
                   help="number of processes (default: $JAX_NUM_PROCESSES, or auto-detect)")
    g.add_argument("--process-id", type=int, default=None,
                   help="this process's id (default: $JAX_PROCESS_ID, or auto-detect)")


def _env_int(name):
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return None
    try:
        return int(raw)
    except ValueError:
        raise ConfigError(f"environment {name} = {raw!r}: must be an integer") from None


def initialize_distributed(args):
    """`jax.distributed.initialize` from flags, then the usual environment variables; what is
    still unset is left to JAX's cluster auto-detection (SLURM, Open MPI, ...)."""
    if not getattr(args, "distributed", False):
        return
    kw = {}
    coord = args.coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    nproc = args.num_processes if args.num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    pid = args.process_id if args.process_id is not None else _env_int("JAX_PROCESS_ID")
    if coord:
        kw["coordinator_address"] = coord
    if nproc is not None:
        kw["num_processes"] = nproc
    if pid is not None:
        kw["process_id"] = pid
    jax.distributed.initialize(**kw)


def is_writer() -> bool:
    """Only process 0 writes files (every process computes)."""
    return jax.process_index() == 0


def batch_mesh() -> Mesh:
    """A 1-D mesh with axis "batch" over every device of every process."""
    return Mesh(np.asarray(jax.devices()), ("batch",))


def to_global(x, sharding):
    """A host array (the same on every process) as a global array with `sharding`."""
    x = np.asarray(x)
    if jax.process_count() == 1:
        return jax.device_put(x, sharding)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def to_host(tree):
    """Fetch a (possibly multi-process) result to host numpy on every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return jax.tree_util.tree_map(np.asarray,
                                      multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


# --------------------------------------------------------------------------- run info


def _git_revision(here=None):
    """{commit, dirty} of the checkout at `here` (default: this package's), None outside one."""
    here = here or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=10)
        if rev.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, capture_output=True, text=True, timeout=10)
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
        "versions": {"jax": jax.__version__, "jaxlib": jaxlib.__version__,
                     "numpy": np.__version__, "optax": _version("optax"),
                     "gcjax": _version("gcjax")},
        "git": _git_revision(),
        "devices": [str(d) for d in jax.devices()],
        "platform": jax.devices()[0].platform,
        "process_count": jax.process_count(),
        "process_index": jax.process_index(),
        "x64": bool(jax.config.jax_enable_x64),
        "host": platform.node(),
    }


def summary(command, cfg, results, timings, traces, **run):
    """The summary.json of every command: `results` (what was computed) and `run` (the
    command, its config, `run_info`, wall and compile times, trace counts, and `run`'s
    extra keys)."""
    return {"results": results,
            "run": {"command": command, "config": cfg, **run_info(), "timings_s": timings,
                    "traces": traces, **run}}


# --------------------------------------------------------------------------- tracing


class TraceCounter:
    """Counts how often a function is traced (each trace is one compile of a jitted fn)."""

    def __init__(self):
        self.count = 0

    def wrap(self, fn):
        def traced(*args):
            self.count += 1
            return fn(*args)
        return traced

    def check(self, name, limit=1):
        if self.count > limit:
            raise RuntimeError(f"{name} was traced {self.count} times (at most {limit} allowed)")


def compile_once(fn, example_args, in_shardings, out_shardings, name="fn"):
    """Trace and compile `fn` ahead of time for `example_args` (arrays or ShapeDtypeStructs).

    Returns (compiled, counter, seconds). The compiled object never retraces; the
    counter proves it (its count is 1 after this call).
    """
    counter = TraceCounter()
    jitted = jax.jit(counter.wrap(fn), in_shardings=in_shardings, out_shardings=out_shardings)
    t0 = time.perf_counter()
    compiled = jitted.lower(*example_args).compile()
    seconds = time.perf_counter() - t0
    counter.check(name)
    return compiled, counter, seconds


def memory_bytes(compiled) -> dict:
    """XLA's memory analysis of a compiled function, bytes (per device): arguments,
    outputs, temporaries; empty where the backend does not report it."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return {}
    if m is None:
        return {}
    return {"argument": int(m.argument_size_in_bytes), "output": int(m.output_size_in_bytes),
            "temp": int(m.temp_size_in_bytes)}


def abstract(tree, sharding):
    """ShapeDtypeStructs of `tree`'s leaves with `sharding`."""
    return jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype, sharding=sharding), tree)


# --------------------------------------------------------------------------- chunks


def rows(tree, start, stop):
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[start:stop], tree)


def pad_rows(tree, n):
    """Pad the leading axis to `n` rows by repeating the last row (valid values, dropped later)."""
    def pad(x):
        x = np.asarray(x)
        extra = n - x.shape[0]
        if extra <= 0:
            return x
        return np.concatenate([x, np.repeat(x[-1:], extra, axis=0)], axis=0)
    return jax.tree_util.tree_map(pad, tree)


def n_rows_of(tree) -> int:
    sizes = {np.shape(x)[0] for x in jax.tree_util.tree_leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"batch leaves have different leading sizes {sorted(sizes)}")
    return sizes.pop()


def _chunk_name(i):
    return f"chunk_{i:05d}.npz"


def _chunk_path(out_dir, i):
    return os.path.join(out_dir, CHUNK_DIR, _chunk_name(i))


_HINTS = {"chunk_rows": "chunk_rows = chunk_size x devices",
          "n_segments": "n_segments = horizon / execution.time_chunk"}


def _read_index(out_dir, expect):
    """The index of a previous run of this study (checked against `expect`), or None.

    A damaged index (not JSON) is reported and ignored: every chunk is recomputed.
    """
    path = os.path.join(out_dir, CHUNK_DIR, INDEX)
    if not os.path.exists(path):
        return None
    try:
        index = read_json_checked(path, "index")
        if not isinstance(index.get("done", []), list):
            raise ConfigError("done is not a list")
    except ConfigError:
        note(f"{os.path.join(CHUNK_DIR, INDEX)} in {out_dir}: damaged (not a valid index); "
             f"recomputing every chunk")
        return None
    for key, value in expect.items():
        # an index written before time segments existed ran whole horizons
        found = index.get(key, 1 if key == "n_segments" else None)
        if found != value:
            hint = f"{_HINTS[key]}; " if key in _HINTS else ""
            raise ConfigError(f"--resume {out_dir}: the study there has {key} = "
                              f"{found!r}, this one {value!r} ({hint}use a new --out)")
    return index


def _damage(path, digest):
    """Why a kept file cannot be used (missing, checksum mismatch, unreadable), or None."""
    if not os.path.exists(path):
        return "missing"
    if digest is not None:
        try:
            ok = sha256_file(path) == digest
        except OSError:
            ok = False
        return None if ok else "damaged (checksum mismatch)"
    try:               # an index without checksums: the file must at least load
        load_npz(path)
    except Exception:  # noqa: BLE001 - BadZipFile, EOFError, ValueError, OSError, ...
        return "damaged (unreadable)"
    return None


def _kept(out_dir, index, name, path):
    """Whether an indexed file is intact; a bad one is named in one line (recomputed)."""
    why = _damage(path, ((index or {}).get("sha256") or {}).get(name))
    if why is not None:
        note(f"{os.path.join(CHUNK_DIR, name)} in {out_dir}: {why}; recomputing it")
    return why is None


def _done_chunks(out_dir, index):
    """The indexed chunks whose files are intact."""
    done = set()
    for i in (index or {}).get("done", []):
        if isinstance(i, int) and _kept(out_dir, index, _chunk_name(i), _chunk_path(out_dir, i)):
            done.add(i)
    return done


def _write_index(out_dir, expect, done, segments=None, sums=None):
    extra = {"segments": {str(k): v for k, v in sorted(segments.items())}} if segments else {}
    atomic_write_json(os.path.join(out_dir, CHUNK_DIR, INDEX),
                      {**expect, "done": sorted(done), **extra,
                       "sha256": dict(sorted((sums or {}).items()))})


class _Progress:
    """What a study has kept so far, for the one line printed on Ctrl-C."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.out_dir, self.done, self.total, self.unit = None, None, None, "chunks"

    def note(self, out_dir=None, done=None, total=None, unit=None):
        if out_dir is not None:
            self.out_dir = out_dir
        if total is not None:
            self.done, self.total = done, total
        if unit is not None:
            self.unit = unit

    def interrupted_line(self):
        if self.out_dir is None:
            return "interrupted; nothing kept"
        if self.total is None:
            return f"interrupted; nothing computed kept yet; resume with --resume {self.out_dir}"
        return (f"interrupted; {self.done} of {self.total} {self.unit} kept; resume with "
                f"--resume {self.out_dir}")


progress = _Progress()


# --------------------------------------------------------------------------- folders


def check_out_dir(out_dir, flag="--out"):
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
        return True                   # another host's process cannot be checked from here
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
    if owner is None:                 # being written this instant, or garbage
        try:
            young = time.time() - os.path.getmtime(path) < 5.0
        except OSError:
            return None
        return {"pid": "?", "host": "?"} if young else None
    return owner if _alive(owner) else None


def check_unlocked(out_dir, flag="--out"):
    """Refuse a folder whose lock is held by a live process (another writer)."""
    owner = _live_owner(os.path.join(out_dir, LOCK))
    if owner is not None:
        raise ConfigError(f"{flag} {out_dir}: in use by process {owner['pid']} on "
                          f"{owner['host']} (lock {os.path.join(out_dir, LOCK)}); wait for it "
                          f"to finish")


def acquire_lock(out_dir, flag="--out"):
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
            note(f"{path}: stale lock of process {owner.get('pid', '?')} (no longer running) "
                 f"replaced")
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


def claim_out_dir(out_dir, prepare):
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


def release_locks():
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


class TimeSplit(NamedTuple):
    """A chunk function cut at the closed loop's carry, so a chunk can run its horizon in
    segments. Chunk-level functions (every leaf with the chunk's rows leading):

    start(batch, shared) -> carry
    advance(carry, batch, shared, n_blocks) -> (carry, records [rows, n_blocks, ...])
      (n_blocks static: recorded blocks of the loop run by this call)
    finish(carry, records, batch, shared) -> dict of results (records of the whole horizon)
    n_blocks: recorded blocks of the whole horizon.
    """

    start: Callable
    advance: Callable
    finish: Callable
    n_blocks: int


def check_segments(split: TimeSplit, time_segments) -> int:
    if (isinstance(time_segments, bool) or not isinstance(time_segments, int)
            or time_segments < 1 or split.n_blocks % time_segments):
        raise ConfigError(f"time segments = {time_segments!r}: must be a whole divisor of the "
                          f"{split.n_blocks} recorded blocks of the horizon")
    return time_segments


def _layout(batch, chunk_size):
    """(rows, devices, rows per device, rows per chunk, chunks) of a batch."""
    n = n_rows_of(batch)
    chunk_size = int(chunk_size)
    if chunk_size < 1:
        raise ConfigError(f"config key execution.chunk_size = {chunk_size}: must be >= 1")
    n_dev = jax.device_count()
    per_device = min(chunk_size, n)
    chunk_rows = per_device * n_dev
    return n, n_dev, per_device, chunk_rows, int(math.ceil(n / chunk_rows))


def run_chunks(fn, batch, *, out_dir, chunk_size, study_id, shared=None, quiet=False,
               desc="chunks", chunk_delay=0.0, time_segments=1, segment_delay=0.0):
    """Run `fn(batch_rows, shared) -> dict[str, array]` over `batch` in fixed-size chunks.

    fn: a chunk function, or a `TimeSplit` (compiled as its three stages); with
      `time_segments = S > 1` (a split only) each chunk runs its horizon in S segments,
      every one saved (carry and records) before the next, and a resumed chunk
      continues from its last saved segment.

    batch: pytree of host arrays with a common leading axis of N rows. shared: a pytree
      passed whole (replicated) to every chunk.
    chunk_size: rows per DEVICE in a chunk (fixed, so one compile); a chunk holds
      `chunk_size x device count` rows, the last one padded (the padding dropped).
      Every device thus runs the same shape with each row at the same position
      whatever the device count, which keeps results identical element for element
      (XLA's vectorised code can round differently at another batch shape).
    out_dir: chunk files and the index go to `out_dir/chunks/`; chunks already in the
      index of a study with the same `study_id` are skipped (resume).
    Returns (results: dict of host arrays with N rows, info: dict of counts and times;
    info["traces_by_fn"] counts the traces of each compiled function).
    """
    t_start = time.perf_counter()
    if isinstance(fn, TimeSplit):
        # S = 1 runs the same three compiled functions as S > 1: XLA compiles the loop
        # inside one program differently (float32 results then differ in the last bits),
        # so only this makes a segmented study equal to an unsegmented one bit for bit.
        return _run_segmented(fn, batch, out_dir=out_dir, chunk_size=chunk_size,
                              study_id=study_id, shared=shared, quiet=quiet, desc=desc,
                              segments=check_segments(fn, time_segments),
                              segment_delay=segment_delay, chunk_delay=chunk_delay,
                              t_start=t_start)
    if time_segments != 1:
        raise ValueError("time_segments > 1 needs a TimeSplit chunk function")
    n, n_dev, per_device, chunk_rows, n_chunks = _layout(batch, chunk_size)
    expect = {"study_id": study_id, "n_rows": n, "chunk_rows": chunk_rows, "n_chunks": n_chunks,
              "n_segments": 1}
    index = _read_index(out_dir, expect)
    done = _done_chunks(out_dir, index)
    sums = {_chunk_name(i): ((index or {}).get("sha256") or {}).get(_chunk_name(i))
            for i in done}
    sums = {k: v for k, v in sums.items() if v}
    todo = [i for i in range(n_chunks) if i not in done]
    progress.note(out_dir, len(done), n_chunks, "chunks")

    mesh = batch_mesh()
    row_sh = NamedSharding(mesh, PartitionSpec("batch"))
    rep_sh = NamedSharding(mesh, PartitionSpec())
    info = {"n_rows": n, "rows_per_device": per_device, "chunk_rows": chunk_rows,
            "n_chunks": n_chunks, "n_segments": 1,
            "chunks_done_before": len(done), "chunks_run": 0, "n_devices": n_dev,
            "traces": 0, "traces_by_fn": {"chunk_fn": 0}, "compile_s": 0.0, "run_s": 0.0}
    if todo:
        example = pad_rows(rows(batch, 0, chunk_rows), chunk_rows)
        compiled, counter, info["compile_s"] = compile_once(
            fn, (abstract(example, row_sh), abstract(shared, rep_sh)), (row_sh, rep_sh), row_sh,
            name=desc)
        info["memory_bytes"] = {"chunk_fn": memory_bytes(compiled)}
        shared_dev = jax.tree_util.tree_map(lambda x: to_global(x, rep_sh), shared)
        os.makedirs(os.path.join(out_dir, CHUNK_DIR), exist_ok=True)
        from tqdm import tqdm
        bar = tqdm(total=n_chunks, initial=len(done), desc=desc, unit="chunk",
                   disable=quiet or not is_writer(), file=sys.stderr, dynamic_ncols=True)
        t_run = time.perf_counter()
        for i in todo:
            lo, hi = i * chunk_rows, min((i + 1) * chunk_rows, n)
            part = pad_rows(rows(batch, lo, hi), chunk_rows)
            part = jax.tree_util.tree_map(lambda x: to_global(x, row_sh), part)
            out = to_host(compiled(part, shared_dev))
            out = {k: v[: hi - lo] for k, v in out.items()}
            if is_writer():
                sums[_chunk_name(i)] = atomic_savez(_chunk_path(out_dir, i), out)
                done.add(i)
                _write_index(out_dir, expect, done, sums=sums)
            info["chunks_run"] += 1
            progress.note(out_dir, len(done), n_chunks, "chunks")
            rate = info["chunks_run"] * chunk_rows / max(time.perf_counter() - t_run, 1e-9)
            bar.set_postfix(runs_per_s=f"{rate:.3g}")
            bar.update(1)
            if chunk_delay:
                time.sleep(chunk_delay)
        bar.close()
        info["run_s"] = time.perf_counter() - t_run
        counter.check(desc)
        info["traces"] = counter.count
        info["traces_by_fn"] = {"chunk_fn": counter.count}
    return _gather(out_dir, n_chunks, info, t_start)


def _gather(out_dir, n_chunks, info, t_start):
    """Every chunk's results from its file, concatenated (after every process is done)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices("sweeps chunks written")
    parts = [load_npz(_chunk_path(out_dir, i)) for i in range(n_chunks)]
    results = {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}
    info["wall_s"] = time.perf_counter() - t_start
    return results, info


# --------------------------------------------------------------------------- time segments


def _segment_path(out_dir, i, j):
    return os.path.join(out_dir, CHUNK_DIR, _segment_name(i, j))


def _save_segment(path, carry, records) -> str:
    """The carry after a segment and that segment's records, as flat numbered leaves."""
    arrays = {f"c{k:04d}": x for k, x in enumerate(jax.tree_util.tree_leaves(carry))}
    arrays.update({f"r{k:04d}": x for k, x in enumerate(jax.tree_util.tree_leaves(records))})
    return atomic_savez(path, arrays)


def _load_segment(path, carry_def, records_def):
    z = load_npz(path)
    carry = [z[f"c{k:04d}"] for k in range(carry_def.num_leaves)]
    records = [z[f"r{k:04d}"] for k in range(records_def.num_leaves)]
    return (jax.tree_util.tree_unflatten(carry_def, carry),
            jax.tree_util.tree_unflatten(records_def, records))


def _segment_name(i, j):
    return f"chunk_{i:05d}.seg_{j:04d}.npz"


def _segments_on_disk(out_dir, index, i):
    """How many leading segments of chunk i are indexed and have an intact file."""
    try:
        k = int(((index or {}).get("segments") or {}).get(str(i), 0))
    except (TypeError, ValueError):
        k = 0
    for j in range(k):
        if not _kept(out_dir, index, _segment_name(i, j), _segment_path(out_dir, i, j)):
            return j
    return k


def _concat_time(parts):
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *parts)


def _run_segmented(split: TimeSplit, batch, *, out_dir, chunk_size, study_id, shared, quiet,
                   desc, segments, segment_delay, chunk_delay, t_start):
    """`run_chunks` with every chunk's horizon in `segments` saved segments.

    Three compiled functions, each traced once: start, advance (one segment's blocks),
    finish (the whole records). The carry stays on the devices from segment to segment;
    each segment's carry and records are fetched, written (atomically) and indexed
    before the next starts, so a resumed chunk continues where it stopped.
    """
    n, n_dev, per_device, chunk_rows, n_chunks = _layout(batch, chunk_size)
    seg_blocks = split.n_blocks // segments
    expect = {"study_id": study_id, "n_rows": n, "chunk_rows": chunk_rows, "n_chunks": n_chunks,
              "n_segments": segments}
    index = _read_index(out_dir, expect)
    done = _done_chunks(out_dir, index)
    seg_done = {i: _segments_on_disk(out_dir, index, i) for i in range(n_chunks) if i not in done}
    seg_done = {i: k for i, k in seg_done.items() if k}
    old = (index or {}).get("sha256") or {}
    sums = {_chunk_name(i): old.get(_chunk_name(i)) for i in done}
    sums.update({_segment_name(i, j): old.get(_segment_name(i, j))
                 for i, k in seg_done.items() for j in range(k)})
    sums = {name: v for name, v in sums.items() if v}
    todo = [i for i in range(n_chunks) if i not in done]
    progress.note(out_dir, len(done), n_chunks, "chunks")

    mesh = batch_mesh()
    row_sh = NamedSharding(mesh, PartitionSpec("batch"))
    rep_sh = NamedSharding(mesh, PartitionSpec())
    seg_before = len(done) * segments + sum(seg_done.values())
    info = {"n_rows": n, "rows_per_device": per_device, "chunk_rows": chunk_rows,
            "n_chunks": n_chunks, "n_segments": segments, "blocks_per_segment": seg_blocks,
            "chunks_done_before": len(done), "chunks_run": 0,
            "segments_done_before": seg_before, "segments_run": 0, "n_devices": n_dev,
            "traces": 0, "traces_by_fn": {"start": 0, "advance": 0, "finish": 0},
            "compile_s": 0.0, "run_s": 0.0}
    if todo:
        example = abstract(pad_rows(rows(batch, 0, chunk_rows), chunk_rows), row_sh)
        shared_abs = abstract(shared, rep_sh)

        def advance(carry, b, sh):
            return split.advance(carry, b, sh, seg_blocks)

        carry_shape = jax.eval_shape(split.start, example, shared_abs)
        rec_shape = jax.eval_shape(advance, carry_shape, example, shared_abs)[1]
        carry_abs = jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=row_sh), carry_shape)
        full_abs = jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct((a.shape[0], a.shape[1] * segments) + a.shape[2:],
                                           a.dtype, sharding=row_sh), rec_shape)
        compiled, counters = {}, {}
        for name, f, args, in_sh in (
                ("start", split.start, (example, shared_abs), (row_sh, rep_sh)),
                ("advance", advance, (carry_abs, example, shared_abs), (row_sh, row_sh, rep_sh)),
                ("finish", split.finish, (carry_abs, full_abs, example, shared_abs),
                 (row_sh, row_sh, row_sh, rep_sh))):
            compiled[name], counters[name], secs = compile_once(f, args, in_sh, row_sh,
                                                                name=f"{desc}.{name}")
            info["compile_s"] += secs
        info["memory_bytes"] = {name: memory_bytes(c) for name, c in compiled.items()}
        carry_def = jax.tree_util.tree_structure(carry_shape)
        rec_def = jax.tree_util.tree_structure(rec_shape)
        shared_dev = jax.tree_util.tree_map(lambda x: to_global(x, rep_sh), shared)
        os.makedirs(os.path.join(out_dir, CHUNK_DIR), exist_ok=True)
        from tqdm import tqdm
        bar = tqdm(total=n_chunks * segments, initial=seg_before, desc=desc, unit="seg",
                   disable=quiet or not is_writer(), file=sys.stderr, dynamic_ncols=True)
        def put(tree):
            return jax.tree_util.tree_map(lambda x: to_global(x, row_sh), tree)

        t_run = time.perf_counter()
        for i in todo:
            lo, hi = i * chunk_rows, min((i + 1) * chunk_rows, n)
            part = put(pad_rows(rows(batch, lo, hi), chunk_rows))
            k = seg_done.get(i, 0)
            records = [_load_segment(_segment_path(out_dir, i, j), carry_def, rec_def)[1]
                       for j in range(k)]
            if k:
                carry = put(_load_segment(_segment_path(out_dir, i, k - 1), carry_def,
                                          rec_def)[0])
            else:
                carry = compiled["start"](part, shared_dev)
            for j in range(k, segments):
                carry, rec = compiled["advance"](carry, part, shared_dev)
                host_carry, rec = to_host((carry, rec))
                records.append(rec)
                if is_writer() and segments > 1:   # one segment: the chunk file follows
                    sums[_segment_name(i, j)] = _save_segment(_segment_path(out_dir, i, j),
                                                              host_carry, rec)
                    seg_done[i] = j + 1
                    _write_index(out_dir, expect, done, seg_done, sums)
                info["segments_run"] += 1
                elapsed = max(time.perf_counter() - t_run, 1e-9)
                rate = info["segments_run"] * chunk_rows / segments / elapsed
                bar.set_postfix(runs_per_s=f"{rate:.3g}")
                bar.update(1)
                if segment_delay:
                    time.sleep(segment_delay)
            out = to_host(compiled["finish"](carry, put(_concat_time(records)), part,
                                             shared_dev))
            out = {key: v[: hi - lo] for key, v in out.items()}
            if is_writer():
                sums[_chunk_name(i)] = atomic_savez(_chunk_path(out_dir, i), out)
                done.add(i)
                seg_done.pop(i, None)
                for j in range(segments):
                    sums.pop(_segment_name(i, j), None)
                _write_index(out_dir, expect, done, seg_done, sums)
                for j in range(segments):   # the chunk file now holds what they fed
                    try:
                        os.remove(_segment_path(out_dir, i, j))
                    except FileNotFoundError:
                        pass
            info["chunks_run"] += 1
            progress.note(out_dir, len(done), n_chunks, "chunks")
            if chunk_delay:
                time.sleep(chunk_delay)
        bar.close()
        info["run_s"] = time.perf_counter() - t_run
        for name, c in counters.items():
            c.check(f"{desc}.{name}")
            info["traces_by_fn"][name] = c.count
        info["traces"] = max(c.count for c in counters.values())
    return _gather(out_dir, n_chunks, info, t_start)


def stop_on_exists(out_dir, resume):
    """Refuse to overwrite a folder that already holds a study unless resuming it."""
    if resume:
        if not os.path.isdir(out_dir):
            why = "no such folder" if not os.path.exists(out_dir) else "not a folder"
            raise ConfigError(f"--resume {out_dir}: {why}")
        return
    markers = (os.path.join(CHUNK_DIR, INDEX), "summary.json", "tune_state.npz", "ts_params.npz")
    if any(os.path.exists(os.path.join(out_dir, m)) for m in markers):
        raise ConfigError(f"--out {out_dir}: already holds a study (pass --resume {out_dir} "
                          f"to continue it, or choose another folder)")


__all__ = ["atomic_write", "atomic_write_text", "atomic_write_json", "atomic_savez", "read_json",
           "read_json_checked", "sha256_file", "remove_temp_files", "note", "progress",
           "check_out_dir", "check_unlocked", "acquire_lock", "claim_out_dir", "release_locks",
           "load_npz", "fingerprint", "add_distributed_arguments", "initialize_distributed",
           "is_writer", "batch_mesh", "to_global", "to_host", "run_info", "TraceCounter",
           "compile_once", "memory_bytes", "abstract", "rows", "pad_rows", "n_rows_of",
           "TimeSplit", "check_segments", "run_chunks", "stop_on_exists"]
