"""The Monte Carlo study's per-run outputs (`sweeps/montecarlo.py`): results.csv (one row
per controller x reference x key) and the plots (RMSE histograms, the 5-95 % band of the
error over time). Its statistics, stats.csv, stay with `montecarlo.statistics`, which the
scenario suite shares.
"""

import os
from pathlib import Path

import numpy as np

from sweeps import studies


def write_results(
    out_dir: Path | str,
    names: list[str],
    refs: list[str],
    draws: dict[str, np.ndarray],
    i_ref: np.ndarray,
    i_key: np.ndarray,
    res: dict[str, np.ndarray],
    channels: tuple[str, ...],
) -> None:
    per_ctrl = []
    metric_names = sorted({k.split(".", 1)[1] for k in res if not k.endswith(".e")})
    n = len(i_ref)
    for name in names:
        cols = {
            "controller": np.full(n, name, object),
            "reference": np.asarray(refs, object)[i_ref],
            "seed": i_key,
        }
        for k, v in draws.items():  # the drawn gusts, montecarlo.RANGES
            cols[k] = v[i_key]
        for m in metric_names:
            key = f"{name}.{m}"
            if key in res:
                cols.update(studies.channel_columns(m, res[key], channels))
            else:  # counters of the G-controller: blank for the baselines
                width = 1 if len(channels) == 1 else len(channels)
                blank = np.full((n, width), "", object)
                cols.update(studies.channel_columns(m, blank, channels))
        per_ctrl.append(cols)
    merged = {k: np.concatenate([c[k] for c in per_ctrl]) for k in per_ctrl[0]}
    studies.write_csv(os.path.join(out_dir, "results.csv"), merged)


def plot(
    out_dir: Path | str,
    names: list[str],
    refs: list[str],
    i_ref: np.ndarray,
    res: dict[str, np.ndarray],
    t_band: np.ndarray,
) -> None:
    plt = studies.pyplot()
    os.makedirs(os.path.join(out_dir, "plots"), exist_ok=True)
    R = len(refs)
    fig, axs = plt.subplots(1, R, figsize=(5 * R, 3.8), squeeze=False)
    for r_i, ref in enumerate(refs):
        ax = axs[0, r_i]
        sel = i_ref == r_i
        vals = {}
        for name in names:
            v = np.asarray(res[f"{name}.rmse"], float).reshape(len(i_ref), -1).mean(1)[sel]
            vals[name] = v[~studies.failed_runs(res, f"{name}.")[sel] & np.isfinite(v)]
        every = np.concatenate(list(vals.values()))
        if every.size:
            bins = np.histogram_bin_edges(every, bins=50)  # shared bins: comparable bars
            for name, v in vals.items():
                ax.hist(v, bins=bins, alpha=0.5, label=f"{name} (n={v.size})")
            ax.set_yscale("log")  # the gust tail stays visible
        ax.set_title(f"RMSE, {ref}")
        ax.set_xlabel("RMSE")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "plots", "rmse_hist.png"), dpi=120)
    plt.close(fig)

    fig, axs = plt.subplots(R, 1, figsize=(10, 3.5 * R), squeeze=False)
    for r_i, ref in enumerate(refs):
        ax = axs[r_i, 0]
        sel = i_ref == r_i
        for name in names:
            e = np.asarray(res[f"{name}.e"], float)[sel][..., 0]
            e = e[~studies.failed_runs(res, f"{name}.")[sel]]
            if e.shape[0] == 0:
                continue
            lo, mid, hi = np.quantile(e, [0.05, 0.5, 0.95], axis=0)
            (line,) = ax.plot(t_band, mid, lw=1, label=f"{name} median")
            ax.fill_between(
                t_band, lo, hi, alpha=0.25, color=line.get_color(), label=f"{name} 5-95 %"
            )
        ax.set_title(f"error r - y over time, {ref}")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("r - y")
        ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "plots", "error_band.png"), dpi=120)
    plt.close(fig)
