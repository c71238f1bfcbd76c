"""Success-rate heatmaps (PNG) over two grid axes, one per combination of the others."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import numpy as np

from apfjax.files import atomic_write

HEATMAP_DPI = 100


def _label(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text)


def heatmap_groups(rows: list[dict], axes: list[tuple[str, tuple]], x: str | None, y: str | None):
    """Yield (fixed {axis: value}, grid (ny, nx) of success rates, runs (ny, nx)) per
    combination of the axes other than ``x`` and ``y``. ``rows``: summary rows."""
    by_point = {tuple(r[name] for name, _ in axes): r for r in rows}
    names = [n for n, _ in axes]
    values = dict(axes)
    others = [n for n in names if n not in (x, y)]
    xs = values[x] if x else (None,)
    ys = values[y] if y else (None,)
    for combo in itertools.product(*(values[n] for n in others)):
        fixed = dict(zip(others, combo))
        rate = np.full((len(ys), len(xs)), np.nan)
        runs = np.zeros((len(ys), len(xs)), dtype=int)
        for i, yv in enumerate(ys):
            for j, xv in enumerate(xs):
                point = {**fixed, **({x: xv} if x else {}), **({y: yv} if y else {})}
                r = by_point.get(tuple(point[n] for n in names))
                if r is not None:
                    rate[i, j] = r["success_rate"]
                    runs[i, j] = r["runs"]
        yield fixed, rate, runs


def heatmap_name(fixed: dict) -> str:
    """File name of the heatmap that holds the axes in ``fixed`` at those values."""
    return _slug("success" + ("_" + "_".join(f"{k}={_label(v)}" for k, v in fixed.items()) if fixed else "") + ".png")


def heatmap_names(axes: list[tuple[str, tuple]], x: str | None, y: str | None) -> list[str]:
    """The file names :func:`write_heatmaps` writes, in order, without drawing anything."""
    others = [(n, v) for n, v in axes if n not in (x, y)]
    return [heatmap_name(dict(zip((n for n, _ in others), combo))) for combo in itertools.product(*(v for _, v in others))]


def write_heatmaps(folder: Path, rows: list[dict], axes: list[tuple[str, tuple]], x: str | None, y: str | None,
                   fixed_params: dict, title: str) -> list[Path]:
    """Write one PNG per combination of the non-plotted axes; returns the paths.

    Each cell shows the success rate; axis values are the tick labels; the title names
    the sweep, the values the image holds fixed and the runs per cell.
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    values = dict(axes)
    xs = values[x] if x else ("",)
    ys = values[y] if y else ("",)
    paths = []
    for fixed, rate, runs in heatmap_groups(rows, axes, x, y):
        w = max(4.0, 1.0 + 0.75 * len(xs))
        h = max(3.0, 1.6 + 0.5 * len(ys))
        fig, ax = plt.subplots(figsize=(w, h), dpi=HEATMAP_DPI)
        im = ax.imshow(rate, origin="lower", cmap="viridis", vmin=0.0, vmax=1.0, aspect="auto")
        for i in range(rate.shape[0]):
            for j in range(rate.shape[1]):
                if np.isfinite(rate[i, j]):
                    ax.text(j, i, f"{rate[i, j]:.2f}", ha="center", va="center", fontsize=8,
                            color="black" if rate[i, j] > 0.6 else "white")
        ax.set_xticks(range(len(xs)), [_label(v) for v in xs])
        ax.set_yticks(range(len(ys)), [_label(v) for v in ys])
        ax.set_xlabel(x or "")
        ax.set_ylabel(y or "")
        n = int(runs.max()) if runs.size else 0
        shown = {**{k: v for k, v in fixed_params.items() if k not in (x, y)}, **fixed}
        sub = ", ".join(f"{k}={_label(v)}" for k, v in shown.items())
        ax.set_title(f"{title}: success rate\n{sub}\n{n} runs per cell", fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
        fig.tight_layout()
        path = folder / heatmap_name(fixed)
        with atomic_write(path) as tmp:
            fig.savefig(tmp)
        plt.close(fig)
        paths.append(path)
    return paths
