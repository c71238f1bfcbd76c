"""What a report shows, computed from a finished run folder's files: plain data (dicts,
lists, numbers and strings, ready for JSON), no HTML.

Every piece is a function of the folder's verified files: the heatmap panels and the
table of :func:`apfjax.sweep.outputs.summarise` (the summary rows the sweep wrote), the
distributions of ``results.parquet`` (streamed batch by batch), the gallery from
``trajectories.rrd`` (:mod:`apfjax.report.gallery`) and the comparisons of
``compare/*/compare.csv``.
"""

from __future__ import annotations

import csv
import math
import shlex
from pathlib import Path

import numpy as np

from apfjax import plots
from apfjax.errors import InputError
from apfjax.files import arrow_source
from apfjax.metrics import STATUS_NAMES
from apfjax.results_check import check_metric_values
from apfjax.stats import wilson_interval
from apfjax.sweep import binning
from apfjax.sweep.outputs import by_source, pooled
from apfjax.sweep.spec import ALL_PARAMS, POOLED
from apfjax.tables import format_value

MAX_CELLS = 400_000  # heatmap cells embedded at most (a sweep of more keeps its PNGs for the rest)
MAX_TABLE_ROWS = 20_000  # summary rows embedded at most: the best and the worst half each
BINS = 60
DISTRIBUTIONS = (  # (results column, label, what it covers)
    ("steps", "steps", "every run"),
    ("path_length", "path length", "every run"),
    ("optimality", "optimality (path length / shortest free path)", "reached runs of feasible scenes"),
    ("min_clearance", "minimum clearance", "every run"),
    ("stall_events", "stall events", "every run"),
)
INTEGER = {"steps", "stall_events"}
OUTCOMES = STATUS_NAMES  # reached, collided, timeout
TABLE_COLUMNS = ("runs", "success_rate", "success_ci_low", "success_ci_high", "collision_rate", "timeout_rate",
                 "median_steps_success", "median_time_success", "median_path_ratio_success", "feasible_runs", "success_rate_feasible",
                 "median_optimality_success", "below_reference_runs", "mean_barn_score")
_CI = {"success_rate": ("success_ci_low", "success_ci_high"),
       "success_rate_feasible": ("success_feasible_ci_low", "success_feasible_ci_high")}


def _json_number(v):
    """A float as JSON can hold it (None for NaN / inf), ints and strings as they are."""
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


# ----------------------------------------------------------------------------- heatmaps


def _interval(metric: str, row: dict) -> tuple:
    """(lo, hi) of a rate's 95% Wilson interval in summary ``row`` (None, None otherwise)."""
    if metric in _CI:
        lo, hi = (row.get(c) for c in _CI[metric])
        return _json_number(lo), _json_number(hi)
    if metric in ("collision_rate", "timeout_rate") and row.get(metric) is not None and row["runs"]:
        return wilson_interval(int(round(row[metric] * row["runs"])), row["runs"])
    return None, None


