"""``apfjax sensitivity DIR``: the sensitivity indices of a finished design sweep, as a
table printed, ``sensitivity.csv`` and ``sensitivity.png`` in the run folder.

The metric of a design point is a rate over its runs (``success_rate``, ``collision_rate``,
``timeout_rate``) or the mean of a per-run column of results.parquet. One analysis runs
per variant and combination of the ``--by`` axes (default: every categorical axis the
sweep has); categorical axes left out of ``--by`` are averaged over at each design point
(they share its points). ``--source`` takes one scenario source instead of all of them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from apfjax.errors import InputError, short
from apfjax.files import arrow_source
from apfjax.manifest import Manifest
from apfjax.results_check import check_results
from apfjax.sensitivity.analysis import Indices, analyse, unstable
from apfjax.sweep.designs import ANALYSED

CSV = "sensitivity.csv"
PNG = "sensitivity.png"
RATES = {"success_rate": "reached", "collision_rate": "collided", "timeout_rate": "timeout"}
RUN_METRICS = ("steps", "time", "path_length", "path_ratio", "min_clearance", "stall_events", "final_distance", "turning", "max_cut",
               "cut_steps", "optimality", "barn_score")
CLI = "command line"


@dataclasses.dataclass(frozen=True)
class Group:
    """One analysis: ``labels`` {axis: value} (variant first), its indices, its size."""

    labels: dict
    indices: list[Indices]
    points: int
    scenes: int


@dataclasses.dataclass(frozen=True)
class Sensitivity:
    folder: Path
    name: str
    kind: str
    metric: str
    source: str
    by: tuple[str, ...]
    groups: list[Group]
    manifest: Manifest | None = None  # the folder's when it was read: the results are written there only while it is the same


def compute(folder, metric: str = "success_rate", source: str | None = None, by: list[str] | None = None) -> Sensitivity:
    """The indices of ``metric`` in finished design sweep ``folder`` (InputError naming the
    file or the flag for anything else)."""
    import pyarrow.parquet as pq

    from apfjax.run_folder import RunFolder
    from apfjax.sweep.spec import POOLED, load_sweep

    run_folder = RunFolder(Path(folder))
    manifest = run_folder.finished()
    spec = load_sweep(run_folder.verified(manifest, "sweep.toml"), files_must_exist=False)
    if spec.design is None or spec.design.kind not in ANALYSED:
        kind = "a grid" if spec.design is None else f"a {spec.design.kind} design"
        raise InputError(f"the sweep ran {kind}; sensitivity indices need a sobol or morris [design]",
                         source=str(run_folder.path / "sweep.toml"), field="design.kind")
    if metric not in RATES and metric not in RUN_METRICS:
        raise InputError(f"{short(metric)} is not a metric here (one of {', '.join([*RATES, *RUN_METRICS])})", source=CLI,
                         field="--metric")
    categorical = [a.name for a in spec.grid if a.categorical and a.name != "variant"]
    by = tuple(categorical if by is None else (a for a in by if a != "variant"))  # the variant is always apart
    for axis in by:
        if axis not in categorical:
            raise InputError(f"{short(axis)} is not a categorical axis of this sweep ({', '.join(categorical) or 'it has none'})",
                             source=CLI, field="--by")
    labels = spec.source_labels
    if source is not None and source != POOLED and source not in labels:
        raise InputError(f"{short(source)} is not a source of this sweep ({', '.join([POOLED, *labels])})", source=CLI,
                         field="--source")
    path = run_folder.verified(manifest, "results.parquet")
    check_results(path, spec, manifest)
    columns = ["grid_index", "scenario_index", "source", "status" if metric in RATES else metric]
    table = pq.read_table(arrow_source(path), columns=columns)
    grid_index = np.asarray(table.column("grid_index"), np.int64)
    scene = np.asarray(table.column("scenario_index"), np.int64)
    if metric in RATES:
        value = (np.asarray(table.column("status").to_pylist(), dtype=object) == RATES[metric]).astype(np.float64)
    else:
        value = np.asarray(table.column(metric), np.float64)
    keep = np.ones(len(value), bool)
    if source is not None and source != POOLED:
        keep = np.asarray(table.column("source").to_pylist(), dtype=object) == source
    scenes = np.unique(scene[keep])
    column = np.full(int(scene.max()) + 1, -1)
    column[scenes] = np.arange(len(scenes))
    grid = np.full((spec.grid_size, len(scenes)), np.nan)
    grid[grid_index[keep], column[scene[keep]]] = value[keep]
    groups = []
    for key, blocks in _grouped(spec.blocks, by).items():
        V = np.mean([grid[b.start:b.start + b.size] for b in blocks], axis=0)  # (P, S), averaged over the pooled axes
        if not np.isfinite(V).all():
            bad = blocks[0].start + int(np.argwhere(~np.isfinite(V))[0][0])
            raise InputError(f"{metric} is not finite at every run (grid point {bad} has NaN or an infinity): the indices need "
                             "a value at each; choose another --metric", source=str(path), field=metric)
        design = spec.design
        X = design.unit_points(len(blocks[0].names))
        found = analyse(design.kind, list(blocks[0].names), X, V, levels=design.levels, seed=design.seed)
        groups.append(Group(dict(key), found, blocks[0].size, V.shape[1]))
    return Sensitivity(run_folder.path, spec.name, spec.design.kind, metric, source or POOLED, by, groups, manifest)


def _grouped(blocks, by) -> dict:
    out: dict = {}
    for b in blocks:
        key = (("variant", b.variant), *((a, b.categories[a]) for a in by if a in b.categories))
        out.setdefault(key, []).append(b)
    return out


INDICES = {"sobol": ("S1", "ST"), "morris": ("mu_star", "sigma")}


def rows(result: Sensitivity) -> list[dict]:
    """sensitivity.csv's rows: one per group, parameter and index."""
    out = []
    for g in result.groups:
        for f in g.indices:
            for k in INDICES[result.kind]:
                lo, hi = f.scenes.get(k, (np.nan, np.nan))
                out.append({**{"variant": g.labels["variant"]}, **{a: g.labels.get(a, "") for a in result.by},
                            "source": result.source, "metric": result.metric, "design": result.kind, "parameter": f.parameter,
                            "index": k, "value": f.values[k], "conf": f.conf[k], "scene_low": lo, "scene_high": hi,
                            "points": g.points, "scenes": g.scenes})
    return out


