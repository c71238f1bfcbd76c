"""Maps of a design sweep: its points have no grid, so the heatmaps bin two parameters.

Each design parameter's range is cut into :data:`BINS` equal bins (equal in the
logarithm for a log range); a map's cell holds every run whose point falls in its two
bins, whatever the other parameters, and shows the summary metrics of those runs (the
same columns and colour rules as a grid sweep's maps, the runs per cell in each cell).
The maps are those of :func:`apfjax.plots.choose_maps` over the binned axes: the
``[heatmap]`` x and y when a variant samples both, else its first two parameters. One
partial-dependence figure per variant draws each parameter's binned success rate with
its 95% Wilson interval, a line per categorical combination.
"""

from __future__ import annotations

import numpy as np

from apfjax.files import arrow_source
from apfjax.sweep.designs import Range
from apfjax.sweep.spec import POOLED, SweepSpec

BINS = 6


def centres(r: Range) -> tuple[float, ...]:
    """The bin centres of ``r`` (geometric for a log range), rounded to 12 significant digits."""
    edges = np.linspace(0.0, 1.0, BINS + 1)
    mid = r.from_unit((edges[:-1] + edges[1:]) / 2)
    return tuple(float(f"{v:.12g}") for v in mid)


def which_bin(r: Range, values) -> np.ndarray:
    """(n,) the bin of each value of parameter ``r``."""
    return np.clip(np.floor(r.to_unit(values) * BINS).astype(int), 0, BINS - 1)


def _ranges(spec: SweepSpec) -> dict:
    return {r.name: r for r in spec.design.ranges}


def pair(spec: SweepSpec, names: tuple[str, ...]) -> tuple[str | None, str | None]:
    """The two parameters a variant's maps bin (of ``names``, those it samples)."""
    x, y = spec.heatmap_x, spec.heatmap_y
    if x in names and y in names:
        return x, y
    rest = list(names)
    return (rest[0] if rest else None), (rest[1] if len(rest) > 1 else None)


def heatmaps(spec: SweepSpec) -> list:
    """The sweep's heatmaps (:class:`apfjax.plots.Map`) in the order they are drawn: a
    grid's (:meth:`SweepSpec.heatmaps`) or a design's binned maps (:func:`maps`)."""
    return maps(spec) if spec.design is not None else spec.heatmaps()


def maps(spec: SweepSpec) -> list:
    """The design's binned maps (:class:`apfjax.plots.Map`), in the order they are drawn."""
    from apfjax import plots

    ranges = _ranges(spec)
    out = []
    for variant, named, axes in spec.heatmap_groups():
        names = next(b.names for b in spec.blocks if b.variant == variant)
        cats = [(n, v) for n, v in axes if n not in ranges]
        x, y = pair(spec, names)
        binned = cats + [(n, centres(ranges[n])) for n in (x, y) if n is not None]
        out += plots.choose_maps([(variant, named, binned)], x, y, spec.heatmap_metrics, spec.source_labels, POOLED)
    return out


def _cells(spec: SweepSpec) -> dict:
    """{grid index: (block, key {axis: value} of its map cell)} for every design point."""
    ranges = _ranges(spec)
    out = {}
    for block in spec.blocks:
        x, y = pair(spec, block.names)
        points = np.asarray(block.points, np.float64).reshape(block.size, len(block.names))
        keys = {"variant": block.variant, **block.categories}
        cols = {}
        for n in (x, y):
            if n is not None:
                j = block.names.index(n)
                cols[n] = np.asarray(centres(ranges[n]))[which_bin(ranges[n], points[:, j])]
        for i in range(block.size):
            out[block.start + i] = {**keys, **{n: float(v[i]) for n, v in cols.items()}}
    return out


def map_rows(results_path, spec: SweepSpec, rows: list[dict]) -> list[dict]:
    """The rows the sweep's heatmaps draw: a grid's summary ``rows``, or a design's
    :func:`binned_rows`."""
    return rows if spec.design is None else binned_rows(results_path, spec)


def expected_map_rows(spec: SweepSpec, sources: np.ndarray) -> list[dict]:
    """:func:`map_rows` before any run (:func:`apfjax.sweep.outputs.expected_rows` or
    :func:`expected_binned_rows`)."""
    from apfjax.sweep.outputs import expected_rows

    return expected_rows(spec, sources) if spec.design is None else expected_binned_rows(spec, sources)


