"""PNG plots beside the tables: per-scene bars (ours vs the paper) and depth-error histograms."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["scene_bar_chart", "error_histogram", "ablation_bar_chart"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path | str) -> Path:
    """Lay out, write (creating the folder) and close a figure."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def scene_bar_chart(result: dict, path: Path | str) -> Path:
    """Grouped bars per scene (+ average): ours and every paper column that has per-scene numbers."""
    plt = _plt()
    metric = result["metric"]
    rows = [r for r in result["scenes"]] + [result["average"]]
    labels = [r["label"] for r in rows]
    series = {"ours": [(r.get("metrics") or {}).get(metric) for r in rows]}
    for m in result.get("paper_columns", []):
        vals = [r.get("paper", {}).get(m) for r in rows]
        if any(v is not None for v in vals):
            series[f"paper {m}"] = vals
    n = len(series)
    x = np.arange(len(labels))
    w = 0.8 / max(n, 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * len(labels) * n + 2), 4.0))
    for i, (name, vals) in enumerate(series.items()):
        y = np.array([np.nan if v is None else v for v in vals], np.float64)
        ax.bar(x + (i - (n - 1) / 2) * w, y, w, label=name)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=60 if len(labels) > 6 else 0, ha="right" if len(labels) > 6 else "center",
                       fontsize=8)
    unit = f" ({result['unit']})" if result.get("unit") else ""
    arrow = "higher is better" if result.get("higher_is_better") else "lower is better"
    ax.set_ylabel(f"{metric}{unit}")
    ax.set_title(f"{result['benchmark']}: {metric} per scene ({arrow})")
    ax.legend(fontsize=8)
    return _save(fig, path)


def error_histogram(errors: dict[str, np.ndarray], path: Path | str, unit: str = "m", bins: int = 80,
                    clip: float | None = 20.0, title: str = "depth error (prediction - LiDAR)") -> Path:
    """Histogram of signed depth errors, one line per scene plus all scenes pooled (density)."""
    plt = _plt()
    pooled = np.concatenate([np.asarray(e, np.float64) for e in errors.values()]) if errors else np.zeros(0)
    lim = clip if clip is not None else (float(np.abs(pooled).max()) if pooled.size else 1.0)
    edges = np.linspace(-lim, lim, bins + 1)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].hist(np.clip(pooled, -lim, lim), bins=edges, color="tab:blue", alpha=0.8)
    ax[0].set_title(f"{title}, all scenes")
    ax[0].set_xlabel(f"error ({unit}), clipped to +-{lim:g}")
    ax[0].set_yscale("log")
    centers = 0.5 * (edges[1:] + edges[:-1])
    for name, e in errors.items():
        h, _ = np.histogram(np.clip(e, -lim, lim), bins=edges, density=True)
        ax[1].plot(centers, h, lw=0.8, label=name)
    ax[1].set_title("per scene (density)")
    ax[1].set_xlabel(f"error ({unit})")
    if len(errors) <= 12:
        ax[1].legend(fontsize=6)
    return _save(fig, path)


def ablation_bar_chart(header: Sequence[str], rows: Sequence[Sequence], path: Path | str) -> Path:
    """Ours vs paper per ablation variant (the last two columns of :func:`tables.ablation_table`'s raw rows
    are ``metric`` and ``paper metric``, at positions -3 and -1)."""
    plt = _plt()
    names = [str(r[0]) for r in rows]
    ours = np.array([np.nan if r[-3] is None else r[-3] for r in rows], np.float64)
    paper = np.array([np.nan if r[-1] is None else r[-1] for r in rows], np.float64)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(max(5.0, 0.9 * len(names) + 2), 3.8))
    ax.bar(x - 0.2, ours, 0.4, label="ours")
    ax.bar(x + 0.2, paper, 0.4, label="paper")
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(str(header[-3]))
    ax.legend(fontsize=8)
    return _save(fig, path)
