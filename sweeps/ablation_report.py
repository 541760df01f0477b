"""Tables and diagnostics of the ablation study (`sweeps/ablation.py`; its plots:
`sweeps/ablation_plots.py`).

Comparisons are per set (train, heldout) and channel over every run (reference x
condition) that names the channel: the mean RMSE, its change against the fixed law, the
share of runs a variant wins against it, and the learning targets of docs/learning.md
on the held-out set. A plant's channels keep their own units, so they are never mixed.
"""

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sweeps import build, execution

COLUMNS = (
    "variant",
    "reference",
    "set",
    "condition",
    "channel",
    "rmse",
    "rmse_late",
    "diverged",
    "final_rules",
    "n_grown",
    "n_pruned",
    "n_pruned_late",
    "max_prunes_per_100s_late",
)


def window_series(diag: Mapping[str, np.ndarray], window_s: float) -> dict[str, np.ndarray]:
    """Per-window series from cumulative snapshots: RMS of u_ARC, u_g, u; u_g's share."""
    out = {}
    for key in ("u_arc", "u_g", "u"):
        s = diag[f"sum_{key}2"]
        inc = np.diff(np.concatenate([np.zeros_like(s[:, :1]), s], axis=1), axis=1)
        out[f"{key}_rms"] = np.sqrt(np.maximum(inc, 0) / max(window_s, 1e-300))
    den = out["u_arc_rms"] + out["u_g_rms"]
    out["u_g_share"] = np.where(den > 0, out["u_g_rms"] / np.where(den > 0, den, 1), 0.0)
    for key in ("alpha", "G_trace", "G_min_eig", "n_rules", "n_grown", "n_pruned", "n_merged"):
        out[key] = diag[key]
    return out


