"""Outputs of `python -m sweeps scenarios`: results.csv, stats.csv, table.md and the
per-class error-band plots (docs/scenarios.md)."""

import datetime
import os
import platform
from collections.abc import Sequence
from typing import Any

import numpy as np

from sweeps import controller_kinds, execution, montecarlo, studies
from sweeps.scenario_classes import CLASS_KEYS

LABEL = {n: k.label for n, k in controller_kinds.REGISTRY.items()}
#: table.md columns: (metric, heading)
TABLE = (
    ("rmse_before", "RMSE before"),
    ("rmse_after", "RMSE after"),
    ("rmse_late", "RMSE late"),
    ("peak_after", "peak |e| after"),
    ("recovery_time", "recovery s"),
)


def quantiles_with_inf(values: np.ndarray, failed: np.ndarray) -> dict[str, int | float]:
    """Median and 95 % quantile of a time that may be +inf (never recovered), over the
    non-failed runs, by the inverted CDF (no interpolation into inf); the count of inf."""
    v = values[~failed & ~np.isnan(values)]
    if v.size == 0:
        return {"q50": float("nan"), "q95": float("nan"), "n_inf": 0, "n": 0}
    q50, q95 = np.quantile(v, [0.5, 0.95], method="inverted_cdf")
    return {"q50": float(q50), "q95": float(q95), "n_inf": int(np.isinf(v).sum()), "n": int(v.size)}


