"""`python -m sweeps grid`: a sweep over float parameters named by dotted paths, one compile.

The axes (a grid, or explicit lists zipped together) are crossed with the references
and the wind keys into ONE flat batch; swept values are traced inputs written at
their paths inside the run (`studies.apply_paths`). Output: results.csv (one row per
run), points.csv (one row per parameter point, averaged over references and keys),
summary.json, and plots (a heatmap for a 2-D grid, lines for 1-D). docs/studies.md.
"""

import argparse
import itertools
import math
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import loop
from plants_jax.wind import WindParams
from sweeps import controller_kinds, execution, studies
from sweeps.config import ConfigError
from sweeps.study import chunked

GRID_SCHEMA = {
    "controller": "g",  # the controller every run uses (controller_kinds.BUILT)
    "mode": "product",  # product (a grid) | zip (explicit lists, equal lengths)
    "axes": [],  # [[grid.axes]] tables: path + values, or start/stop/num/scale
    "references": ["sq01_a4"],  # reference ids crossed with the points
    "seeds": 1,  # wind keys (Dryden and sensor noise) crossed with the points
}
SCHEMA = studies.base_schema(("grid", GRID_SCHEMA), ("execution", studies.TIMED_EXECUTION_SCHEMA))
_AXIS_KEYS = ("path", "values", "start", "stop", "num", "scale")


def axis_values(axis: Any, where: str) -> list[float]:
    """The values of one axis table: `values = [...]`, or `start`, `stop`, `num` and
    `scale = "linear" | "log"`."""
    if not isinstance(axis, dict):
        raise ConfigError(f"config key {where} = {axis!r}: must be a table")
    extra = sorted(set(axis) - set(_AXIS_KEYS))
    if extra:
        raise ConfigError(
            f"config key {where}.{extra[0]}: unknown (allowed here: {', '.join(_AXIS_KEYS)})"
        )
    if "path" not in axis:
        raise ConfigError(f"config key {where}.path: missing")
    if "values" in axis:
        if any(k in axis for k in ("start", "stop", "num", "scale")):
            raise ConfigError(f"config key {where}: give values or start/stop/num, not both")
        vals = axis["values"]
        if (
            not isinstance(vals, list)
            or not vals
            or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in vals
            )
        ):
            raise ConfigError(
                f"config key {where}.values = {vals!r}: must be a non-empty list of finite numbers"
            )
        return [float(v) for v in vals]
    for k in ("start", "stop", "num"):
        if k not in axis:
            raise ConfigError(f"config key {where}.{k}: missing (or give values = [...])")
        v = axis[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"config key {where}.{k} = {v!r}: must be a finite number")
    num = axis["num"]
    if not isinstance(num, int) or num < 1:
        raise ConfigError(f"config key {where}.num = {num!r}: must be an integer >= 1")
    scale = axis.get("scale", "linear")
    if scale not in ("linear", "log"):
        raise ConfigError(f"config key {where}.scale = {scale!r}: must be linear or log")
    lo, hi = float(axis["start"]), float(axis["stop"])
    if scale == "log":
        if lo <= 0 or hi <= 0:
            raise ConfigError(f'config key {where}: scale = "log" needs start, stop > 0')
        return [float(v) for v in np.geomspace(lo, hi, num)]
    return [float(v) for v in np.linspace(lo, hi, num)]


