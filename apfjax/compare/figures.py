"""The difference heatmaps of a comparison: which to draw (:func:`heatmaps_of`), their
colour scale, cell text, size and title, and drawing one into a PNG."""

from __future__ import annotations

import dataclasses
import textwrap
from pathlib import Path

import numpy as np

from apfjax.compare.columns import constant_columns, ordered, varying_columns
from apfjax.compare.measures import higher_is_better, is_outcome, measure_label
from apfjax.compare.statistics import Comparison
from apfjax.limits import is_number
from apfjax.plots import slug

FIGURE_PREFIX = "difference"
DPI = 200
MINUS = "\u2212"
CMAP = "RdBu"  # diverging, white at 0; reversed where lower is better, so that blue is always A better


@dataclasses.dataclass(frozen=True)
class Heatmap:
    """One difference heatmap: x (columns) and y (rows) over the comparison's rows
    ``rows`` (indices), which share the ``fixed`` values of the other columns."""

    name: str
    measure: str  # the outcome or metric whose A - B the cells hold
    x: str
    y: str | None
    xs: tuple
    ys: tuple
    fixed: dict
    rows: tuple
    constants: dict  # columns with one value in these rows that the sweep sweeps or fixes (titles)
    unread: tuple  # (x or y axes B does not read, those A does not read)



def _value_name(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)



def heatmaps_of(comp: Comparison) -> list[Heatmap]:
    """The difference heatmaps to draw, in order: per measure (as the rows name them),
    named ``difference_MEASURE...png``.

    Rows are first split by which parameters they have (a variant's settings lack what
    it does not read), as the sweep's own heatmaps are drawn per variant. Within a part,
    x and y are the sweep's heatmap axes where they vary there, else its first numeric
    columns that vary; one figure per combination of the other columns that vary (as
    they occur), naming also the columns that tell the parts apart (variant). A part in
    which nothing varies gets no figure (its rows are in compare.csv and the table)."""
    out, seen = [], set()
    for measure in dict.fromkeys(r["measure"] for r in comp.rows):
        out += _heatmaps_of_measure(comp, measure, [i for i, r in enumerate(comp.rows) if r["measure"] == measure], seen)
    return out



def _heatmaps_of_measure(comp, measure: str, ids_of_measure: list, seen: set) -> list[Heatmap]:
    everywhere = varying_columns([comp.rows[i] for i in ids_of_measure], comp.columns)
    parts: dict = {}
    for i in ids_of_measure:
        parts.setdefault(frozenset(c for c in comp.columns if comp.rows[i][c] is None), []).append(i)
    out = []
    for members in parts.values():
        rows = [comp.rows[i] for i in members]
        columns = [c for c in comp.columns if rows[0][c] is not None]
        varying = varying_columns(rows, columns)
        if not varying:
            continue
        numeric = [c for c in varying if c != "K" and all(is_number(r[c]) for r in rows)]
        x, y = (c if c in varying else None for c in comp.heatmap)
        spare = [c for c in numeric if c not in (x, y)]
        if x is None and spare:
            x = spare.pop(0)
        if y is None and spare:
            y = spare.pop(0)
        if x is None and y is not None:
            x, y = y, None
        if x is None:  # only categorical columns vary: the first is the x axis
            x = varying[0]
        others = [c for c in columns if c not in (x, y) and (c in varying or (c in everywhere and len(parts) > 1))]
        xs = ordered(r[x] for r in rows)
        ys = ordered(r[y] for r in rows) if y else (None,)
        unread_b = tuple(c for c in (x, y) if c and all(c in r["_only_a"] for r in rows))
        unread_a = tuple(c for c in (x, y) if c and all(c in r["_only_b"] for r in rows))
        combos: dict = {}
        for i, r in zip(members, rows):
            combos.setdefault(tuple(r[c] for c in others), []).append(i)
        for combo, ids in combos.items():
            fixed = dict(zip(others, combo))
            mine = [comp.rows[i] for i in ids]
            constants = {c: v for c, v in constant_columns(mine, columns, comp.named).items() if c not in fixed and c not in (x, y)}
            name = slug(f"{FIGURE_PREFIX}_{measure}" + "".join(f"_{c}={_value_name(v)}" for c, v in fixed.items()))
            while name + ".png" in seen:
                name += "_"
            seen.add(name + ".png")
            out.append(Heatmap(name + ".png", measure, x, y, xs, ys, fixed, tuple(ids), constants, (unread_b, unread_a)))
    return out



def colour_limit(measure: str, diff: np.ndarray) -> float:
    """The colour scale's half-width: 1 for a rate difference, else the largest |A - B|."""
    if is_outcome(measure):
        return 1.0
    finite = np.abs(diff[np.isfinite(diff)])
    return float(finite.max()) if finite.size and finite.max() > 0 else 1.0



def cell_text(measure: str, v: float) -> str:
    """A cell's A - B as written in it: +0.25 for a rate, 3 significant digits for a metric."""
    if is_outcome(measure):
        return f"{v:+.2f}".replace("-", MINUS) if round(v, 2) != 0 else "0.00"
    return "0" if v == 0 else f"{v:+.3g}".replace("-", MINUS)



