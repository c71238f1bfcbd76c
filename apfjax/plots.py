"""Success-rate heatmaps over two grid axes, one figure per combination of the others.

A figure is a PNG, SVG or PDF (``fmt``; PNG at ``dpi`` dots per inch, default 200).
Each cell shows its success rate; the colour bar is labelled; tick values are printed
as the terminal table prints them (4 significant digits: 472.9, not 472.871); an axis
whose values are not evenly spaced says so in its label ("w2 (log-spaced)", "sigma
(uneven spacing)"), since the cells are drawn evenly whatever the values; the title
names the sweep, the values the figure holds fixed (leaving out the parameters the
map's variant does not read) and the runs per cell.
"""

from __future__ import annotations

import itertools
import re
import textwrap
from pathlib import Path

import numpy as np

from apfjax.files import atomic_write
from apfjax.limits import is_number
from apfjax.params import UNUSED_BY_VARIANT
from apfjax.report import format_value

FORMATS = ("png", "svg", "pdf")
HEATMAP_DPI = 200
COLORBAR_LABEL = "success rate"
DEFAULT_VARIANT = "adaptive"
SPACING_NOTE = {"log": "log-spaced", "uneven": "uneven spacing"}
FONT_SIZE = 8  # points: ticks, cell text, title and labels
# Written figures do not depend on when they were written (SVG ids, PDF dates), and
# SVG / PDF text stays text (searchable, editable), not outlines or Type 3 glyphs.
_RC = {"svg.fonttype": "none", "svg.hashsalt": "apfjax", "pdf.fonttype": 42}
_METADATA = {"png": None, "svg": {"Date": None}, "pdf": {"CreationDate": None}}


def _label(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text)


def _check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ValueError(f"heatmap format {fmt!r}: must be one of {', '.join(FORMATS)}")
    return fmt


def tick_labels(values) -> list[str]:
    """The axis values as the terminal table prints them (:func:`apfjax.report.format_value`:
    4 significant digits), with more digits only where 4 would print two values alike."""
    labels = [format_value(v) for v in values]
    if len(set(labels)) < len(set(values)):
        for digits in range(5, 18):
            labels = [f"{v:.{digits}g}" if isinstance(v, (float, np.floating)) else str(v) for v in values]
            if len(set(labels)) == len(set(values)):
                break
    return labels


def axis_spacing(values) -> str:
    """``"linear"`` (evenly spaced; also any two values), ``"log"`` (evenly spaced in log)
    or ``"uneven"`` for numeric axis values; ``""`` for categories (variant, restore)."""
    if not len(values) or not all(is_number(v) for v in values):
        return ""
    v = np.asarray(values, dtype=float)
    if len(v) < 3:
        return "linear"
    d = np.diff(v)
    if d[0] != 0 and np.allclose(d, d[0], rtol=1e-6, atol=0.0):
        return "linear"
    if np.all(v > 0):
        dl = np.diff(np.log(v))
        if dl[0] != 0 and np.allclose(dl, dl[0], rtol=1e-6, atol=0.0):
            return "log"
    return "uneven"


def axis_label(name: str, values) -> str:
    """``name``, with "(log-spaced)" or "(uneven spacing)" when the values are not evenly spaced."""
    note = SPACING_NOTE.get(axis_spacing(values))
    return f"{name} ({note})" if note else name


def map_variant(fixed: dict, fixed_params: dict, x: str | None, y: str | None) -> str | None:
    """The variant of every cell of a map (its fixed axes, else ``fixed_params``, else
    "adaptive"); ``None`` when the variant is a plotted axis (both on one map)."""
    if "variant" in (x, y):
        return None
    return fixed.get("variant", fixed_params.get("variant", DEFAULT_VARIANT))


def heatmap_title(title: str, fixed: dict, fixed_params: dict, x: str | None, y: str | None, runs: np.ndarray,
                  axes: list[tuple[str, tuple]] | None = None, width: int = 80) -> str:
    """The figure's title lines: the sweep, the values held fixed (grid axes first, then
    ``fixed_params``; not the parameters the map's variant does not read), the runs per
    cell. No empty line when nothing is fixed; lines wrapped at ``width`` characters."""
    values = dict(axes or ())
    variant = map_variant(fixed, fixed_params, x, y)
    unused = set(UNUSED_BY_VARIANT.get(variant, ()))
    shown = {**fixed, **{k: v for k, v in fixed_params.items() if k not in (x, y) and k not in fixed}}
    parts = []
    for k, v in shown.items():
        if k in unused:
            continue
        if k in values and v in values[k]:  # as its axis's ticks would print it
            text = tick_labels(values[k])[list(values[k]).index(v)]
        else:
            text = format_value(v)
        parts.append(f"{k}={text}")
    lines = [f"{title}: success rate" if title else "success rate"]
    if parts:
        lines += textwrap.wrap(", ".join(parts), width=width, break_on_hyphens=False)
    counts = runs[runs > 0]
    lo, hi = (int(counts.min()), int(counts.max())) if counts.size else (0, 0)
    per_cell = f"{hi} runs per cell" if lo == hi else f"{lo}-{hi} runs per cell"
    ignored = [a for a in (x, y) if a in unused]
    if ignored:
        per_cell += f"; {variant} does not use {' or '.join(ignored)}"
    lines += textwrap.wrap(per_cell, width=width, break_on_hyphens=False)
    return "\n".join(lines)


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


