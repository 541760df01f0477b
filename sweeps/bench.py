"""`python -m sweeps bench`: throughput, compile time and memory, against the NumPy reference.

Workloads (the matrix is `matrix(quick)`; docs/performance.md says which and why):
  update          the G-controller `update` alone, vmapped over a batch, in one `lax.scan`
                  over a scripted error signal (shared by every trajectory, scaled per
                  trajectory so no two are alike); its `buckets` rows run the batch in
                  capacity buckets up to the configured capacity (gcjax.capacity), the
                  timed call including any bucket that overflowed;
  fwmav_averaged, fwmav_resolved, hexacopter_loops
                  the closed loop `loop.build_simulate` on the paper's references and gust
                  (configs/paper_PLANT.toml when present), tiled to the batch size;
  reference       the list-based NumPy `RefController` (gcjax/numpy_reference.py) on the
                  same scripted signal (update) or in the same closed loop, stepped by a plain
                  Python loop whose environment is ONE jitted single-trajectory step (reference
                  signal, sensor noise, actuator, wind, RK4 plant step): that is exactly what
                  the baseline includes, dispatch and host transfers too;
  grad            the gradient of the batch-mean closed-loop RMSE w.r.t. `alpha_init` in
                  forward mode (gcjax.autodiff, the row's time) and in reverse mode through
                  `build_simulate(checkpoint=True)`, each as a multiple of the forward run;
  numba           the Numba port of the reference (sweeps/numba_peer.py, the `bench` extra),
                  float64: one trajectory (as the reference row) and the `update` batch
                  (same signal, scales and steps as the JAX row) with `prange` at 1 and 2
                  threads; skipped where numba is not installed.

Throughput is trajectory-steps per second (batch x steps / median wall time). FLOPs are
XLA's cost analysis of the compiled program, which counts a loop body once: one step
(plus the one-off init). Peak memory is XLA's buffer assignment for the program.

This module is the command: the run over the matrix, the rows, their ratios and the
table. The workloads are in sweeps/bench_workloads.py, the NumPy and Numba peers in
sweeps/bench_peers.py, the timing and XLA cost helpers in sweeps/bench_timing.py.
"""

import argparse
import math
import os
import time
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from sweeps.bench_peers import (
    NUMBA_THREADS,
    bench_numba,
    bench_reference_loop,
    bench_reference_update,
    numba_module,
)
from sweeps.bench_timing import machine_peak
from sweeps.bench_workloads import (
    LOOP_GROUPS,
    Workload,
    bench_grad,
    bench_loop,
    bench_update,
    default_steps,
    matrix,
)
from sweeps.study import Study

GROUPS = (
    "update",
    "fwmav_averaged",
    "fwmav_resolved",
    "hexacopter_loops",
    "reference",
    "grad",
    "numba",
)


def _load():
    """The 1-minute load average, beside every row: load changes throughput 2-4x."""
    return round(os.getloadavg()[0], 2)


# ------------------------------------------------------------------ the run
def _row(w, steps, m, peak):
    """One table row: the workload, its measurement `m` and the throughputs and FLOP share
    derived from it (`peak`: machine_peak())."""
    dtype = "float64" if w.group in ("reference", "numba") else str(jnp.asarray(0.0).dtype)
    batch = max(w.batch, 1)
    tps = batch * steps / m["run_s"]
    row = dict(
        group=w.group,
        batch=w.batch,
        capacity=w.capacity,
        g_mode=w.g_mode,
        buckets=w.buckets,
        devices=(
            jax.device_count()
            if w.group in ("update", *LOOP_GROUPS) and w.batch % jax.device_count() == 0
            else 1
        ),
        steps=steps,
        dtype=dtype,
        traj_steps_per_s=tps,
        cpu_traj_steps_per_s=batch * steps / m["run_cpu_s"],
        best_traj_steps_per_s=batch * steps / min(m["runs_s"]),
        us_per_traj_step=1e6 / tps,
        load_1m=_load(),
        **m,
    )
    flops = m.get("flops")
    if flops is not None and np.isfinite(flops):
        per = flops * row["devices"] / batch  # XLA costs one device's share
        pk = peak["peak_flops_f64" if dtype == "float64" else "peak_flops_f32"]
        row.update(
            flops_per_traj_step=per, achieved_flops=per * tps, fraction_of_peak=per * tps / pk
        )
    if m.get("bytes") is not None and np.isfinite(m.get("bytes", math.nan)):
        row["bytes_per_traj_step"] = m["bytes"] * row["devices"] / batch
    return row