def figure_inches(nx: int, ny: int, title_lines: int) -> tuple[float, float]:
    """(width, height) of a difference heatmap in inches (at :data:`DPI` dots per inch)."""
    return max(4.2, 1.6 + 0.75 * nx), max(2.4, 1.3 + 0.45 * ny + 0.16 * title_lines)



def _cells(comp: Comparison, fig: Heatmap) -> tuple:
    diff = np.full((len(fig.ys), len(fig.xs)), np.nan)
    n = np.zeros(diff.shape, dtype=int)
    for k in fig.rows:
        r = comp.rows[k]
        i = fig.ys.index(r[fig.y]) if fig.y else 0
        j = fig.xs.index(r[fig.x])
        diff[i, j], n[i, j] = r["difference"], r["n"]
    return diff, n



def figure_title(comp: Comparison, fig: Heatmap, n: np.ndarray, width: int) -> str:
    """The title lines: the sweep, what A and B are, the values the figure holds, the
    paired scenes per cell (and a plotted axis one side does not read)."""
    from apfjax.plots import tick_labels

    lines = [f"{comp.title}: {measure_label(fig.measure)} A {MINUS} B (blue: A better)", f"A: {comp.label_a}", f"B: {comp.label_b}"]
    parts = [f"{c}={tick_labels([v])[0] if is_number(v) else v}" for c, v in {**fig.fixed, **fig.constants}.items()]
    if parts:
        lines += textwrap.wrap(", ".join(parts), width=width, break_on_hyphens=False)
    counts = n[n > 0]
    lo, hi = (int(counts.min()), int(counts.max())) if counts.size else (0, 0)
    per_cell = f"{hi if lo == hi else f'{lo}-{hi}'} paired scenes per cell" if counts.size else "no pair with values"
    for side, unread in zip("BA", fig.unread):
        if unread:
            per_cell += f"; {side} does not read {' or '.join(unread)}"
    lines += textwrap.wrap(per_cell, width=width, break_on_hyphens=False)
    return "\n".join(lines)



def draw_figure(comp: Comparison, fig: Heatmap, path: Path) -> None:
    """Draw ``fig`` into ``path`` (PNG, written atomically)."""
    import matplotlib
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    from apfjax.files import atomic_write
    from apfjax.plots import FONT_SIZE, axis_label, tick_labels

    diff, n = _cells(comp, fig)
    w, _ = figure_inches(len(fig.xs), len(fig.ys), 1)
    width_chars = int((w - 0.3) * 72 / (0.56 * FONT_SIZE))
    title = figure_title(comp, fig, n, width_chars)
    w, h = figure_inches(len(fig.xs), len(fig.ys), title.count("\n") + 1)
    with matplotlib.rc_context({"axes.unicode_minus": True}):
        figure = Figure(figsize=(w, h), dpi=DPI, layout="constrained")
        ax = figure.add_subplot()
        limit = colour_limit(fig.measure, diff)
        cmap = colormaps[CMAP if higher_is_better(fig.measure) else CMAP + "_r"].with_extremes(bad="lightgrey")
        im = ax.imshow(diff, origin="lower", cmap=cmap, vmin=-limit, vmax=limit, aspect="auto")
        for i in range(diff.shape[0]):
            for j in range(diff.shape[1]):
                v = diff[i, j]
                if np.isfinite(v):
                    ax.text(j, i, cell_text(fig.measure, v), ha="center", va="center", fontsize=FONT_SIZE,
                            color="white" if abs(v) > 0.6 * limit else "black")
                else:
                    ax.text(j, i, "no pair", ha="center", va="center", fontsize=FONT_SIZE - 1, color="black")
        ax.tick_params(labelsize=FONT_SIZE)
        labels = [str(v) for v in tick_labels(list(fig.xs))] if all(is_number(v) for v in fig.xs) else [str(v) for v in fig.xs]
        long = max(map(len, labels)) * 0.6 * FONT_SIZE > 0.85 * 72 * (w - 1.6) / len(fig.xs)
        ax.set_xticks(range(len(fig.xs)), labels, rotation=30 if long else 0, ha="right" if long else "center",
                      rotation_mode="anchor" if long else "default")
        ax.set_xlabel(axis_label(fig.x, list(fig.xs)) if all(is_number(v) for v in fig.xs) else fig.x, fontsize=FONT_SIZE)
        if fig.y:
            numeric = all(is_number(v) for v in fig.ys)
            ax.set_yticks(range(len(fig.ys)), tick_labels(list(fig.ys)) if numeric else [str(v) for v in fig.ys])
            ax.set_ylabel(axis_label(fig.y, list(fig.ys)) if numeric else fig.y, fontsize=FONT_SIZE)
        else:
            ax.set_yticks([])
        ax.set_title(title, fontsize=FONT_SIZE)
        map_height = h - 0.75 - 0.16 * (title.count("\n") + 1)
        cb = figure.colorbar(im, ax=ax, aspect=max(4.0, map_height / 0.15), pad=0.02)
        cb.set_label(f"{measure_label(fig.measure)} A {MINUS} B", fontsize=FONT_SIZE)
        if is_outcome(fig.measure):
            cb.set_ticks([-1.0, -0.5, 0.0, 0.5, 1.0])
        cb.ax.tick_params(labelsize=FONT_SIZE - 1)
        with atomic_write(path) as tmp:
            figure.savefig(tmp, format="png", dpi=DPI)

