"""PNG figures of the reports and of Fig. 3 (matplotlib, `pip install -e .[report]`).

Every function takes plain numbers (rows of `ablation.row_values`, episode records) and writes one
PNG; they never read run folders themselves.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

SR_COLOR, SPL_COLOR = "#377EB8", "#E41A1C"
RETENTION_STYLE = {  # label prefix -> (colour, marker)
    "Nav.": ("#E41A1C", "o"),
    "Hybrid Inc. (8+24)": ("#377EB8", "s"),
    "Hybrid Inc. (8+48)": ("#377EB8", "D"),
    "GHOST": ("#4DAF4A", "^"),
    "InfiniteVGGT": ("#984EA3", "p"),
}


def _pyplot():
    try:
        import matplotlib
    except ImportError as exc:
        raise ImportError("plots need matplotlib: pip install -e '.[report]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fusion_dot_plot(rows: list[dict[str, Any]], path: str | Path) -> Path:
    """Fig. 3(a): per fusion variant, SPL (hollow) and SR (filled) joined by a line, in percent."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.0, 0.5 + 0.45 * len(rows)), dpi=120)
    for i, r in enumerate(reversed(rows)):
        sr, spl = r["SR"] or 0.0, r["SPL"] or 0.0
        ax.plot([spl, sr], [i, i], color="#999999", lw=1.2, zorder=1)
        ax.scatter([sr], [i], color=SR_COLOR, s=36, zorder=2, label="SR" if i == 0 else None)
        ax.scatter([spl], [i], facecolor="white", edgecolor=SPL_COLOR, s=36, lw=1.4, zorder=2,
                   label="SPL" if i == 0 else None)
        ax.annotate(f"{sr:.1f}", (sr, i), xytext=(6, 0), textcoords="offset points", va="center", fontsize=8)
        ax.annotate(f"{spl:.1f}", (spl, i), xytext=(-6, 0), textcoords="offset points", va="center", ha="right",
                    fontsize=8)
    ax.set_yticks(range(len(rows)), [r["label"] for r in reversed(rows)])
    ax.set_xlabel("%")
    ax.set_title("(a) Geometry fusion", loc="left", fontsize=10, fontweight="bold")
    ax.grid(axis="x", color="#E5E5E5")
    ax.margins(x=0.2, y=0.3)
    ax.legend(loc="lower right", fontsize=8, frameon=False)
    fig.tight_layout()
    return _save(fig, path)


def retention_memory_plot(rows: list[dict[str, Any]], path: str | Path) -> Path:
    """Fig. 3(b): SR and SPL vs mean allocated memory (MB) of each retention row; the navigation
    budgets are joined by a line."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 3.2), dpi=120)
    probe = next((r["alloc_probe"] for r in rows if r.get("alloc_probe")), None)
    xlabel = {"cuda_allocated_mb": "mean allocated GPU memory (MB)",
              "cpu_live_tensors_mb": "mean live CPU tensor memory (MB)"}.get(probe, "mean allocated memory (MB)")
    for ax, metric in zip(axes, ("SR", "SPL"), strict=True):
        nav = [r for r in rows if r["label"].startswith("Nav.") and r["Alloc."] is not None]
        if nav:
            ax.plot([r["Alloc."] for r in nav], [r[metric] for r in nav], color=RETENTION_STYLE["Nav."][0], lw=1.5,
                    marker="o", label="Nav. (budgets)")
            for r in nav:
                ax.annotate(r["label"].split()[-1], (r["Alloc."], r[metric]), xytext=(4, 4),
                            textcoords="offset points", fontsize=7)
        for r in rows:
            if r["label"].startswith("Nav.") or r["Alloc."] is None:
                continue
            color, marker = RETENTION_STYLE.get(r["label"], ("#555555", "x"))
            ax.scatter([r["Alloc."]], [r[metric]], color=color, marker=marker, s=40, label=r["label"])
        _label_axes(ax, xlabel, f"{metric} (%)")
    axes[0].set_title("(b) Retention: accuracy and memory", loc="left", fontsize=10, fontweight="bold")
    axes[1].legend(fontsize=7, frameon=False, loc="best")
    fig.tight_layout()
    return _save(fig, path)


def memory_heatmap(held: list[list[float]], path: str | Path) -> Path:
    """Which frames' tokens the GFM-KV memory held: rows = agent steps, columns = frames, colour =
    fraction of the frame's tokens retained over layers and heads (white = evicted)."""
    import numpy as np

    plt = _pyplot()
    n = len(held)
    grid = np.full((n, n), np.nan)
    for t, row in enumerate(held):
        grid[t, : len(row)] = row
    fig, ax = plt.subplots(figsize=(4.2, 3.6), dpi=110)
    image = ax.imshow(grid, origin="upper", aspect="auto", cmap="viridis", vmin=0.0, vmax=1.0, interpolation="nearest")
    _label_axes(ax, "frame", "step", grid=False)
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04).set_label("fraction of tokens held", fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def series_plot(values: list[float], ylabel: str, path: str | Path, steps: list[int] | None = None) -> Path:
    """A per-step line (e.g. GFM-KV MB or distance to goal) of one episode."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.2, 2.2), dpi=110)
    ax.plot(steps if steps is not None else range(len(values)), values, color=SR_COLOR, lw=1.3)
    _label_axes(ax, "step", ylabel)
    fig.tight_layout()
    return _save(fig, path)


def episodes_plot(series: list[tuple[list[int], list[float]]], ylabel: str, path: str | Path,
                  hline: float | None = None) -> Path:
    """One line per episode (steps, values), e.g. distance to goal or GFM-KV MB over the episode;
    `hline` marks a threshold (the 3 m success distance)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.6, 2.6), dpi=110)
    for steps, values in series:
        ax.plot(steps, values, lw=1.0, alpha=0.7)
    if hline is not None:
        ax.axhline(hline, color=SPL_COLOR, lw=1.0, ls="--")
    _label_axes(ax, "step", ylabel)
    fig.tight_layout()
    return _save(fig, path)


def _label_axes(ax, xlabel: str, ylabel: str, grid: bool = True) -> None:
    """The small-print axis labels, ticks and light grid that the report's plots share."""
    ax.set_xlabel(xlabel, fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.tick_params(labelsize=7)
    if grid:
        ax.grid(color="#E5E5E5")


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path