def run_matrix(
    workloads: Sequence[Workload],
    quick: bool,
    repeats: int,
    steps_override: int | None = None,
    say: Callable[..., Any] = print,
) -> tuple[list[dict[str, Any]], dict[str, int | float]]:
    """Time every workload (its peers too), one line each to `say`: (rows, machine peak)."""
    peak = machine_peak()
    rows = []
    for w in workloads:
        t0 = time.perf_counter()
        load0 = _load()
        if w.group == "numba":
            if numba_module() is None:
                say("numba: not installed (pip install -e '.[bench]'), Numba rows left out")
                continue
            steps = steps_override or w.steps or default_steps("update", w.batch, quick)
            ref_steps = steps_override or (300 if quick else 1000)
            serial, batch_rows = bench_numba(
                w, steps, repeats, 100 if quick else 500, ref_steps, say
            )
            rows.append(
                {
                    **_row(w._replace(batch=0), ref_steps, serial, peak),
                    "workload": "update",
                    "threads": 1,
                    "parallel": False,
                }
            )
            for m in batch_rows:
                rows[-1]["load_1m_before"] = load0
                say(_line(rows[-1]))
                rows.append({**_row(w, steps, m, peak), "workload": "update", "parallel": True})
        elif w.group == "reference":
            steps = steps_override or (300 if quick else 1000)
            m = bench_reference_update(w, steps, repeats, warmup=100 if quick else 500)
            rows.append({**_row(w, steps, m, peak), "workload": "update"})
            if (w.capacity, w.g_mode) == (16, "global"):
                loops = ["fwmav_averaged"] if quick else list(LOOP_GROUPS)
                for g in loops:
                    st = steps_override or (100 if quick else 300)
                    m = bench_reference_loop(g, w, st, repeats, warmup=50 if quick else 200)
                    rows.append({**_row(w, st, m, peak), "workload": g})
        else:
            steps = steps_override or w.steps or default_steps(w.group, w.batch, quick)
            fn = {"update": bench_update, "grad": bench_grad}.get(w.group, bench_loop)
            if w.group == "grad":
                steps = steps_override or (100 if quick else 400)
            rows.append(_row(w, steps, fn(w, steps, repeats), peak))
        rows[-1]["load_1m_before"] = load0
        say(_line(rows[-1]) + f"  [{time.perf_counter() - t0:.1f} s]")
    _ratios(rows)
    return rows, peak


def _ratios(rows):
    """ours / reference in trajectory-steps per second, at matching workload, capacity, mode;
    ours / the Numba peer at the same batch, capacity and mode (wall and per CPU-s)."""
    ref = {
        (r["workload"], r["capacity"], r["g_mode"]): r["traj_steps_per_s"]
        for r in rows
        if r["group"] == "reference"
    }
    for r in rows:
        if r["group"] == "reference":
            continue
        group = r.get("workload") if r["group"] == "numba" else r["group"]
        key = (group if r["group"] != "grad" else None, r["capacity"], r["g_mode"])
        if key in ref:
            r["vs_reference"] = r["traj_steps_per_s"] / ref[key]
    peer = {
        (r["batch"], r["capacity"], r["g_mode"], r["threads"]): r
        for r in rows
        if r["group"] == "numba" and r.get("parallel")
    }
    for r in rows:
        for t in NUMBA_THREADS:
            p = peer.get((r["batch"], r["capacity"], r["g_mode"], t))
            if r["group"] == "update" and p is not None:
                r[f"vs_numba_{t}t"] = r["traj_steps_per_s"] / p["traj_steps_per_s"]
                r[f"vs_numba_{t}t_cpu"] = r["cpu_traj_steps_per_s"] / p["cpu_traj_steps_per_s"]
    one = {
        (r["group"], r["capacity"], r["g_mode"]): r["traj_steps_per_s"]
        for r in rows
        if r["batch"] == 1 and r["group"] not in ("reference", "numba") and not r.get("buckets")
    }
    for r in rows:
        key = (r["group"], r["capacity"], r["g_mode"])
        if key in one and r["group"] not in ("reference", "numba"):
            r["vs_batch1"] = r["traj_steps_per_s"] / one[key]