class Report:
    def __init__(self, out_dir, names, classes, i_cls, i_seed, res, channels, draws, n):
        self.out_dir, self.names, self.classes = out_dir, names, classes
        self.i_cls, self.i_seed, self.res, self.channels = i_cls, i_seed, res, channels
        self.draws, self.n = draws, n

    def failed(self, name: str) -> np.ndarray:
        return studies.failed_runs(self.res, f"{name}.")

    def _values(self, name, metric, ch):
        v = np.asarray(self.res[f"{name}.{metric}"], float)
        return v.reshape(v.shape[0], -1)[:, min(ch, v.reshape(v.shape[0], -1).shape[1] - 1)]

    def write_results(self) -> None:
        res, N = self.res, len(self.i_cls)
        metric_names = sorted({k.split(".", 1)[1] for k in res if not k.endswith(".e")})
        keys = sorted({k for d in self.draws for k in d})
        parts = []
        for name in self.names:
            cols = {
                "controller": np.full(N, name, object),
                "class": np.asarray(self.classes, object)[self.i_cls],
                "seed": self.i_seed,
            }
            for k in keys:  # what each row drew (blank where its class has no such draw)
                col = np.full(N, "", object)
                for c_i, d in enumerate(self.draws):
                    if k in d:
                        sel = self.i_cls == c_i
                        col[sel] = d[k][self.i_seed[sel]]
                cols[k] = col
            for m in metric_names:
                key = f"{name}.{m}"
                if key in res:
                    cols.update(studies.channel_columns(m, res[key], self.channels))
                else:
                    width = 1 if len(self.channels) == 1 else len(self.channels)
                    cols.update(
                        studies.channel_columns(m, np.full((N, width), "", object), self.channels)
                    )
            parts.append(cols)
        merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        studies.write_csv(os.path.join(self.out_dir, "results.csv"), merged)

    def write_stats(self, metrics: Sequence[str]) -> dict[str, Any]:
        """stats.csv and {controller: {class: {channel: {metric: stats}}}}: quantiles over
        the seeds of the non-failed runs (`montecarlo.statistics`)."""
        rows, out = [], {}
        for name in self.names:
            failed = self.failed(name)
            for c_i, cls in enumerate(self.classes):
                sel = self.i_cls == c_i
                for ch_i, ch in enumerate(self.channels):
                    for m in metrics:
                        if f"{name}.{m}" not in self.res:
                            continue
                        v = self._values(name, m, ch_i)[sel]
                        s = montecarlo.statistics(v, failed[sel])
                        if m == "recovery_time":
                            q = quantiles_with_inf(v, failed[sel])
                            s.update(q50=q["q50"], q95=q["q95"], n_unrecovered=q["n_inf"])
                        s["n_diverged"] = int(np.asarray(self.res[f"{name}.diverged"])[sel].sum())
                        out.setdefault(name, {}).setdefault(cls, {}).setdefault(ch, {})[m] = s
                        rows.append(
                            {
                                "controller": name,
                                "class": cls,
                                "channel": ch,
                                "metric": m,
                                **{
                                    k: s.get(k, "")
                                    for k in (
                                        "n",
                                        "n_failed",
                                        "n_diverged",
                                        "n_undefined",
                                        "mean",
                                        "std",
                                        "q05",
                                        "q50",
                                        "q95",
                                        "worst",
                                    )
                                },
                                "n_unrecovered": s.get("n_unrecovered", ""),
                            }
                        )
        cols = {k: np.asarray([r[k] for r in rows], object) for k in rows[0]}
        studies.write_csv(os.path.join(self.out_dir, "stats.csv"), cols)
        return out

    def write_table(
        self, stats: dict[str, Any], meta: dict[str, Any], class_cfg: dict[str, dict[str, Any]]
    ) -> None:
        ch = self.channels[0]
        lines = [
            f"# Scenario suite: {meta['plant']}",
            "",
            f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC; "
            f"machine: {platform.machine()}, {os.cpu_count()} CPUs "
            f"({platform.processor() or platform.platform()})",
            f"- {meta['seeds']} seeds per class; horizon {meta['horizon_s']:g} s "
            f"(dt {meta['dt']:g} s); reference {meta['reference']}; wind: Dryden "
            f"{meta['turbulence']}; event at {meta['event_time']:g} s; windows "
            f"{meta['window']:g} s; recovery band |e| <= {meta['band'][0]:g} "
            f"(channel {ch})",
            f"- wall {meta['wall_s']:.1f} s (compile {meta['compile_s']:.1f} s, "
            f"chunks {meta['run_s']:.1f} s)",
            "",
            f"Channel {ch}; cells: median [5 %, 95 %] over the non-failed seeds. "
            "Recovery: median / 95 % (inf: still outside the band at the end); "
            "unrec.: seeds never back in the band; failed: diverged or blown up.",
            "",
            "| class | controller | " + " | ".join(h for _, h in TABLE) + " | unrec. | failed |",
            "|---|---|" + "---|" * (len(TABLE) + 2),
        ]
        for cls in self.classes:
            for name in self.names:
                s = stats[name][cls][ch]
                cells = []
                for m, _ in TABLE:
                    x = s[m]
                    if m == "recovery_time":
                        cells.append(f"{_fmt(x['q50'])} / {_fmt(x['q95'])}")
                    else:
                        cells.append(f"{_fmt(x['q50'])} [{_fmt(x['q05'])}, {_fmt(x['q95'])}]")
                unrec, failed = s["recovery_time"].get("n_unrecovered", 0), s["rmse"]["n_failed"]
                lines.append(
                    f"| {cls} | {LABEL.get(name, name)} | "
                    + " | ".join(cells)
                    + f" | {unrec} | {failed} |"
                )
        lines += ["", "Classes (non-neutral keys):", ""]
        for cls, c in class_cfg.items():
            lines.append(f"- {cls}: {describe(c)}")
        execution.atomic_write_text(os.path.join(self.out_dir, "table.md"), "\n".join(lines) + "\n")

    def plot(self, t_band: np.ndarray, t_event: float, window: float) -> None:
        plt = studies.pyplot()
        os.makedirs(os.path.join(self.out_dir, "plots"), exist_ok=True)
        for c_i, cls in enumerate(self.classes):
            fig, ax = plt.subplots(figsize=(9, 3.6))
            sel = self.i_cls == c_i
            for name in self.names:
                e = np.asarray(self.res[f"{name}.e"], float)[sel][..., 0]
                e = e[~self.failed(name)[sel]]
                if e.shape[0] == 0:
                    continue
                lo, mid, hi = np.quantile(e, [0.05, 0.5, 0.95], axis=0)
                (line,) = ax.plot(t_band, mid, lw=1, label=f"{LABEL.get(name, name)} median")
                ax.fill_between(t_band, lo, hi, alpha=0.25, color=line.get_color())
            ax.axvline(t_event, color="k", lw=0.8, ls="--", label="event")
            ax.axvspan(t_event - window, t_event, color="0.9", zorder=0)
            ax.axvspan(t_event, t_event + window, color="0.8", zorder=0)
            ax.set_title(f"{cls}: r - y ({self.channels[0]}), 5-95 % band over seeds")
            ax.set_xlabel("t (s)")
            ax.legend(fontsize=8, ncol=4)
            fig.tight_layout()
            fig.savefig(os.path.join(self.out_dir, "plots", f"class_{cls}.png"), dpi=110)
            plt.close(fig)


def describe(c: dict[str, Any]) -> str:
    """The non-neutral keys of a checked class table, as one line."""
    parts = []
    for k, default in CLASS_KEYS.items():
        v = c[k]
        if isinstance(v, np.ndarray):
            if np.all(v == np.asarray(default)[0]):
                continue
            v = v.tolist()
        elif v == default:
            continue
        parts.append(f"{k} = {v}")
    return ", ".join(parts) or "nothing (wind only)"


def _fmt(v):
    return "nan" if v != v else ("inf" if v == float("inf") else f"{v:.3g}")