def heatmap_panels(spec, rows: list[dict]) -> dict:
    """The sweep's heatmaps as interactive panels: one per (variant, x axis, y axis), each
    map of :meth:`SweepSpec.heatmaps` reachable by its selectors (metric, source, then
    the other axes swept for that variant).

    Returns {"panels": [...], "scales": {metric: [lo, hi]}, "truncated": maps left out}.
    A panel: id, variant, x / y (axis names or None), xlabel / ylabel, xs / ys (tick
    labels), selectors [{name, values (labels)}], fields (of each cell row), cells (rows:
    selector value indices, x index, y index, value, ci low, ci high, runs, text),
    titles {selector indices joined by ",": the PNG's title}.
    """
    maps = binning.heatmaps(spec)
    scales = plots.metric_scales(rows, list(dict.fromkeys(m.metric for m in maps)))
    groups: dict = {}
    for m in maps:
        groups.setdefault((m.variant, m.x, m.y, tuple(n for n, _ in m.axes)), []).append(m)
    panels, cells_total, left = [], 0, 0
    index = plots.RowIndex(rows)  # shared by every map
    for (variant, x, y, _), members in groups.items():
        axes = dict(members[0].axes)
        others = [n for n, _ in members[0].axes if n not in (x, y)]
        metrics = list(dict.fromkeys(m.metric for m in members))
        sources = list(dict.fromkeys(m.source or POOLED for m in members))
        selectors = [{"name": "metric", "values": metrics, "labels": [plots.metric_label(v) for v in metrics]}]
        if len(sources) > 1:
            selectors.append({"name": "source", "values": sources, "labels": sources})
        selectors += [{"name": n, "values": [_json_number(v) for v in axes[n]], "labels": plots.tick_labels(axes[n])} for n in others]
        xs = list(axes[x]) if x else [None]
        ys = list(axes[y]) if y else [None]
        cells, titles = [], {}
        for m in members:
            if cells_total + len(xs) * len(ys) > MAX_CELLS:
                left += 1
                continue
            sel = [metrics.index(m.metric)] + ([sources.index(m.source or POOLED)] if len(sources) > 1 else [])
            sel += [list(axes[n]).index(m.fixed[n]) for n in others]
            grid, runs = plots.map_cells(rows, m, index)  # the PNG's cells
            found = plots.map_rows(rows, m, index)
            for i, j in zip(*np.nonzero(runs)):  # a cell no run counts for stays empty
                value = _json_number(grid[i, j])
                lo, hi = _interval(m.metric, found[i][j])
                text = "no value" if value is None else (f"{value:.2f}" if plots.is_rate(m.metric) else format_value(value))
                cells.append([*sel, int(j), int(i), value, _json_number(lo), _json_number(hi), int(runs[i, j]), text])
            cells_total += len(xs) * len(ys)
            titles[",".join(map(str, sel))] = plots.heatmap_title(spec.name, m.fixed, spec.params, x, y, runs, list(m.axes),
                                                                  width=100, metric=m.metric, source=m.source)
        panels.append({
            "id": f"heatmap-{len(panels)}", "variant": variant, "x": x, "y": y,
            "xlabel": plots.axis_label(x, axes[x]) if x else "", "ylabel": plots.axis_label(y, axes[y]) if y else "",
            "xs": plots.tick_labels(axes[x]) if x else [""], "ys": plots.tick_labels(axes[y]) if y else [""],
            "selectors": selectors, "fields": [s["name"] for s in selectors] + ["xi", "yi", "value", "lo", "hi", "runs", "text"],
            "cells": cells, "titles": titles,
        })
    drawn = {p["variant"] for p in panels}
    without = [v for v in dict.fromkeys(b.variant for b in spec.blocks) if v not in drawn]
    return {"panels": panels, "scales": {k: list(v) for k, v in scales.items()}, "rates": [k for k in scales if plots.is_rate(k)],
            "lower_better": [k for k in scales if plots.lower_is_better(k)], "legends": {k: plots.colour_rule(k) for k in scales},
            "truncated": left, "without": without}


# ----------------------------------------------------------------------------- the table


def summary_table(spec, rows: list[dict]) -> dict:
    """The summary rows as a table: the swept parameters, source, then the metrics.
    {"columns": [...], "rows": [[...]], "total": rows in the summary, "kept": embedded}:
    beyond MAX_TABLE_ROWS the best and the worst by success rate are kept."""
    swept = [a.name for a in spec.grid]
    sources = len({r["source"] for r in rows}) > 1
    scored = any(isinstance(r.get("mean_barn_score"), float) and math.isfinite(r["mean_barn_score"]) for r in rows)
    shown = [c for c in TABLE_COLUMNS if c != "mean_barn_score" or scored]  # a score column only for BARN scenes
    columns = ["grid_index", *swept, *(["source"] if sources else []), *shown]
    kept = rows
    if len(rows) > MAX_TABLE_ROWS:
        order = sorted(range(len(rows)), key=lambda i: (-rows[i]["success_rate"], rows[i]["grid_index"]))
        half = MAX_TABLE_ROWS // 2
        keep = sorted(order[:half] + order[-half:])
        kept = [rows[i] for i in keep]
    return {"columns": columns, "rows": [[_json_number(r.get(c)) for c in columns] for r in kept], "total": len(rows),
            "kept": len(kept), "rates": [c for c in columns if plots.is_rate(c)]}


