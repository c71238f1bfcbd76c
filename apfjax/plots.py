"""Heatmaps of any summary metric over two grid axes, one figure per combination of the others.

A figure is a PNG, SVG or PDF (``fmt``; PNG at ``dpi`` dots per inch, default 200).
What is drawn is chosen first (:func:`choose_maps`, a :class:`Map` per figure: metric,
scenario source, variant, plotted and fixed axes), so that the file names are known
before anything is drawn. Each variant is drawn over the axes it reads (a map's x or y
axis that its variant ignores is replaced by its own swept axes). Each cell shows its
value (rates on a fixed 0-1 scale, other metrics on one scale shared by all of that
metric's maps); the colour bar is labelled; tick values are printed as the terminal table
prints them (4 significant digits: 472.9, not 472.871); an axis whose values are not
evenly spaced says so in its label ("w2 (log-spaced)", "sigma (uneven spacing)"), since
the cells are drawn evenly whatever the values; the title names the sweep, the metric,
the source, the values the figure holds fixed (leaving out the parameters the map's
variant does not read) and the runs per cell.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
import textwrap
from pathlib import Path

import numpy as np

from apfjax.files import atomic_write
from apfjax.limits import is_number
from apfjax.params import UNUSED_BY_VARIANT
from apfjax.tables import format_value

FORMATS = ("png", "svg", "pdf")
HEATMAP_DPI = 200
DEFAULT_METRICS = ("success_rate", "collision_rate", "timeout_rate", "success_rate_feasible")
DEFAULT_VARIANT = "adaptive"
SPACING_NOTE = {"log": "log-spaced", "uneven": "uneven spacing"}
FONT_SIZE = 8  # points: ticks, cell text, title and labels
# Written figures do not depend on when they were written (SVG ids, PDF dates), and
# SVG / PDF text stays text (searchable, editable), not outlines or Type 3 glyphs.
_RC = {"svg.fonttype": "none", "svg.hashsalt": "apfjax", "pdf.fonttype": 42}
_METADATA = {"png": None, "svg": {"Date": None}, "pdf": {"CreationDate": None}}


def _label(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def slug(text: str) -> str:
    """``text`` as a file name: runs of anything but ASCII letters, digits and ``._=-`` become ``_``."""
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text)


def _check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ValueError(f"heatmap format {fmt!r}: must be one of {', '.join(FORMATS)}")
    return fmt


def tick_labels(values) -> list[str]:
    """The axis values as the terminal table prints them (:func:`apfjax.tables.format_value`:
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


def is_rate(metric: str) -> bool:
    """Rates and their interval bounds lie in [0, 1] and are drawn on that fixed scale."""
    return metric.endswith(("_rate", "_rate_feasible", "_rate_clean", "_ci_low", "_ci_high"))


def metric_label(metric: str) -> str:
    """``success_rate_feasible`` -> ``success rate feasible``, ``mean_barn_score`` -> ``mean
    BARN score`` (colour bars and titles)."""
    return " ".join("BARN" if word == "barn" else word for word in metric.split("_"))


LOWER_IS_BETTER = ("collision_rate", "timeout_rate", "median_steps_success", "median_time_success", "median_path_ratio_success",
                   "median_optimality_success", "below_reference_runs", "cut_runs")


def lower_is_better(metric: str) -> bool:
    """Whether a lower value of a summary metric (or of its interval bounds) is better: the
    failure rates, the medians of successes' steps, time, path ratio and optimality, the counts
    of runs that cut corners."""
    return metric.split("_ci_")[0] in LOWER_IS_BETTER


def colour_rule(metric: str) -> str:
    """The heatmaps' one colour rule, as their colour bars say it: yellow is better on
    every map (viridis, reversed where lower is better)."""
    return f"{metric_label(metric)} ({'lower' if lower_is_better(metric) else 'higher'} is better: yellow)"


def heatmap_title(title: str, fixed: dict, fixed_params: dict, x: str | None, y: str | None, runs: np.ndarray,
                  axes: list[tuple[str, tuple]] | None = None, width: int = 80, metric: str = "success_rate",
                  source: str | None = None) -> str:
    """The figure's title lines: the sweep and metric (and scenario source), the values
    held fixed (grid axes first, then ``fixed_params``; not the parameters the map's
    variant does not read), the runs per cell. No empty line when nothing is fixed; lines
    wrapped at ``width`` characters."""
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
    what = metric_label(metric) + (f", source {source}" if source else "")
    lines = [f"{title}: {what}" if title else what]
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


@dataclasses.dataclass(frozen=True)
class Map:
    """One figure: ``metric`` over ``x`` (columns) and ``y`` (rows) at the ``fixed`` axis
    values (``variant`` included when swept), for scenario ``source`` (None: every source
    pooled, in a sweep of one source; else a label or "all")."""

    metric: str
    source: str | None
    variant: str
    fixed: dict
    axes: tuple  # ((name, values), ...) every axis swept for this map's variant
    x: str | None
    y: str | None

    def name(self, fmt: str = "png") -> str:
        _check_format(fmt)
        parts = [self.metric] + ([f"source={self.source}"] if self.source else []) + [f"{k}={_label(v)}" for k, v in self.fixed.items()]
        return slug("_".join(parts) + f".{fmt}")


def choose_maps(groups: list[tuple[str, dict, list]], x: str | None, y: str | None, metrics=DEFAULT_METRICS,
                sources: list[str] | None = None, pooled: str = "all") -> list[Map]:
    """Every figure to draw, in order: per variant group, metric, source, then combination
    of the non-plotted axes.

    groups: (variant, fixed {axis: value} naming it ("variant" when swept, else empty),
    axes [(name, values)] swept for it). A variant that does not read ``x`` or ``y`` is
    drawn over its own swept numeric axes instead; a variant with no swept axis gets no
    map. sources: the scenario sources' labels (two or more: a map per source and one
    pooling them, labelled ``pooled``).
    """
    out = []
    labels = [pooled, *sources] if sources and len(sources) > 1 else [None]
    for variant, named, axes in groups:
        names = [n for n, _ in axes]
        own = [n for n, v in axes if all(is_number(e) for e in v) and n != "K"] or names
        mx = x if x in names else None
        my = y if y in names else None
        spare = [n for n in own if n not in (mx, my)]
        if mx is None and spare:
            mx = spare.pop(0)
        if my is None and y is not None and spare and len(dict(axes)[spare[0]]) > 1:  # y ignored by this variant
            my = spare.pop(0)
        if mx is None and my is None:
            continue
        others = [(n, v) for n, v in axes if n not in (mx, my)]
        for metric in metrics:
            for source in labels:
                for combo in itertools.product(*(v for _, v in others)):
                    fixed = {**named, **dict(zip((n for n, _ in others), combo))}
                    out.append(Map(metric, source, variant, fixed, tuple(axes), mx, my))
    return out


class RowIndex:
    """Summary rows found by map cell: indexed once for each set of map axes (a sweep's
    maps share a few), not scanned once a map."""

    def __init__(self, rows: list[dict]):
        self.rows = rows
        self._by: dict = {}

    def row(self, m: Map, point: dict) -> dict | None:
        """The row of map ``m``'s source and variant at ``point`` ({axis: value}), or None."""
        keys = tuple(n for n, _ in m.axes)
        if keys not in self._by:
            self._by[keys] = {(r.get("source", "all"), r.get("variant"), *(r.get(k) for k in keys)): r for r in self.rows}
        by, at = self._by[keys], tuple(point[k] for k in keys)
        found = by.get((m.source or "all", m.variant, *at))
        return found if found is not None else by.get((m.source or "all", None, *at))  # rows that name no variant


def cell_runs(row: dict, metric: str) -> int:
    """The runs a map cell of ``metric`` counts in summary ``row`` (a rate among feasible
    scenarios counts those)."""
    return row["feasible_runs"] if metric.endswith("_feasible") and "feasible_runs" in row else row["runs"]


def map_rows(rows: list[dict], m: Map, index: RowIndex | None = None) -> list[list]:
    """(ny, nx) the summary row of each cell of map ``m`` (None: no run); ``index``: a
    :class:`RowIndex` of ``rows`` to share over maps."""
    index = index or RowIndex(rows)
    values = dict(m.axes)
    xs = values[m.x] if m.x else (None,)
    ys = values[m.y] if m.y else (None,)
    return [[index.row(m, {**m.fixed, **({m.x: xv} if m.x else {}), **({m.y: yv} if m.y else {})}) for xv in xs] for yv in ys]


def map_cells(rows: list[dict], m: Map, index: RowIndex | None = None):
    """(values (ny, nx), runs (ny, nx)) of map ``m`` from summary ``rows`` (NaN: no run)."""
    cells = map_rows(rows, m, index)
    grid = np.full((len(cells), len(cells[0])), np.nan)
    runs = np.zeros(grid.shape, dtype=int)
    for i, line in enumerate(cells):
        for j, r in enumerate(line):
            if r is not None:
                value = r.get(m.metric)
                grid[i, j] = math.nan if value is None else float(value)
                runs[i, j] = cell_runs(r, m.metric)
    return grid, runs


@dataclasses.dataclass
class _Drawn:
    """A drawn heatmap figure and the artists that change from map to map of one layout."""

    fig: object
    image: object
    cells: list  # [[Text]] (ny, nx)
    title: object
    scale: tuple
    background: object = None  # PNG: the figure drawn without the parts that change (for blitting)

    def changing(self) -> list:
        """The artists that change from map to map, in drawing order (the spines after the
        image they border)."""
        ax = self.image.axes
        return [self.image, *ax.spines.values(), *(t for row in self.cells for t in row), self.title]

    def save_background(self) -> None:
        """Draw the figure once without :meth:`changing` and keep the pixels."""
        parts = self.changing()
        title_at = self.title.get_position()  # an axes' draw moves a hidden title (its extent is empty) off the figure
        for a in parts:
            a.set_visible(False)
        self.fig.canvas.draw()
        self.background = self.fig.canvas.copy_from_bbox(self.fig.bbox)
        for a in parts:
            a.set_visible(True)
        self.title.set_position(title_at)

    def blit_png(self, path, metadata) -> None:
        """Write the current map as PNG: the kept background with the changing parts drawn on it."""
        from matplotlib import image as mimage

        canvas = self.fig.canvas
        canvas.restore_region(self.background)
        for a in self.changing():
            self.fig.draw_artist(a)
        mimage.imsave(path, np.asarray(canvas.buffer_rgba()), format="png", origin="upper", dpi=self.fig.dpi,
                      metadata=metadata)


def _cell_text(text, v, lo, hi, rate, reverse: bool = False) -> None:
    """Set a cell's text to its value (or "no value"), in the colour that reads on it
    (``reverse``: the colour map runs the other way, light at ``lo``)."""
    if np.isfinite(v):
        light = ((hi - v) if reverse else (v - lo)) / (hi - lo) > 0.6 if hi > lo else False
        text.set_text(f"{v:.2f}" if rate else format_value(v))
        text.set_fontsize(FONT_SIZE)
        text.set_color("black" if light else "white")
    else:
        text.set_text("no value")
        text.set_fontsize(FONT_SIZE - 1)
        text.set_color("black")


def _draw(fig, grid, xs, ys, x, y, title_text, xlabel, ylabel, metric, scale) -> _Drawn:
    from matplotlib import colormaps

    ax = fig.add_subplot()
    reverse = lower_is_better(metric)
    cmap = colormaps["viridis_r" if reverse else "viridis"].with_extremes(bad="lightgrey")
    lo, hi = scale
    im = ax.imshow(grid, origin="lower", cmap=cmap, vmin=lo, vmax=hi, aspect="auto", interpolation="nearest")
    rate = is_rate(metric)
    cells = []
    for i in range(grid.shape[0]):
        row = []
        for j in range(grid.shape[1]):
            text = ax.text(j, i, "", ha="center", va="center")
            _cell_text(text, grid[i, j], lo, hi, rate, reverse)
            row.append(text)
        cells.append(row)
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
    title = ax.set_title(title_text, fontsize=FONT_SIZE)
    # As tall as the map and about 0.15 inch wide: the bar's length over width is its aspect.
    map_height = fig.get_figheight() - 0.75 - 0.16 * (title_text.count("\n") + 1)
    cb = fig.colorbar(im, ax=ax, aspect=max(4.0, map_height / 0.15), pad=0.02)
    cb.set_label(colour_rule(metric), fontsize=FONT_SIZE)
    cb.ax.tick_params(labelsize=FONT_SIZE - 1)
    if len(ys) == 1 and rate:
        cb.set_ticks([0.0, 0.5, 1.0])
    return _Drawn(fig, im, cells, title, scale)


def _redraw(drawn: _Drawn, grid, title_text, metric) -> None:
    """Put another map of the same layout into ``drawn``: its cells and its title."""
    drawn.image.set_data(grid)
    lo, hi = drawn.scale
    for i, row in enumerate(drawn.cells):
        for j, text in enumerate(row):
            _cell_text(text, grid[i, j], lo, hi, is_rate(metric), lower_is_better(metric))
    drawn.title.set_text(title_text)


def metric_scales(rows: list[dict], metrics) -> dict:
    """{metric: (lo, hi)}: [0, 1] for rates, else the finite range over ``rows``."""
    out = {}
    for metric in metrics:
        if is_rate(metric):
            out[metric] = (0.0, 1.0)
            continue
        v = np.array([r.get(metric) for r in rows if r.get(metric) is not None], dtype=float)
        v = v[np.isfinite(v)]
        lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
        out[metric] = (lo, hi) if hi > lo else (lo - 0.5, hi + 0.5)
    return out


def write_heatmaps(folder: Path, rows: list[dict], maps: list[Map], fixed_params: dict, title: str, *, fmt: str = "png",
                   dpi: int = HEATMAP_DPI) -> list[Path]:
    """Draw every map of ``maps`` (from :func:`choose_maps`) from the summary ``rows``;
    returns the paths, named by :meth:`Map.name` (same ``fmt``).

    ``fmt``: "png", "svg" or "pdf"; ``dpi``: PNG resolution (an SVG or PDF is vector
    graphics, with the same layout). ``fixed_params``: the sweep's constant parameters.
    """
    return Painter().write(folder, rows, maps, fixed_params, title, fmt=fmt, dpi=dpi)


class Painter:
    """Draws heatmaps, keeping one laid-out figure per layout (size, axes, ticks, labels,
    scale, title lines, resolution) from call to call: the first map of a layout is laid
    out and drawn whole; for the others only the cells, the title and the map's border
    are drawn again, onto the kept pixels of the parts that stay (PNG; SVG and PDF are
    drawn whole, in the kept layout). :meth:`prepare` lays out the figures of the rate
    maps before their values exist (their scale is fixed), from rows that hold the runs
    per cell only."""

    def __init__(self):
        self.drawn: dict[tuple, _Drawn] = {}

    def _plan(self, m: Map, rows: list[dict], fixed_params: dict, title: str, scales: dict, dpi: int, index: RowIndex):
        values = dict(m.axes)
        xs = values[m.x] if m.x else ("",)
        ys = values[m.y] if m.y else ("",)
        w = max(4.2, 1.6 + 0.75 * len(xs))
        width_chars = int((w - 0.3) * 72 / (0.56 * FONT_SIZE))  # title characters that fit the figure's width
        grid, runs = map_cells(rows, m, index)
        title_text = heatmap_title(title, m.fixed, fixed_params, m.x, m.y, runs, list(m.axes), width=width_chars,
                                   metric=m.metric, source=m.source)
        title_lines = title_text.count("\n") + 1
        h = max(2.4, 1.0 + 0.45 * len(ys) + 0.16 * title_lines + 0.3)
        labels = (axis_label(m.x, xs) if m.x else "", axis_label(m.y, ys) if m.y else "")
        layout = (w, h, dpi, tuple(map(str, xs)), tuple(map(str, ys)), m.x, m.y, labels, m.metric, scales[m.metric], title_lines)
        return layout, grid, title_text, xs, ys, labels, (w, h)

    def _new(self, layout, grid, title_text, xs, ys, labels, size, m: Map, scale, dpi: int) -> _Drawn:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=size, dpi=dpi, layout="constrained")
        FigureCanvasAgg(fig)
        self.drawn[layout] = _draw(fig, grid, xs, ys, m.x, m.y, title_text, *labels, m.metric, scale)
        return self.drawn[layout]

    def prepare(self, rows: list[dict], maps: list[Map], fixed_params: dict, title: str, *, dpi: int = HEATMAP_DPI) -> int:
        """Lay out the PNG figures of the rate maps among ``maps`` now (``rows``: summary
        rows with the runs per cell, values absent; without ``feasible_runs`` the maps of
        rates among feasible scenarios are left to be laid out when drawn); returns how
        many layouts it made."""
        import matplotlib

        made = 0
        index = RowIndex(rows)
        with matplotlib.rc_context(_RC):
            for m in maps:
                if not is_rate(m.metric) or (m.metric.endswith("_feasible") and not any("feasible_runs" in r for r in rows)):
                    continue
                layout, grid, title_text, xs, ys, labels, size = self._plan(m, rows, fixed_params, title, {m.metric: (0.0, 1.0)}, dpi, index)
                if layout in self.drawn:
                    continue
                drawn = self._new(layout, grid, title_text, xs, ys, labels, size, m, (0.0, 1.0), dpi)
                drawn.fig.canvas.draw()  # the constrained layout, once
                drawn.fig.set_layout_engine("none")
                drawn.save_background()
                made += 1
        return made

    def write(self, folder: Path, rows: list[dict], maps: list[Map], fixed_params: dict, title: str, *, fmt: str = "png",
              dpi: int = HEATMAP_DPI) -> list[Path]:
        """:func:`write_heatmaps`, with this painter's figures."""
        import matplotlib

        _check_format(fmt)
        if not is_number(dpi) or isinstance(dpi, (float, np.floating)) or dpi <= 0:
            raise ValueError(f"heatmap dpi {dpi!r}: must be a positive whole number")
        folder.mkdir(parents=True, exist_ok=True)
        scales = metric_scales(rows, {m.metric for m in maps})
        paths = []
        index = RowIndex(rows)
        with matplotlib.rc_context(_RC):
            for m in maps:
                layout, grid, title_text, xs, ys, labels, size = self._plan(m, rows, fixed_params, title, scales, dpi, index)
                path = folder / m.name(fmt)
                drawn = self.drawn.get(layout)
                if drawn is not None:
                    _redraw(drawn, grid, title_text, m.metric)
                    with atomic_write(path) as tmp:
                        if fmt == "png" and drawn.background is not None:  # only what changes is drawn again
                            drawn.blit_png(tmp, _METADATA[fmt])
                        else:
                            drawn.fig.savefig(tmp, format=fmt, dpi=dpi, metadata=_METADATA[fmt])
                else:
                    drawn = self._new(layout, grid, title_text, xs, ys, labels, size, m, scales[m.metric], dpi)
                    with atomic_write(path) as tmp:
                        drawn.fig.savefig(tmp, format=fmt, dpi=dpi, metadata=_METADATA[fmt])
                    drawn.fig.set_layout_engine("none")  # keep this layout for the other maps of the group
                    if fmt == "png":
                        drawn.save_background()
                paths.append(path)
        return paths