def late_prunes(
    diag: Mapping[str, np.ndarray], window_s: float, late_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Prunes after `late_s` per run and channel: (count, most in any 100 s).

    The rate is counted over windows of min(100 s, the late span) that lie wholly after
    `late_s`, scaled to 100 s: a run with 20 s after `late_s` is judged on those 20 s, not
    extrapolated from one diagnostic window."""
    pr = np.asarray(diag["n_pruned"], float)
    snap = np.concatenate([np.zeros_like(pr[:, :1]), pr], axis=1)  # at 0, w, 2w, ...
    t = window_s * np.arange(snap.shape[1])
    a0 = int(np.searchsorted(t, late_s - 1e-9 * window_s))  # first snapshot at or after
    n_late = snap.shape[1] - 1 - a0
    if n_late <= 0:
        zero = np.zeros_like(pr[:, 0])
        return zero, zero
    span = min(max(1, int(round(100.0 / window_s))), n_late)
    counts = np.stack([snap[:, a + span] - snap[:, a] for a in range(a0, snap.shape[1] - span)], 1)
    return snap[:, -1] - snap[:, a0], counts.max(axis=1) * (100.0 / (span * window_s))


def rows(
    results: dict[str, dict[str, Any]],
    runs: Sequence[tuple[str, str, str]],
    window_s: float,
    late_s: float,
    channels: Sequence[str],
    run_channels: Sequence[Sequence[int]],
) -> list[dict[str, Any]]:
    """One row per variant, run and channel the run names (`results`' arrays are
    [runs, (windows,) channels, ...])."""
    out = []
    for name, res in results.items():
        d = res["diag"]
        late_count, prune_rate = late_prunes(d, window_s, late_s)
        for j, i in enumerate(res["idx"]):
            s, ref, cond = runs[i]
            for c in run_channels[i]:
                out.append(
                    dict(
                        variant=name,
                        reference=ref,
                        set=s,
                        condition=cond,
                        channel=channels[c],
                        rmse=float(res["rmse"][j, c]),
                        rmse_late=float(res["late"][j, c]),
                        diverged=bool(res["diverged"][j]),
                        final_rules=int(d["n_rules"][j, -1, c]),
                        n_grown=int(d["n_grown"][j, -1, c]),
                        n_pruned=int(d["n_pruned"][j, -1, c]),
                        n_pruned_late=int(late_count[j, c]),
                        max_prunes_per_100s_late=float(prune_rate[j, c]),
                    )
                )
    return out


def channels_of(rows_: Sequence[dict[str, Any]]) -> list[str]:
    """The channels the rows score, in order of appearance."""
    return list(dict.fromkeys(r["channel"] for r in rows_))


def of_channel(rows_: Sequence[dict[str, Any]], channel: str) -> list[dict[str, Any]]:
    """The rows that score `channel`."""
    return [r for r in rows_ if r["channel"] == channel]


def _by(rows_, variant, set_):
    return {
        (r["reference"], r["condition"], r["channel"]): r
        for r in rows_
        if r["variant"] == variant and r["set"] == set_
    }


def compare(
    rows_: list[dict[str, Any]], variant: str, against: str, set_: str, key: str = "rmse"
) -> dict[str, int | float] | None:
    """(mean of variant, mean of `against`, % change, share of runs won) on common runs."""
    a, b = _by(rows_, variant, set_), _by(rows_, against, set_)
    common = sorted(set(a) & set(b))
    if not common:
        return None
    x = np.array([a[k][key] for k in common])
    y = np.array([b[k][key] for k in common])
    with np.errstate(divide="ignore", invalid="ignore"):
        geo = float(np.exp(np.mean(np.log(x / y))))
    return dict(
        mean=float(x.mean()),
        against=float(y.mean()),
        change_pct=float(100 * (x.mean() / y.mean() - 1)),
        geo_change_pct=float(100 * (geo - 1)),
        wins=float(np.mean(x < y)),
        runs=len(common),
    )


def targets(rows_: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The learning targets on the held-out set (docs/learning.md, "Targets"), those the
    study's variants allow."""
    t = {}
    for key, against, limit in (
        ("vs_fixed_law", "fixed_law", -5),
        ("vs_fixed_ff_fb", "fixed_ff_fb", -2),
        ("vs_all_frozen", "g_all_frozen", -5),
    ):
        c = compare(rows_, "g_full", against, "heldout")
        if c is not None:
            met = c["change_pct"] <= limit and (key != "vs_fixed_law" or c["wins"] >= 0.8)
            t[key] = dict(c, met=bool(met))
    oracle = compare(rows_, "oracle", "fixed_law", "heldout")
    if oracle is not None and "vs_fixed_law" in t:
        gap = oracle["against"] - oracle["mean"]
        # no gap (None) where the oracle is not below the fixed law
        closed = (
            (t["vs_fixed_law"]["against"] - t["vs_fixed_law"]["mean"]) / gap if gap > 0 else None
        )
        t["hindsight"] = dict(
            oracle_change_pct=oracle["change_pct"],
            gap_closed=None if closed is None else float(closed),
            met=closed is not None and bool(closed >= 0.5),
        )
    g = [r for r in rows_ if r["variant"] == "g_full"]
    if g:
        rate = max(r["max_prunes_per_100s_late"] for r in g)
        rules = max(r["final_rules"] for r in g)
        t["ers"] = dict(
            max_prunes_per_100s_late=rate,
            max_final_rules=rules,
            met=bool(rate <= 5 and rules <= 10),
        )
    return t


def _target_rows(t):
    rows_ = []
    if "vs_fixed_law" in t:
        c = t["vs_fixed_law"]
        rows_.append(
            [
                "g_full ≥ 5 % below fixed_law, wins ≥ 80 %",
                f"{c['change_pct']:+.1f} % (geo-mean {c['geo_change_pct']:+.1f} %), "
                f"{100 * c['wins']:.0f} %",
                c["met"],
            ]
        )
    for key, text in (
        ("vs_fixed_ff_fb", "g_full ≥ 2 % below fixed_ff_fb"),
        ("vs_all_frozen", "g_full ≥ 5 % below g_all_frozen"),
    ):
        if key in t:
            rows_.append([text, f"{t[key]['change_pct']:+.1f} %", t[key]["met"]])
    if "hindsight" in t:
        h = t["hindsight"]
        closed = (
            "not below fixed_law: no gap"
            if h["gap_closed"] is None
            else f"closed {100 * h['gap_closed']:.0f} %"
        )
        rows_.append(
            [
                "half the hindsight gap closed",
                f"oracle {h['oracle_change_pct']:+.1f} %, {closed}",
                h["met"],
            ]
        )
    if "ers" in t:
        e = t["ers"]
        rows_.append(
            [
                "ERS, every run: ≤ 5 prunes per 100 s late, ≤ 10 rules at the end",
                f"{e['max_prunes_per_100s_late']:g} per 100 s, {e['max_final_rules']} rules",
                e["met"],
            ]
        )
    return rows_


def _md_table(header, body):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in body]
    return "\n".join(lines)