def binned_rows(results_path, spec: SweepSpec) -> list[dict]:
    """Summary rows (as :func:`apfjax.sweep.outputs.summarise` gives per grid point) per
    map cell and source: the runs of every design point in the cell."""
    import pyarrow.parquet as pq

    from apfjax.sweep.outputs import SUMMARY_INPUTS, column_arrays, group_rows

    pf = pq.ParquetFile(arrow_source(results_path))
    columns = [c for c in SUMMARY_INPUTS if c in pf.schema_arrow.names]
    table = pf.read(columns=["grid_index", "source", *columns])
    g = np.asarray(table.column("grid_index"), np.int64)
    data = column_arrays(table, ["source", *columns])
    cells = _cells(spec)
    keys = [tuple(sorted(cells[i].items())) for i in range(spec.grid_size)]
    cell_of = {}
    for key in keys:
        cell_of.setdefault(key, len(cell_of))
    cell = np.asarray([cell_of[k] for k in keys])[g]
    labels = spec.source_labels
    rows = []
    order = np.argsort(cell, kind="stable")
    bounds = np.searchsorted(cell[order], np.arange(len(cell_of) + 1))
    for key, c in cell_of.items():
        mine = order[bounds[c]:bounds[c + 1]]
        rows.extend(group_rows(dict(key), {k: v[mine] for k, v in data.items()}, labels, spec.dtype))
    return rows


def expected_binned_rows(spec: SweepSpec, sources: np.ndarray) -> list[dict]:
    """:func:`binned_rows` before any run: the cells' keys, ``source`` and ``runs``."""
    sources = np.asarray(sources, dtype=object)
    labels = spec.source_labels
    counts = [(POOLED, len(sources))] + ([(lb, int((sources == lb).sum())) for lb in labels] if len(labels) > 1 else [])
    points: dict = {}
    for key in _cells(spec).values():
        k = tuple(sorted(key.items()))
        points[k] = points.get(k, 0) + 1
    return [{**dict(k), "source": label, "runs": n * p} for k, p in points.items() for label, n in counts if n]


def partial_dependence_names(spec: SweepSpec, fmt: str = "png") -> list[str]:
    """The partial-dependence figures' file names (in heatmaps/), one per variant."""
    return [f"partial_dependence_variant={v}.{fmt}" for v in dict.fromkeys(b.variant for b in spec.blocks)]


def write_partial_dependence(folder, results_path, spec: SweepSpec, *, fmt: str = "png", dpi: int = 110) -> list:
    """Draw :func:`partial_dependence_names` into ``folder``: per variant, a panel per
    sampled parameter with the success rate per bin (every source pooled) and its 95%
    Wilson interval, a line per categorical combination. Returns their paths."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pyarrow.parquet as pq

    from apfjax.files import atomic_write
    from apfjax.stats import wilson_interval

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    table = pq.read_table(arrow_source(results_path), columns=["grid_index", "status"])
    g = np.asarray(table.column("grid_index"), np.int64)
    ok = np.asarray(table.column("status").to_pylist(), dtype=object) == "reached"
    ranges = _ranges(spec)
    paths = []
    for variant, name in zip(dict.fromkeys(b.variant for b in spec.blocks), partial_dependence_names(spec, fmt)):
        blocks = [b for b in spec.blocks if b.variant == variant]
        names = blocks[0].names
        fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.4), squeeze=False)
        for ax, n in zip(axes[0], names):
            r = ranges[n]
            mid = np.asarray(centres(r))
            for block in blocks:
                j = block.names.index(n)
                points = np.asarray(block.points, np.float64).reshape(block.size, len(block.names))
                b_of_point = which_bin(r, points[:, j])
                mine = (g >= block.start) & (g < block.start + block.size)
                bins = b_of_point[g[mine] - block.start]
                k = np.bincount(bins, weights=ok[mine].astype(float), minlength=BINS)
                total = np.bincount(bins, minlength=BINS)
                rate = np.where(total > 0, k / np.maximum(total, 1), np.nan)
                lo, hi = np.array([wilson_interval(int(a), int(t)) if t else (np.nan, np.nan) for a, t in zip(k, total)]).T
                label = ", ".join(f"{c}={v}" for c, v in block.categories.items() if c != "variant") or variant
                line = ax.plot(mid, rate, marker="o", label=label)[0]
                ax.fill_between(mid, lo, hi, color=line.get_color(), alpha=0.18, lw=0)
            if r.scale == "log":
                ax.set_xscale("log")
                ax.minorticks_off()
            ax.set_xticks(mid, [f"{v:.3g}" for v in mid], fontsize=8)
            ax.set_xlabel(f"{n} (bin centres{', log scale' if r.scale == 'log' else ''})")
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(n, fontsize=10)
        axes[0][0].set_ylabel("success rate")
        axes[0][-1].legend(fontsize=8, frameon=False)
        fig.suptitle(f"{spec.name}, {variant}: success rate per bin of each parameter (others averaged over; 95% Wilson "
                     "intervals)", fontsize=10)
        fig.tight_layout()
        with atomic_write(folder / name) as tmp:
            fig.savefig(tmp, dpi=dpi)
        plt.close(fig)
        paths.append(folder / name)
    return paths