def plan(
    cfg: dict[str, Any], setup: studies.Setup
) -> tuple[list[studies.ParamPath], np.ndarray, list[list[float]]]:
    """(paths, points [P, n_paths], axis value lists) of the grid section, checked."""
    g = cfg["grid"]
    if g["mode"] not in ("product", "zip"):
        raise ConfigError(f"config key grid.mode = {g['mode']!r}: must be product or zip")
    axes = g["axes"]
    if not isinstance(axes, list) or not axes:
        raise ConfigError("config key grid.axes: must list at least one [[grid.axes]] table")
    paths, values = [], []
    for i, ax in enumerate(axes):
        where = f"grid.axes[{i}]"
        vals = axis_values(ax, where)
        p = studies.parse_path(ax["path"], f"{where}.path")
        studies.check_path(setup, p, f"{where}.path")
        if p in paths:
            raise ConfigError(f"config key {where}.path = {p.text!r}: swept twice")
        paths.append(p)
        values.append(vals)
    if g["mode"] == "zip":
        lengths = {len(v) for v in values}
        if len(lengths) != 1:
            raise ConfigError(
                f'config key grid.axes: mode = "zip" needs equal lengths '
                f"(got {[len(v) for v in values]})"
            )
        points = list(zip(*values))
    else:
        points = list(itertools.product(*values))
    for k, pt in enumerate(points):
        studies.validate_point(setup, dict(zip(paths, pt)), f"grid point {k}")
    return paths, np.asarray(points, float), values


def make_chunk_fn(
    setup: studies.Setup,
    paths: list[studies.ParamPath],
    wind_params: WindParams,
    events: loop.ScenarioEvents | None = None,
    max_latency: int = 0,
) -> execution.TimeSplit:
    """Each row: its point's values written at their paths, one run, its metrics.
    events: the neutral loop.ScenarioEvents every run starts from (events.* / sensing.*
    paths), else None."""
    counters = controller_kinds.REGISTRY[setup.kind].learns

    def inputs(row, shared):
        pp, cp, noise = shared
        ev = None if events is None else jax.tree_util.tree_map(jnp.asarray, events)
        sc = loop.Scenario(row["ref"], wind_params, row["key"], noise, ev)
        pp, cp, sc = studies.apply_paths(paths, row["values"], pp, cp, sc)
        return pp, {"run": cp}, sc

    def finish(row, shared, traces):
        return studies.run_metrics(traces["run"], row["ref"], setup.dt, counters)

    sim = studies.simulator(setup, max_latency=max_latency)
    return studies.time_split({"run": sim}, inputs, finish)


def prepare(cfg: dict[str, Any]) -> dict[str, Any]:
    """Everything the grid needs from its config, checked on the host (no compile, no
    file): setup, paths and points, segments, references, keys, wind."""
    g = cfg["grid"]
    controller_kinds.built(g["controller"], "grid.controller")
    setup = studies.build_setup(cfg, kind=g["controller"])
    paths, points, axis_vals = plan(cfg, setup)
    segments = studies.time_segments(cfg, setup)
    refs = studies.check_references(g["references"], "grid.references")
    seeds = g["seeds"]
    if not isinstance(seeds, int) or seeds < 1:
        raise ConfigError(f"config key grid.seeds = {seeds!r}: must be an integer >= 1")
    ref_params = [studies.reference_params(setup, r, f"grid.references ({r})") for r in refs]
    wind_params = studies.scenario_wind(cfg)
    events = (
        studies.neutral_events(setup)
        if any(p.section in studies.EVENT_SECTIONS for p in paths)
        else None
    )
    return {
        "setup": setup,
        "paths": paths,
        "points": points,
        "axis_vals": axis_vals,
        "segments": segments,
        "refs": refs,
        "seeds": seeds,
        "ref_params": ref_params,
        "wind_params": wind_params,
        "events": events,
        "max_latency": studies.max_latency(paths, points),
    }