def _fmt(x, spec):
    """`x` formatted, or "-" where it is missing or not finite."""
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def _name(r):
    """The row's label in the table and the progress lines."""
    if r["group"] == "reference":
        return f"NumPy ref: {r['workload']}"
    if r["group"] == "numba":
        how = f"prange {r['threads']} thr" if r.get("parallel") else "1 trajectory"
        return f"Numba: {r['workload']}, {how}"
    if r["group"] == "grad":
        return (
            f"grad (x{r['grad_over_forward']:.2f} fwd mode, x{r['reverse_over_forward']:.2f} rev)"
        )
    if r.get("buckets"):
        return f"{r['group']}, buckets"
    return r["group"]


def _capacity(r):
    """The R column: the configured capacity, and the bucket a bucketed row ran at."""
    return f"{r['capacity']} (ran at {r['ran_at']})" if r.get("buckets") else f"{r['capacity']}"


def _line(r):
    """The progress line of a finished row."""
    name = _name(r)
    return (
        f"{name:26s} B={r['batch']:<5d} R={_capacity(r):<3s} {r['g_mode']:6s} "
        f"T={r['steps']:<5d} {_fmt(r['traj_steps_per_s'], ',.0f'):>12s} steps/s  "
        f"compile {_fmt(r.get('compile_s'), '.2f')} s  load {r['load_1m']}"
    )


HEADER = (
    "| workload | B | R | G | T | traj-steps/s | per CPU-s | µs/traj-step | vs NumPy ref "
    "| vs Numba 2 thr (per CPU-s) | vs Numba 1 thr (per CPU-s) | vs B=1 "
    "| compile s (cpu s) | peak MiB | GFLOP/s | % peak | load |"
)


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as the markdown table of docs/performance.md."""
    out = [HEADER, "|" + "---|" * (HEADER.count("|") - 1)]
    for r in rows:
        name = _name(r)
        vs_nb = [
            f"{_fmt(r.get(f'vs_numba_{t}t'), '.2f')} ({_fmt(r.get(f'vs_numba_{t}t_cpu'), '.2f')})"
            if f"vs_numba_{t}t" in r
            else "-"
            for t in (2, 1)
        ]
        comp = f"{r['compile_s']:.2f} ({r['compile_cpu_s']:.2f})" if "compile_s" in r else "-"
        mib = _fmt(r["peak_bytes"] / 2**20, ".1f") if r.get("peak_bytes") else "-"
        out.append(
            f"| {name} | {r['batch'] or 1} | {_capacity(r)} | {r['g_mode']} | {r['steps']} | "
            f"{_fmt(r['traj_steps_per_s'], ',.0f')} | {_fmt(r['cpu_traj_steps_per_s'], ',.0f')} | "
            f"{_fmt(r['us_per_traj_step'], '.2f')} | "
            f"{_fmt(r.get('vs_reference'), '.1f')} | {vs_nb[0]} | {vs_nb[1]} | "
            f"{_fmt(r.get('vs_batch1'), '.2f')} | {comp} | "
            f"{mib} | {_fmt(r.get('achieved_flops', math.nan) / 1e9, '.2f')} | "
            f"{_fmt(100 * r.get('fraction_of_peak', math.nan), '.2f')} | {r['load_1m']} |"
        )
    return "\n".join(out)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The command's flags (`python -m sweeps bench --help`)."""
    p.add_argument("--json", default=None, metavar="FILE", help="write the results as JSON")
    p.add_argument("--quick", action="store_true", help="a small subset (smoke run)")
    p.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed runs per workload (median reported; default 5, 3 with --quick)",
    )
    p.add_argument("--only", default="", help=f"comma list of groups: {', '.join(GROUPS)}")
    p.add_argument("--batches", default="", help="comma list of batch sizes (overrides)")
    p.add_argument("--steps", type=int, default=None, help="control steps of every run")
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        help="split every batch over N host CPU "
        "devices (XLA_FLAGS=--xla_force_host_platform_device_count=N before JAX "
        "starts; default: the devices JAX has)",
    )
    p.add_argument("--quiet", action="store_true")


