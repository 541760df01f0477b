"""A fork server for tests/mutate.py: one long-lived process per worker folder.

It imports the third-party stack once (never a module of the project, which a mutant
changes), then forks one child per request; the child runs pytest in the folder with
the request's environment and exits with pytest's code. Each mutant is spared the
interpreter's start and those imports (about a third of a kill's time). JAX reads its
environment on import, so the server starts with the environment every request has.

Protocol: one JSON line per request on stdin ({"cwd", "args", "env", "timeout", "out"}:
pytest's arguments, its stdout and stderr go to the file `out`), one JSON line per
reply on stdout ({"rc": code or "timeout"}).
"""

import importlib
import json
import os
import signal
import subprocess
import sys
import time

PRELOAD = ("numpy", "jax", "jax.numpy", "chex", "optax", "pytest", "xdist")


def _child(req):
    os.setsid()  # its own group: a timeout kills what it started too
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    sys.path[:0] = [p for p in req["env"].get("PYTHONPATH", "").split(os.pathsep) if p]
    fd = os.open(req["out"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    import pytest

    try:
        rc = int(pytest.main(req["args"]))
    except BaseException:  # anything pytest lets escape is a failed run
        rc = 3
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def _wait(pid, timeout):
    """The child's exit code, or "timeout" after killing its group."""
    end = None if timeout is None else time.monotonic() + timeout
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        if end is not None and time.monotonic() > end:
            os.killpg(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return "timeout"
        time.sleep(0.02)


def serve():
    sys.dont_write_bytecode = True
    sys.path.pop(0)  # this file's folder: the original tree's tests/
    for name in PRELOAD:
        importlib.import_module(name)
    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _child(req)
        sys.stdout.write(json.dumps({"rc": _wait(pid, req["timeout"])}) + "\n")
        sys.stdout.flush()


class Server:
    """The client side: `run(cwd, args, env, timeout, out)` -> pytest's code or
    "timeout". Requests to one server run one at a time."""

    def __init__(self, env):
        self.proc = subprocess.Popen(
            [sys.executable, __file__],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd="/",
        )

    def run(self, cwd, args, env, timeout, out):
        req = dict(cwd=str(cwd), args=list(args), env=dict(env), timeout=timeout, out=str(out))
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        reply = self.proc.stdout.readline()
        if not reply:
            raise RuntimeError(f"the fork server stopped (rc {self.proc.poll()})")
        return json.loads(reply)["rc"]

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


if __name__ == "__main__":
    serve()