def run_study(
    study: studies.Opened, quiet: bool = False, chunk_delay: float = 0.0, segment_delay: float = 0.0
) -> dict[str, Any] | None:
    """Run the grid of an opened study; returns the summary's results section."""
    t0 = time.perf_counter()
    cfg = study.cfg
    pl = study.plan if study.plan is not None else prepare(cfg)
    setup, paths, points, axis_vals = pl["setup"], pl["paths"], pl["points"], pl["axis_vals"]
    segments, refs, seeds = pl["segments"], pl["refs"], pl["seeds"]
    ref_params, wind_params = pl["ref_params"], pl["wind_params"]
    keys = studies.keys(cfg["experiment"]["seed"], seeds)
    P, R, S = len(points), len(refs), seeds
    n = P * R * S
    i_pt, i_ref, i_seed = np.unravel_index(np.arange(n), (P, R, S))
    dtype = np.asarray(jnp.asarray(0.0)).dtype
    batch = {
        "values": points[i_pt].astype(dtype),
        "ref": studies.stack_host([ref_params[i] for i in i_ref]),
        "key": keys[i_seed],
    }
    n_ch = len(setup.channels)
    shared = (setup.plant_params, setup.ctrl_params, np.zeros((n_ch,), dtype))
    t_setup = time.perf_counter() - t0

    fn = make_chunk_fn(setup, paths, wind_params, pl["events"], pl["max_latency"])
    res, info = studies.run_chunks(
        study,
        fn,
        batch,
        shared,
        segments,
        "grid",
        quiet=quiet,
        chunk_delay=chunk_delay,
        segment_delay=segment_delay,
    )
    t1 = time.perf_counter()
    cols = {"run": np.arange(n)}
    for j, p in enumerate(paths):
        cols[p.text] = points[i_pt, j]
    cols["reference"] = np.asarray(refs, object)[i_ref]
    cols["seed"] = i_seed
    for k, v in res.items():
        cols.update(studies.channel_columns(k, v, setup.channels))
    results = None
    if execution.is_writer():
        studies.write_csv(os.path.join(study.out_dir, "results.csv"), cols)
        results = summarize(study, paths, points, axis_vals, refs, S, res, cfg["grid"]["mode"])
        if studies.plots_enabled(study):
            plot(study.out_dir, paths, points, axis_vals, refs, S, res, cfg["grid"]["mode"])
        timings = {
            "setup": t_setup,
            "compile": info["compile_s"],
            "chunks": info["run_s"],
            "write": time.perf_counter() - t1,
            "wall": time.perf_counter() - t0,
        }
        studies.write_summary(study, "grid", results, timings, info["traces_by_fn"], chunks=info)
        results["execution"] = info
    return results


def _per_point(res, key, P, R, S):
    """[P, R, S] channel-mean of a metric."""
    v = np.asarray(res[key], float)
    if v.ndim == 2:
        v = v.mean(axis=1)
    return v.reshape(P, R, S)


def _mean_ok(v, axis):
    """Mean over the runs that did not fail (NaN entries); NaN where every run failed."""
    n = np.sum(np.isfinite(v), axis=axis)
    return np.where(n > 0, np.nansum(v, axis=axis) / np.maximum(n, 1), np.nan)


def summarize(
    study: studies.Opened,
    paths: list[studies.ParamPath],
    points: np.ndarray,
    axis_vals: list[list[float]],
    refs: list[str],
    S: int,
    res: dict[str, np.ndarray],
    mode: str,
) -> dict[str, Any]:
    P, R = len(points), len(refs)
    rmse = _per_point(res, "rmse", P, R, S)
    rules = _per_point(res, "final_rules", P, R, S)
    failed = studies.failed_runs(res).reshape(P, R, S)
    ok_rmse = np.where(failed, np.nan, rmse)
    mean_rmse = _mean_ok(ok_rmse, (1, 2))
    cols = {p.text: points[:, j] for j, p in enumerate(paths)}
    cols.update(
        rmse_mean=mean_rmse,
        final_rules_mean=rules.mean(axis=(1, 2)),
        n_failed=failed.sum(axis=(1, 2)),
    )
    for i, r in enumerate(refs):
        cols[f"rmse.{r}"] = _mean_ok(ok_rmse[:, i], (1,))
    studies.write_csv(os.path.join(study.out_dir, "points.csv"), cols)
    finite = np.isfinite(mean_rmse)
    best = int(np.nanargmin(np.where(finite, mean_rmse, np.nan))) if finite.any() else None
    return {
        "n_runs": int(P * R * S),
        "n_points": int(P),
        "references": refs,
        "seeds": int(S),
        "mode": mode,
        "paths": [p.text for p in paths],
        "axes": {p.text: v for p, v in zip(paths, axis_vals)},
        "n_failed": int(failed.sum()),
        "best": None
        if best is None
        else {
            "point": {p.text: float(points[best, j]) for j, p in enumerate(paths)},
            "rmse_mean": float(mean_rmse[best]),
            "final_rules_mean": float(rules[best].mean()),
        },
        "rmse_mean_range": [float(np.nanmin(mean_rmse)), float(np.nanmax(mean_rmse))]
        if finite.any()
        else None,
    }