# ----------------------------------------------------------------------------- the results, streamed


def _edges(lo: float, hi: float, integer: bool) -> np.ndarray:
    if not math.isfinite(lo):
        return np.array([0.0, 1.0])
    if integer:
        width = max(1, math.ceil((hi - lo + 1) / BINS))
        n = math.ceil((hi - lo + 1) / width)
        return lo - 0.5 + width * np.arange(n + 1)
    if hi <= lo:
        return np.array([lo - 0.5, lo + 0.5])
    return np.linspace(lo, hi, BINS + 1)


def scan_results(path: Path, spec, S: int, wanted: set) -> dict:
    """One pass over ``results.parquet`` (batch by batch) for what the report needs besides
    the summary: per metric of DISTRIBUTIONS its finite range, and (status, steps) of the
    runs in ``wanted`` ({(grid index, scenario index)}). Checks the table is the full
    (grid point x scenario) product in order; InputError otherwise."""
    import pyarrow.parquet as pq

    pf = pq.ParquetFile(arrow_source(path))
    names = [c for c, *_ in DISTRIBUTIONS]
    lo = dict.fromkeys(names, math.inf)
    hi = dict.fromkeys(names, -math.inf)
    found: dict = {}
    offset = 0
    wanted_rows = np.array(sorted(g * S + s for g, s in wanted), dtype=np.int64)
    for batch in pf.iter_batches(columns=["grid_index", "scenario_index", "status", "steps", *names[1:]], batch_size=65536):
        g = batch.column("grid_index").to_numpy()
        s = batch.column("scenario_index").to_numpy()
        rows = offset + np.arange(len(g))
        if not (np.array_equal(g, rows // S) and np.array_equal(s, rows % S)):
            raise InputError("is not one row per (grid point, scenario) in order", source=str(path))
        offset += len(g)
        check_metric_values(batch, path, spec.max_steps)
        for c in names:
            v = batch.column(c).to_numpy(zero_copy_only=False).astype(float)
            v = v[np.isfinite(v)]
            if v.size:
                lo[c], hi[c] = min(lo[c], float(v.min())), max(hi[c], float(v.max()))
        mine = np.flatnonzero(np.isin(rows, wanted_rows)) if len(wanted_rows) else ()
        if len(mine):
            status = batch.column("status").take(mine).to_pylist()
            steps = batch.column("steps").to_numpy()[mine]
            for k, st, n in zip(mine, status, steps):
                found[int(g[k]), int(s[k])] = (st, int(n))
    if offset != spec.grid_size * S:
        raise InputError(f"holds {offset:,} rows, not the sweep's {spec.grid_size * S:,}", source=str(path))
    return {"lo": lo, "hi": hi, "found": found}


def distributions(path: Path, spec, ranges: dict) -> dict:
    """Histograms (and the ECDF at their bin edges) of DISTRIBUTIONS by outcome, per
    scenario source (and pooled) and per variant (and both), from ``results.parquet``
    streamed batch by batch (each bin as :func:`numpy.histogram` counts it: the last bin
    holds its right edge). {"metrics": [{name, label, covers, edges, integer}], "sources",
    "variants", "outcomes", "counts": {"source|variant|metric|outcome": [per bin]}}."""
    import pyarrow.parquet as pq

    names = [c for c, *_ in DISTRIBUTIONS]
    edges = {c: _edges(ranges["lo"][c], ranges["hi"][c], c in INTEGER) for c in names}
    labels = list(spec.source_labels)
    variants = list(dict.fromkeys(b.variant for b in spec.blocks))
    shape = (len(labels), len(variants), len(OUTCOMES))
    fine = {c: np.zeros((*shape, len(edges[c]) - 1), dtype=np.int64) for c in names}
    pf = pq.ParquetFile(arrow_source(path))
    for batch in pf.iter_batches(columns=["source", "variant", "status", *names], batch_size=65536):
        codes = [np.asarray(_codes(batch.column(k), vocabulary)) for k, vocabulary in
                 (("source", labels), ("variant", variants), ("status", OUTCOMES))]
        group = (codes[0] * shape[1] + codes[1]) * shape[2] + codes[2]
        for c in names:
            v = batch.column(c).to_numpy(zero_copy_only=False).astype(float)
            e = edges[c]
            nb = len(e) - 1
            b = np.minimum(np.searchsorted(e, v, side="right") - 1, nb - 1)
            ok = np.isfinite(v) & (v >= e[0]) & (v <= e[-1])
            fine[c] += np.bincount(group[ok] * nb + b[ok], minlength=int(np.prod(shape)) * nb).reshape(*shape, nb)
    sources = [POOLED, *labels] if len(labels) > 1 else [POOLED]
    shown_variants = [POOLED, *variants] if len(variants) > 1 else variants
    counts = {}
    for c in names:
        for src in sources:
            by_src = fine[c].sum(axis=0) if src == POOLED else fine[c][labels.index(src)]
            for var in shown_variants:
                by_var = by_src.sum(axis=0) if var == POOLED else by_src[variants.index(var)]
                for k, outcome in enumerate(OUTCOMES):
                    counts[f"{src}|{var}|{c}|{outcome}"] = [int(x) for x in by_var[k]]
    return {
        "metrics": [{"name": c, "label": label, "covers": covers, "edges": [float(e) for e in edges[c]], "integer": c in INTEGER}
                    for c, label, covers in DISTRIBUTIONS],
        "sources": sources, "variants": shown_variants, "outcomes": list(OUTCOMES), "counts": counts,
    }


def _codes(column, vocabulary: list) -> np.ndarray:
    """(n,) the index in ``vocabulary`` of each value of a string column (the table was
    verified, so a value outside it is a bug: ValueError)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    codes = pc.index_in(column, value_set=pa.array(vocabulary, pa.string()))
    if codes.null_count:
        raise ValueError(f"results.parquet holds a value outside {vocabulary}")
    return codes.to_numpy(zero_copy_only=False)


# ----------------------------------------------------------------------------- overview


def overview(spec, manifest, rows: list[dict], folder: Path) -> dict:
    """The sweep at a glance: what ran, what came out, how long it took, on what."""
    totals = by_source(rows)
    grid = [{"name": a.name, "values": plots.tick_labels(a.values)} for a in spec.grid]
    sources = []
    for src in spec.sources:
        if src.file is not None:
            what, args = f"file {Path(src.file).name}", {}
        else:
            what, args = f"generator {src.generator}", {k: v for k, v in src.args.items()}
        sources.append({"label": src.label, "what": what, "args": {k: describe(v) for k, v in args.items()}})
    timings = manifest.timings
    phases = [(k, float(v)) for k, v in timings.items() if k.endswith("_s") and k != "total_s" and isinstance(v, (int, float))]
    chunk_size = manifest.chunks.chunk_size
    devices = list(manifest.devices)
    pooled_rows = pooled(rows)
    resolved = folder.resolve()  # named, from its parent folder: the page says nothing of where it lies on this machine
    name = resolved.name if resolved.name else str(resolved)
    name = f"./{name}" if name.startswith("-") else name
    return {
        "name": spec.name, "description": spec.description, "folder": folder.name,
        "dtype": spec.dtype, "max_steps": spec.max_steps, "grid": grid,
        "params": {k: describe(v) for k, v in spec.params.items()},
        "in_use": _parameters_in_use(spec),
        "variants": list(dict.fromkeys(b.variant for b in spec.blocks)),
        "sources": sources, "grid_points": spec.grid_size, "scenarios": manifest.scenarios,
        "runs": sum(r["runs"] for r in pooled_rows), "totals": totals,
        "counts": {name: sum(int(round(r[f"{key}_rate"] * r["runs"])) for r in pooled_rows)
                   for key, name in (("success", "reached"), ("collision", "collided"), ("timeout", "timeout"))},
        "timings": phases, "total_s": timings.get("total_s"), "sessions": len(manifest.sessions),
        "started": manifest.started, "finished": manifest.finished,
        "versions": dict(manifest.versions), "devices": devices, "execution": dict(manifest.execution or {}),
        "chunk_size": chunk_size,
        "command": f"apfjax sweep {shlex.quote(name + '/sweep.toml')} --out {shlex.quote(name + '-again')} --chunk-size {chunk_size}",
        "moved": [Path(src.file).name for src in spec.sources if src.file is not None and not Path(src.file).is_file()],
    }


def _parameters_in_use(spec) -> list:
    """[(parameter, value, which variants read it)] of every parameter the sweep does not
    sweep: fixed in the file or at its default, and read by at least one of its variants."""
    from apfjax.params import UNUSED_BY_VARIANT

    swept = {a.name for a in spec.grid}
    variants = list(dict.fromkeys(b.variant for b in spec.blocks))
    point = spec.grid_point(0)
    out = []
    for name in ALL_PARAMS:
        if name in swept or name == "variant":
            continue
        readers = [v for v in variants if name not in UNUSED_BY_VARIANT[v]]
        if readers:
            origin = "fixed" if name in spec.params else "default"
            out.append((name, describe(point[name]), origin + ("" if len(readers) == len(variants) else f", {' and '.join(readers)} only")))
    return out


def describe(v) -> str:
    """A parameter's value as the tables print it (lists bracketed)."""
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(describe(x) for x in v) + "]"
    return format_value(v) if isinstance(v, (float, int)) and not isinstance(v, bool) else str(v)


# ----------------------------------------------------------------------------- comparisons


def _cell(text: str):
    if text == "":
        return None
    try:
        v = float(text)
    except ValueError:
        return text
    return int(v) if v.is_integer() and "." not in text and "e" not in text.lower() else v


def read_compare_csv(path: Path) -> tuple[list, list[dict]]:
    """(columns, rows) of a compare.csv (values as numbers where they are; empty: None)."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if not header or header[:3] != ["group", "a", "b"]:
                raise InputError("is not a compare.csv (its header does not start with group,a,b)", source=str(path))
            rows = []
            for n, line in enumerate(reader, start=2):
                if len(line) != len(header):
                    raise InputError(f"line {n}: {len(line)} values for {len(header)} columns", source=str(path))
                rows.append({h: (_cell(v) if h not in ("group", "a", "b") else v) for h, v in zip(header, line)})
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"cannot be read as a CSV file in UTF-8 ({exc.__class__.__name__})", source=str(path)) from None
    return header, rows


def comparison_panels(spec, folder: Path, name: str, columns: list, rows: list[dict]) -> dict:
    """One compare.csv as the report shows it: A and B, the pooled rows (one per measure),
    its difference heatmaps as interactive panels (the figures ``apfjax compare`` drew, by
    :func:`apfjax.compare.figures.heatmaps_of`, one panel per measure and layout) and the rows for
    the table."""
    import types

    from apfjax.compare.figures import cell_text, colour_limit, heatmaps_of
    from apfjax.compare.measures import METRICS, OUTCOMES, higher_is_better, is_outcome, measure_label
    from apfjax.compare.statistics import POOLED as POOLED_ROW
    from apfjax.compare.writing import ROW_LABELS, STAT_COLUMNS

    if tuple(columns[: len(ROW_LABELS)]) != ROW_LABELS or not set(STAT_COLUMNS) <= set(columns):
        raise InputError("was written by another version of apfjax compare (its columns are not "
                         f"{', '.join(ROW_LABELS)}, ...); run apfjax compare again", source=str(folder / name))
    stat = list(STAT_COLUMNS)
    params = [c for c in columns if c not in (*ROW_LABELS, *stat)]
    settings = [r for r in rows if r["group"] != POOLED_ROW]
    pooled_rows = [r for r in rows if r["group"] == POOLED_ROW]
    if not settings:
        raise InputError("holds no matched setting", source=str(folder / name))
    for r in settings:
        r["_only_a"], r["_only_b"] = (), ()
        if r["measure"] not in (*OUTCOMES, *METRICS):
            raise InputError(f"a row's measure is {r['measure']!r}, which apfjax compare does not write", source=str(folder / name))
    comp = types.SimpleNamespace(rows=settings, columns=params, heatmap=(spec.heatmap_x, spec.heatmap_y), named=set())
    figures = heatmaps_of(comp)
    panels = []
    by_layout: dict = {}
    for fig in figures:
        by_layout.setdefault((fig.measure, fig.x, fig.y, fig.xs, fig.ys, tuple(fig.fixed)), []).append(fig)
    for (measure, x, y, xs, ys, others), members in by_layout.items():
        values = {n: list(dict.fromkeys(f.fixed[n] for f in members)) for n in others}
        selectors = [{"name": n, "values": [_json_number(v) for v in values[n]],
                      "labels": plots.tick_labels(values[n]) if all(isinstance(v, (int, float)) for v in values[n]) else [str(v) for v in values[n]]}
                     for n in others]
        cells, titles, diffs = [], {}, []
        for fig in members:
            sel = [values[n].index(fig.fixed[n]) for n in others]
            for k in fig.rows:
                r = settings[k]
                i = ys.index(r[y]) if y else 0
                j = xs.index(r[x])
                d = r["difference"]
                diffs.append(d if isinstance(d, (int, float)) else math.nan)
                cells.append([*sel, j, i, _json_number(d), _json_number(r["diff_ci_low"]), _json_number(r["diff_ci_high"]),
                              r["n"], cell_text(measure, d) if isinstance(d, (int, float)) else "no pair",
                              _json_number(r["value_a"]), _json_number(r["value_b"]), r["only_a"], r["only_b"], _json_number(r["p"])])
            titles[",".join(map(str, sel))] = ", ".join(f"{c}={describe(v)}" for c, v in {**fig.fixed, **fig.constants}.items())
        limit = colour_limit(measure, np.array(diffs, dtype=float))
        panels.append({
            "id": f"difference-{name.replace('/', '-')}-{len(panels)}", "x": x, "y": y, "measure": measure,
            "legend": f"{measure_label(measure)} A \u2212 B", "rate": is_outcome(measure),
            "domain": [-limit, limit], "reverse": not higher_is_better(measure),
            "test": "McNemar p" if is_outcome(measure) else "Wilcoxon p",
            "xlabel": plots.axis_label(x, xs) if x else "", "ylabel": plots.axis_label(y, ys) if y and ys != (None,) else "",
            "xs": plots.tick_labels(list(xs)) if all(isinstance(v, (int, float)) for v in xs) else [str(v) for v in xs],
            "ys": (plots.tick_labels(list(ys)) if all(isinstance(v, (int, float)) for v in ys) else [str(v) for v in ys]) if y else [""],
            "selectors": selectors, "titles": titles,
            "fields": [s["name"] for s in selectors] + ["xi", "yi", "value", "lo", "hi", "runs", "text", "a", "b", "only_a", "only_b", "p"],
            "cells": cells,
        })
    varying = [c for c in params if len({r[c] for r in settings if r[c] is not None}) > 1]
    table_cols = ["measure", *varying, *stat]

    def order(r):
        p, d = r["p_holm"], r["difference"]
        return (1.0 if not isinstance(p, (int, float)) or math.isnan(p) else p, -abs(d) if isinstance(d, (int, float)) and math.isfinite(d) else 0.0)

    ranked = sorted(settings, key=order)
    return {
        "name": name, "a": settings[0]["a"], "b": settings[0]["b"], "settings": len({r["group"] for r in settings}),
        "measures": list(dict.fromkeys(r["measure"] for r in settings)),
        "pooled": [{"measure": r["measure"], "rate": is_outcome(r["measure"]), **{k: _json_number(r[k]) for k in stat}}
                   for r in pooled_rows],
        "panels": panels, "table": {"columns": table_cols, "rows": [[_json_number(r[c]) for c in table_cols] for r in ranked],
                                    "total": len(ranked), "kept": len(ranked), "rates": []},
    }
