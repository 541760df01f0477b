"""Outputs of the paper job: tables beside the paper's, plots."""

import csv
import io
import math
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from plants_jax import Plant

from sweeps import controller_kinds, execution, plant_kinds

COND = {False: "", True: "_gust"}
LABEL = {column: k.label for column, k in controller_kinds.BY_COLUMN.items()}


def paper_table(name: str) -> dict[tuple[str, str], dict[str, float]]:
    """A paper's table (`sweeps/data/NAME`; {} for ""): {(reference, metric): {column: value
    or nan}}."""
    if not name:
        return {}
    text = resources.files("sweeps").joinpath(f"data/{name}").read_text()
    out = {}
    for row in csv.DictReader(text.splitlines()):
        key = (row.pop("reference"), row.pop("metric"))
        row.pop("max_amplitude_m", None)
        out[key] = {k: (float(v) if v else math.nan) for k, v in row.items()}
    return out


def _lowest(values):
    """Name of the lowest finite value, or '' when none is finite."""
    finite = {k: v for k, v in values.items() if np.isfinite(v)}
    return min(finite, key=finite.get) if finite else ""


def _fmt(v):
    return "N/A" if not np.isfinite(v) else f"{v:.4g}"


def _mark_unreachable(line, floors):
    """A table line about one of the `floors` runs, with its run marked."""
    run = line.split("|")[1].strip() if line.startswith("| ") else ""
    if run not in floors:
        return line
    return line.replace(f"| {run} |", f"| {run} (physically unreachable) |", 1)


def _table_head(paper, n_ok, n_rows, floors):
    """table.md's text above the tables: how often the ordering holds (against the paper's
    table, when there is one) and the floors of the physically unreachable runs."""
    if paper:
        head = (
            f"# Paper comparison\n\nOrdering (lowest RMSE and lowest settling time) holds "
            f"on {n_ok} of {n_rows} rows where the paper has a winner.\n"
        )
    else:
        head = "# Comparison\n\nThe paper gives no table for this plant: our numbers only.\n"
    if floors:
        head += (
            "\nRuns marked *physically unreachable*: the vehicle's acceleration range "
            "cannot follow them; the floor is the lowest RMSE any controller can reach "
            "(gcjax.tracking_floor, thrust range at rest).\n\n| run | RMSE floor | "
            "acceleration range (m/s²) | peak acceleration needed (m/s²) |\n"
            "|---|---|---|---|\n"
            + "".join(
                f"| {r} | {f['rmse_floor']:.3f} | {f['acc_range']} | {f['peak_acc_needed']} |\n"
                for r, f in floors.items()
            )
        )
    return head


def write_tables(
    out: Path | str,
    rows: dict[tuple[str, str, bool], dict[str, dict[str, float]]],
    paper: dict[tuple[str, str], dict[str, float]],
    controllers: Sequence[str],
    metrics: Sequence[str],
    paper_metric: Mapping[str, str],
    floors: dict[str, dict[str, Any]] | None = None,
) -> tuple[int, int]:
    """table.csv (long form, ours beside the paper's) and table.md (with ordering checks)."""
    out = Path(out)
    header = ["run", "channel", "gust", "metric"]
    header += [f"ours_{c}" for c in controllers] + [f"paper_{c}" for c in controllers]
    header += ["lowest_ours", "lowest_paper", "ordering_holds"]
    lines = [header]
    md = []
    channels = sorted({ch for (_, ch, _) in rows}, key=[k[1] for k in rows].index)
    for gust in (False, True):
        keys = [k for k in rows if k[2] == gust]
        if not keys:
            continue
        md.append(f"\n### {'with' if gust else 'without'} the gust\n")
        cols = " | ".join(f"{LABEL[c]} ours / paper" for c in controllers)
        md.append(f"| run | channel | metric | {cols} | lowest (ours / paper) | holds |")
        md.append("|" + "---|" * (len(controllers) + 5))
        for key in keys:
            run, ch, _ = key
            for m in metrics:
                ours = {c: rows[key][c][m] for c in controllers}
                ref = paper.get((run, paper_metric.get(m, m)), {}) if ch == channels[0] else {}
                theirs = {c: ref.get(c + COND[gust], math.nan) for c in controllers}
                lo_o, lo_p = _lowest(ours), _lowest(theirs)
                holds = "" if not lo_p or m == "rise_time" else str(lo_o == lo_p)
                lines.append(
                    [run, ch, gust, m]
                    + [ours[c] for c in controllers]
                    + [theirs[c] for c in controllers]
                    + [lo_o, lo_p, holds]
                )
                cells = " | ".join(f"{_fmt(ours[c])} / {_fmt(theirs[c])}" for c in controllers)
                md.append(
                    f"| {run} | {ch} | {m} | {cells} | {LABEL.get(lo_o, '-')} / "
                    f"{LABEL.get(lo_p, '-')} | {holds or '-'} |"
                )
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(lines)
    execution.atomic_write_text(out / "table.csv", buf.getvalue())
    agree = [ln for ln in lines[1:] if ln[-1] != ""]
    n_ok = sum(ln[-1] == "True" for ln in agree)
    head = _table_head(paper, n_ok, len(agree), floors)
    if floors:
        md = [_mark_unreachable(ln, floors) for ln in md]
    execution.atomic_write_text(out / "table.md", head + "\n".join(md) + "\n")
    return n_ok, len(agree)