def format_table(result: Sensitivity) -> str:
    """The printed table: per group, each parameter's indices with SALib's intervals and
    the interval over scene resamples; a line when the scenes leave the indices unstable."""
    a, b = INDICES[result.kind]
    lines = [f"{result.name}: {'Sobol' if result.kind == 'sobol' else 'Morris'} indices of {result.metric} "
             f"(source {result.source}; {CONF_LEVEL_TEXT} intervals: +- over the design, [low, high] over the scenes)"]
    for g in result.groups:
        where = ", ".join(f"{k}={v}" for k, v in g.labels.items())
        lines.append("")
        lines.append(f"{where}: {g.points:,} points x {g.scenes:,} scenes")
        lines.append(f"{'parameter':<16}{a:>8} {'+-':>6}  {'scenes':<16}{b:>8} {'+-':>6}  scenes")
        for f in sorted(g.indices, key=lambda f: -f.values[b if result.kind == "sobol" else a]):
            cells = []
            for k in (a, b):
                lo, hi = f.scenes.get(k, (np.nan, np.nan))
                conf = f.conf[k]
                cells.append(f"{f.values[k]:>8.3f} {'' if np.isnan(conf) else f'{conf:.3f}':>6}  "
                             f"{'' if np.isnan(lo) else f'[{lo:.2f}, {hi:.2f}]':<16}")
            lines.append(f"{f.parameter:<16}" + "".join(cells).rstrip())
        if result.kind == "sobol":
            width = unstable(g.indices)
            if width > UNSTABLE_TEXT_LIMIT:
                lines.append(f"  with {g.scenes:,} scenes a point the indices move by up to +-{width:.2f} over scene "
                             "resamples: add scenes for stabler indices")
    return "\n".join(lines)


CONF_LEVEL_TEXT = "95%"
UNSTABLE_TEXT_LIMIT = 0.1


def draw(result: Sensitivity, path: Path) -> None:
    """sensitivity.png: per group, a bar per parameter and index with SALib's interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, b = INDICES[result.kind]
    n = len(result.groups)
    cols = min(n, 3)
    rows_ = -(-n // cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(4.6 * cols, 3.2 * rows_ + 0.6), squeeze=False)
    for ax, g in zip(axes.flat, result.groups):
        names = [f.parameter for f in g.indices]
        x = np.arange(len(names))
        for j, (k, colour) in enumerate(((a, "#3b7dd8"), (b, "#e08a1e"))):
            values = [f.values[k] for f in g.indices]
            errors = [0 if np.isnan(f.conf[k]) else f.conf[k] for f in g.indices]
            ax.bar(x + (j - 0.5) * 0.38, values, 0.38, yerr=errors, capsize=3, color=colour, label=k)
        ax.set_xticks(x, names)
        ax.axhline(0, color="#888", lw=0.6)
        ax.set_title(", ".join(f"{k}={v}" for k, v in g.labels.items()), fontsize=10)
        if result.kind == "sobol":
            ax.set_ylim(min(-0.05, ax.get_ylim()[0]), max(1.0, ax.get_ylim()[1]))
        ax.legend(fontsize=8, frameon=False)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    what = "Sobol' indices" if result.kind == "sobol" else "Morris mu* and sigma"
    fig.suptitle(f"{result.name}: {what} of {result.metric} (source {result.source}; bars: 95% intervals over the design)",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(result: Sensitivity) -> list[Path]:
    """Write sensitivity.csv and sensitivity.png into the run folder under its lock,
    listed in its manifest before they are written and their SHA-256 recorded after (so
    that they are verified when read back). Returns their paths."""
    import csv
    import io

    from apfjax.files import atomic_write, sha256_file, write_bytes
    from apfjax.run_folder import RunFolder

    run_folder = RunFolder(result.folder)
    names = [CSV, PNG]
    run_folder.finished()
    try:
        run_folder.lock()
    except InputError as exc:
        raise InputError(exc.detail, source=exc.source) from None
    try:
        if result.manifest is not None:  # still the sweep the indices were computed from
            manifest = run_folder.confirm_same(result.manifest, "sensitivity")
        else:
            manifest = run_folder.read()
            if manifest is None or not manifest.complete:
                raise InputError("changed while apfjax sensitivity waited for it; run it again", source=str(result.folder))
        for name in names:
            run_folder.check_listed(manifest, name, "move it away, or run the sensitivity analysis on a copy of the folder")
        manifest = run_folder.save(manifest.with_files(names))  # listed before written
        table = rows(result)
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=list(table[0]) if table else ["parameter"], lineterminator="\n")
        writer.writeheader()
        writer.writerows(table)
        write_bytes(result.folder / CSV, text.getvalue().encode())
        with atomic_write(result.folder / PNG) as tmp:
            draw(result, tmp)
        sums = {**manifest.analysis_outputs, **{n: sha256_file(result.folder / n) for n in names}}
        run_folder.save(dataclasses.replace(manifest, analysis_outputs=sums))
    finally:
        run_folder.release()
    return [result.folder / n for n in names]