def _int_list(field, text):
    """A comma list of positive integers, or a one-line input error naming `field`."""
    from gcjax.validate import fail

    try:
        vals = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        fail(field, text, "a comma list of positive integers")
    if any(v < 1 for v in vals):
        fail(field, text, "a comma list of positive integers")
    return vals


def _use_devices(n):
    """Ask XLA for `n` host devices; only possible before the CPU backend starts."""
    from gcjax.validate import fail

    if n is None:
        return
    if n < 1:
        fail("--devices", n, ">= 1")
    if n > 1:
        flag = f"--xla_force_host_platform_device_count={n}"
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
    if jax.device_count() != n:
        fail(
            "--devices",
            n,
            f"the device count JAX started with ({jax.device_count()}); "
            f"set XLA_FLAGS={flag if n > 1 else ''} before JAX starts",
        )


def _open(args: argparse.Namespace) -> tuple[list[Workload], int]:
    """The flags checked (one line naming the flag otherwise): (workloads, repeats)."""
    from gcjax.validate import fail

    only = tuple(g.strip() for g in args.only.split(",") if g.strip())
    for g in only:
        if g not in GROUPS:
            fail("--only", args.only, f"a comma list of {', '.join(GROUPS)}")
    batches = _int_list("--batches", args.batches) or None
    if args.steps is not None and args.steps < 2:
        fail("--steps", args.steps, ">= 2")
    if args.repeats is not None and args.repeats < 1:
        fail("--repeats", args.repeats, ">= 1")
    _use_devices(args.devices)
    work = [w for w in matrix(args.quick, batches) if not only or w.group in only]
    return work, args.repeats or (3 if args.quick else 5)


def _execute(plan: tuple[list[Workload], int], args: argparse.Namespace) -> None:
    """Run the matrix (a line per workload as it goes), print the table, write the JSON."""
    from sweeps import execution

    work, repeats = plan
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    say(
        f"bench: {len(work)} workloads, {repeats} timed runs each (median), "
        f"dtype {jnp.asarray(0.0).dtype}, load {os.getloadavg()}"
    )
    rows, peak = run_matrix(work, args.quick, repeats, args.steps, say)
    table = markdown(rows)
    say(table)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        execution.atomic_write_json(
            path,
            {
                "command": "bench",
                "started_utc": started,
                "quick": bool(args.quick),
                "repeats": repeats,
                "wall_s": round(time.perf_counter() - t0, 3),
                "machine_peak": peak,
                "load_avg_end": os.getloadavg(),
                "rows": rows,
                "table_md": table,
                **execution.run_info(),
            },
        )
        say(f"wrote {path}")


#: the bench prints as it runs; it has no config
STUDY = Study(add_arguments, _open, _execute, lambda plan, results, args: None)


__all__ = ["GROUPS", "add_arguments", "STUDY", "run_matrix", "markdown"]