def _tracking_plot(plt, fname, results, i, plant, title):
    """Reference and every controller's output of run i, one panel per plotted channel."""
    chans = plant_kinds.plotted_channels(plant)
    fig, axes = plt.subplots(len(chans), 1, figsize=(8, 2.6 * len(chans)), squeeze=False)
    for ax, c in zip(axes[:, 0], chans):
        tr = next(iter(results.values()))[0]
        ax.plot(np.asarray(tr.t[i]), np.asarray(tr.r[i, :, c]), "k--", lw=1, label="reference")
        for ctrl in results:
            tr = results[ctrl][0]
            ax.plot(np.asarray(tr.t[i]), np.asarray(tr.y[i, :, c]), lw=1, label=LABEL[ctrl])
        ax.set_ylabel(plant.channels[c])
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(title)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(fname, dpi=110)
    plt.close(fig)


def _rules_plot(plt, fname, tr, i, plant, title):
    """The rule count of run i per channel."""
    fig, ax = plt.subplots(figsize=(8, 2.6))
    for c, ch in enumerate(plant.channels):
        ax.step(np.asarray(tr.t[i]), np.asarray(tr.n_rules[i, :, c]), where="post", label=ch)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("rules")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(fname, dpi=110)
    plt.close(fig)


def paper_plots(
    out: Path | str,
    results: dict[str, tuple],
    run_names: list[str],
    conditions: list[bool],
    pcfg: dict[str, Any],
    plant: Plant,
) -> list[str]:
    """Tracking and rule-count figures; returns the list of files written."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    out = Path(out)
    files = []

    def index(name, gust):
        if not name or name not in run_names or gust not in conditions:
            return None
        return conditions.index(gust) * len(run_names) + run_names.index(name)

    wanted = [(name, False) for name in pcfg["tracking_plots"]]
    wanted += [(pcfg["gust_plot"], True)] if pcfg["gust_plot"] else []
    for name, gust in wanted:
        i = index(name, gust)
        if i is not None:
            fname = out / f"tracking_{_safe(name)}{COND[gust]}.png"
            _tracking_plot(
                plt, fname, results, i, plant, f"{plant.name}: {name}{' with gust' if gust else ''}"
            )
            files.append(fname.name)
    learning = [k for k in controller_kinds.REGISTRY.values() if k.learns and k.column in results]
    for name in pcfg["rule_plots"] if learning else ():
        i = index(name, False)
        if i is not None:
            fname = out / f"rules_{_safe(name)}.png"
            _rules_plot(
                plt,
                fname,
                results[learning[0].column][0],
                i,
                plant,
                f"{learning[0].label} rules: {name}",
            )
            files.append(fname.name)
    return files


def _safe(name):
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)