def heatmap_name(fixed: dict, fmt: str = "png") -> str:
    """File name of the heatmap that holds the axes in ``fixed`` at those values."""
    _check_format(fmt)
    return _slug("success" + ("_" + "_".join(f"{k}={_label(v)}" for k, v in fixed.items()) if fixed else "") + f".{fmt}")


def heatmap_names(axes: list[tuple[str, tuple]], x: str | None, y: str | None, fmt: str = "png") -> list[str]:
    """The file names :func:`write_heatmaps` writes (same ``fmt``), in order, without drawing anything."""
    _check_format(fmt)
    others = [(n, v) for n, v in axes if n not in (x, y)]
    return [heatmap_name(dict(zip((n for n, _ in others), combo)), fmt) for combo in itertools.product(*(v for _, v in others))]


def _draw(fig, rate, xs, ys, x, y, title_text, xlabel, ylabel):
    from matplotlib import colormaps

    ax = fig.add_subplot()
    cmap = colormaps["viridis"].with_extremes(bad="lightgrey")
    im = ax.imshow(rate, origin="lower", cmap=cmap, vmin=0.0, vmax=1.0, aspect="auto")
    for i in range(rate.shape[0]):
        for j in range(rate.shape[1]):
            if np.isfinite(rate[i, j]):
                ax.text(j, i, f"{rate[i, j]:.2f}", ha="center", va="center", fontsize=FONT_SIZE,
                        color="black" if rate[i, j] > 0.6 else "white")
            else:
                ax.text(j, i, "no runs", ha="center", va="center", fontsize=FONT_SIZE - 1, color="black")
    ax.tick_params(labelsize=FONT_SIZE)
    if x:
        labels = tick_labels(xs)
        cell_pt = 72 * (fig.get_figwidth() - 1.6) / len(xs)  # about the width of one column
        long = max(map(len, labels)) * 0.6 * FONT_SIZE > 0.85 * cell_pt
        ax.set_xticks(range(len(xs)), labels, rotation=30 if long else 0, ha="right" if long else "center",
                      rotation_mode="anchor" if long else "default")
        ax.set_xlabel(xlabel, fontsize=FONT_SIZE)
    else:
        ax.set_xticks([])
    if y:
        ax.set_yticks(range(len(ys)), tick_labels(ys))
        ax.set_ylabel(ylabel, fontsize=FONT_SIZE)
    else:
        ax.set_yticks([])  # a one-row grid: no value to label
    ax.set_title(title_text, fontsize=FONT_SIZE)
    # As tall as the map and about 0.15 inch wide: the bar's length over width is its aspect.
    map_height = fig.get_figheight() - 0.75 - 0.16 * (title_text.count("\n") + 1)
    cb = fig.colorbar(im, ax=ax, aspect=max(4.0, map_height / 0.15), pad=0.02)
    cb.set_label(COLORBAR_LABEL, fontsize=FONT_SIZE)
    cb.ax.tick_params(labelsize=FONT_SIZE - 1)
    if len(ys) == 1:
        cb.set_ticks([0.0, 0.5, 1.0])


def write_heatmaps(folder: Path, rows: list[dict], axes: list[tuple[str, tuple]], x: str | None, y: str | None,
                   fixed_params: dict, title: str, *, fmt: str = "png", dpi: int = HEATMAP_DPI) -> list[Path]:
    """Write one figure per combination of the non-plotted axes; returns the paths, named
    as :func:`heatmap_names` (same ``fmt``) lists them.

    ``fmt``: "png", "svg" or "pdf"; ``dpi``: PNG resolution (an SVG or PDF is vector
    graphics, with the same layout). ``fixed_params``: the sweep's constant parameters.
    """
    import matplotlib
    from matplotlib.figure import Figure

    _check_format(fmt)
    if not is_number(dpi) or isinstance(dpi, (float, np.floating)) or dpi <= 0:
        raise ValueError(f"heatmap dpi {dpi!r}: must be a positive whole number")
    folder.mkdir(parents=True, exist_ok=True)
    values = dict(axes)
    xs = values[x] if x else ("",)
    ys = values[y] if y else ("",)
    xlabel = axis_label(x, xs) if x else ""
    ylabel = axis_label(y, ys) if y else ""
    w = max(4.2, 1.6 + 0.75 * len(xs))
    width_chars = int((w - 0.3) * 72 / (0.56 * FONT_SIZE))  # title characters that fit the figure's width
    paths = []
    with matplotlib.rc_context(_RC):
        for fixed, rate, runs in heatmap_groups(rows, axes, x, y):
            title_text = heatmap_title(title, fixed, fixed_params, x, y, runs, axes, width=width_chars)
            title_lines = title_text.count("\n") + 1
            h = max(2.4, 1.0 + 0.45 * len(ys) + 0.16 * title_lines + (0.3 if y or x else 0.0))
            fig = Figure(figsize=(w, h), dpi=dpi, layout="constrained")
            _draw(fig, rate, xs, ys, x, y, title_text, xlabel, ylabel)
            path = folder / heatmap_name(fixed, fmt)
            with atomic_write(path) as tmp:
                fig.savefig(tmp, format=fmt, dpi=dpi, metadata=_METADATA[fmt])
            paths.append(path)
    return paths