def _write_csv_npz(out, rows_, results, p):
    """ablation.csv (one row per run and variant) and diagnostics.npz (window series)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows_:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    execution.atomic_write_text(out / "ablation.csv", buf.getvalue())
    window_s = p["window"] * p["dt"]
    arrays = {}
    for name, res in results.items():
        for k, v in window_series(res["diag"], window_s).items():
            arrays[f"{name}/{k}"] = v
        arrays[f"{name}/run_index"] = np.asarray(res["idx"])
    execution.atomic_savez(out / "diagnostics.npz", arrays)


def _set_section(rows_, variants, s, title=""):
    """(markdown lines, table) of one reference set against `fixed_law`."""
    body, tab = [], {}
    for name in variants:
        c = compare(rows_, name, "fixed_law", s)
        late = compare(rows_, name, "fixed_law", s, key="rmse_late")
        if c is None:
            continue
        tab[name] = dict(c, late=late["mean"])
        div = sum(r["diverged"] for r in rows_ if r["variant"] == name and r["set"] == s)
        body.append(
            [
                f"`{name}`",
                f"{c['mean']:.4f}",
                f"{late['mean']:.4f}",
                f"{c['change_pct']:+.1f} %",
                f"{c['geo_change_pct']:+.1f} %",
                f"{late['change_pct']:+.1f} %",
                f"{100 * c['wins']:.0f} %",
                f"{100 * late['wins']:.0f} %",
                div,
            ]
        )
    return [
        f"\n## {s} set{title}\n",
        _md_table(
            [
                "variant",
                "mean RMSE",
                "mean late RMSE",
                "vs fixed_law (mean)",
                "vs fixed_law (geo-mean of run ratios)",
                "late vs fixed_law",
                "runs won",
                "runs won late",
                "diverged",
            ],
            body,
        ),
    ], tab


def _heldout_runs(rows_, variants, floors, title, channels):
    """Markdown lines: every held-out run's RMSE per variant beside its physical floor."""
    runs = sorted(
        {(r["reference"], r["condition"], r["channel"]) for r in rows_ if r["set"] == "heldout"}
    )
    names = [n for n in variants if _by(rows_, n, "heldout")]
    body = [
        [
            build.parse_run(ref, channels).get(ch, ref),
            cond,
            f"{floors[ref]:.3f}" if ref in floors else "-",
        ]
        + [f"{_by(rows_, n, 'heldout')[(ref, cond, ch)]['rmse']:.4f}" for n in names]
        for ref, cond, ch in runs
    ]
    return [
        f"\n## Held-out runs{title}\n",
        "`floor`: the lowest RMSE the vehicle's acceleration range allows on the reference "
        "(gcjax.tracking_floor, no wind); a run near it is limited by physics, not by "
        "its controller.\n",
        _md_table(["reference", "condition", "floor"] + names, body),
    ]


def _channel_sections(rows_, variants, floors, title, p):
    """(markdown lines, tables) of one channel's rows: each set, the targets, the runs."""
    md, tables = [], {"sets": {}, "targets": targets(rows_)}
    for s in ("train", "heldout"):
        lines, tables["sets"][s] = _set_section(rows_, variants, s, title)
        md += lines
    md += [
        f"\n## Targets (held-out set){title}\n",
        _md_table(["target", "measured", "met"], _target_rows(tables["targets"])),
    ]
    md += _heldout_runs(rows_, variants, floors, title, p["plant"].channels)
    g = [r for r in rows_ if r["variant"] == "g_full"]
    md += (
        []
        if not g
        else [
            f"\n## Structure of g_full{title}\n",
            f"Most rules at the end of a run: {max(r['final_rules'] for r in g)}; most prunes in "
            f"any 100 s after the first {p['late_after']:g} s: "
            f"{max(r['max_prunes_per_100s_late'] for r in g):g}; "
            f"rules grown per run: {min(r['n_grown'] for r in g)} to "
            f"{max(r['n_grown'] for r in g)}.\n",
        ]
    )
    return md, tables


def write(
    out: Path,
    rows_: list[dict[str, Any]],
    results: dict[str, dict[str, Any]],
    p: dict[str, Any],
    variants: Sequence[str],
    floors: dict[str, float] | None = None,
) -> dict[str, Any]:
    """ablation.csv, ablation.md, diagnostics.npz; returns the tables for summary.json:
    {"channels": {channel: {"sets", "targets"}}, "floors"}. `floors` (by held-out run)
    are the first channel's."""
    _write_csv_npz(out, rows_, results, p)
    floors = floors or {}
    chans = channels_of(rows_)
    md = [
        f"# Ablation: {p['plant'].name}, {len(p['runs'])} runs, {p['steps'] * p['dt']:g} s each\n",
        "RMSE in the channel's output units (whole run; `late`: after the first "
        f"{p['late_after']:g} s). Change and wins are against `fixed_law` on the same runs; "
        "the geometric mean of the per-run ratios weighs every run alike (the plain mean "
        "is dominated by the runs with the largest RMSE). Every law was tuned on the "
        f"training set under {', '.join(p['tune_conds'])} ({p['starts']} starts)."
        + (
            ""
            if len(chans) == 1
            else " Each channel is scored on the runs that name its "
            "reference; a run's channels were tuned jointly."
        )
        + "\n",
    ]
    tables = {"channels": {}, "floors": floors}
    first = p["plant"].channels[0]
    for ch in chans:
        lines, tables["channels"][ch] = _channel_sections(
            of_channel(rows_, ch),
            variants,
            floors if ch == first else {},
            "" if len(chans) == 1 else f", {ch}",
            p,
        )
        md += lines
    execution.atomic_write_text(out / "ablation.md", "\n".join(md) + "\n")
    return tables