def _log_axis(vals):
    v = np.asarray(vals)
    return bool(np.all(v > 0) and v.max() / v.min() > 20)


def plot(
    out_dir: Path | str,
    paths: list[studies.ParamPath],
    points: np.ndarray,
    axis_vals: list[list[float]],
    refs: list[str],
    S: int,
    res: dict[str, np.ndarray],
    mode: str,
) -> None:
    """Heatmap (2-D product grid) or lines (1-D) of RMSE and final rule count."""
    plt = studies.pyplot()
    P, R = len(points), len(refs)
    rmse = _per_point(res, "rmse", P, R, S)
    rules = _per_point(res, "final_rules", P, R, S)
    os.makedirs(os.path.join(out_dir, "plots"), exist_ok=True)
    if len(paths) == 2 and mode == "product":
        n0, n1 = len(axis_vals[0]), len(axis_vals[1])
        fig, axs = plt.subplots(1, 2, figsize=(11, 4.5))
        for ax, data, title in (
            (axs[0], rmse.mean(axis=(1, 2)), "RMSE (mean over runs)"),
            (axs[1], rules.mean(axis=(1, 2)), "final rule count (mean)"),
        ):
            img = ax.imshow(data.reshape(n0, n1), origin="lower", aspect="auto", cmap="viridis")
            fig.colorbar(img, ax=ax)
            ax.set_xticks(range(n1), [f"{v:.3g}" for v in axis_vals[1]], rotation=45)
            ax.set_yticks(range(n0), [f"{v:.3g}" for v in axis_vals[0]])
            ax.set_xlabel(paths[1].text)
            ax.set_ylabel(paths[0].text)
            ax.set_title(title)
            for a in range(n0):
                for b in range(n1):
                    ax.text(
                        b,
                        a,
                        f"{data.reshape(n0, n1)[a, b]:.3g}",
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="w",
                    )
        fig.tight_layout()
        fig.savefig(os.path.join(out_dir, "plots", "heatmap.png"), dpi=120)
        plt.close(fig)
    elif len(paths) == 1:
        x = points[:, 0]
        fig, axs = plt.subplots(1, 2, figsize=(11, 4))
        for ax, data, label in ((axs[0], rmse, "RMSE"), (axs[1], rules, "final rule count")):
            for i, r in enumerate(refs):
                ax.plot(x, data[:, i].mean(axis=1), marker="o", label=r)
            if _log_axis(x):
                ax.set_xscale("log")
            ax.set_xlabel(paths[0].text)
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
        axs[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(out_dir, "plots", "lines.png"), dpi=120)
        plt.close(fig)


def _report(study: studies.Opened, results: dict[str, Any], args: argparse.Namespace) -> None:
    best = results["best"]
    print(
        f"grid: {results['n_runs']} runs ({results['n_points']} points) -> "
        f"{study.out_dir}; best {best['point'] if best else None} "
        f"RMSE {best['rmse_mean'] if best else float('nan'):.4g}; "
        f"compile {results['execution']['compile_s']:.1f} s, "
        f"chunks {results['execution']['run_s']:.1f} s"
    )


STUDY = chunked("grid", SCHEMA, prepare, run_study, _report)
