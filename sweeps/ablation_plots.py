"""Plots of the ablation study (`sweeps/ablation.py`; its tables:
`sweeps/ablation_report.py`): the learners' diagnostics per window and each variant's
mean RMSE on the held-out runs, per scored channel; none without matplotlib.
"""

from pathlib import Path
from typing import Any

import numpy as np

from sweeps import plant_kinds
from sweeps.ablation_report import window_series


def _scored(p, c):
    """The indices of the held-out runs that name channel c (the ones it is scored on)."""
    return {
        i for i, (s, _, _) in enumerate(p["runs"]) if s == "heldout" and c in p["run_channels"][i]
    }


def plots(out: Path, results: dict[str, dict[str, Any]], p: dict[str, Any]) -> list[str]:
    """diagnostics.png (the learners on the held-out runs; diagnostics_CH.png for each
    further scored channel) and rmse.png; [] without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    chans = [c for c in plant_kinds.plotted_channels(p["plant"]) if _scored(p, c)]
    names = []
    for k, c in enumerate(chans):
        name = "diagnostics.png" if k == 0 else f"diagnostics_{p['plant'].channels[c]}.png"
        _diagnostics_plot(plt, out / name, results, p, c)
        names.append(name)
    fig, axs = plt.subplots(1, len(chans), figsize=(9 * len(chans), 4), squeeze=False)
    variants = list(results)
    for a, c in zip(axs[0], chans):
        held = _scored(p, c)
        means = [
            float(
                np.mean(
                    [results[n]["rmse"][j, c] for j, i in enumerate(results[n]["idx"]) if i in held]
                )
            )
            for n in variants
        ]
        a.bar(range(len(variants)), means)
        a.set_xticks(range(len(variants)), variants, rotation=30, ha="right", fontsize=8)
        a.set_ylabel(f"mean held-out RMSE, {p['plant'].channels[c]}")
    fig.tight_layout()
    fig.savefig(out / "rmse.png", dpi=110)
    plt.close(fig)
    return names + ["rmse.png"]


def _diagnostics_plot(plt, path, results, p, c):
    """Channel c's learning diagnostics, median over its scored held-out runs."""
    window_s = p["window"] * p["dt"]
    learners = [(n, col) for n, col in (("g_full", "C0"), ("g_paper_laws", "C3")) if n in results]
    held = _scored(p, c)
    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for name, color in learners:
        rows_ = [j for j, i in enumerate(results[name]["idx"]) if i in held]
        s = {
            k: v[rows_][:, :, c] for k, v in window_series(results[name]["diag"], window_s).items()
        }
        t = window_s * np.arange(1, s["u_arc_rms"].shape[1] + 1)
        for key, a, label in (
            ("u_arc_rms", ax[0, 0], "|u_ARC| RMS per window"),
            ("u_g_share", ax[0, 1], "share of u carried by u_g"),
            ("G_trace", ax[1, 1], "trace of G (active slots)"),
        ):
            a.plot(t, np.median(s[key], axis=0), color=color, label=name)
            a.set_title(label)
        for j in range(3):
            ax[1, 0].plot(
                t,
                np.median(s["alpha"][:, :, j], axis=0),
                color=color,
                ls=("-", "--", ":")[j],
                label=f"{name} α{j + 1}",
            )
    ax[1, 0].set_title(f"α (median over held-out runs), {p['plant'].channels[c]}")
    ax[0, 0].set_yscale("log")
    ax[1, 1].set_yscale("log")
    for a in ax.flat:
        a.legend(fontsize=7)
    for a in ax[1]:
        a.set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
