"""Paired comparisons of two settings: ``apfjax compare``.

"Does adaptation beat the traditional field, and does the restore rule matter?" is a
paired question: the same scenes, one setting changed. Two forms:

* ``compare(DIR, axis=AXIS, values=(A, B))``: within one finished sweep, the runs at
  ``AXIS = A`` against those at ``AXIS = B``;
* ``compare(DIR_A, DIR_B)``: the runs of one finished sweep against another's over the
  same scenarios (same names in the same order and, where both folders hold the
  shortest-path reference, the same scenes).

**Matching.** A run is matched with the run of the same scene (``scenario_index`` and
name) at the same parameters, except AXIS. A parameter a run's variant does not read is
null in ``results.parquet`` (and is taken as null here for folders written before it
was), and is not matched on: a setting of A and one of B match when they agree on
every parameter but AXIS that both have. Where each side is one variant this is the
parameters that no run of A and no run of B leaves null, so that with ``AXIS =
variant`` every adaptive (sigma, w2, ...) setting meets every traditional setting of
its lam. Runs of one side whose parameters are all equal are one setting (the first by
grid index stands for the others, which older folders repeat over the parameters a
variant does not read). Between two folders a parameter with one value in each, not the
same, is what the two sweeps change: it is not matched on, and it names A and B. Within
a matched pair of settings only the scenes run at both count.

**Measures.** By default the three outcomes (``reached``, ``collided``, ``timeout``), each
a 0/1 per run; ``measures=("collided",)`` picks one, ``measures=("steps",)`` a per-run
metric of the results table (over the pairs where both runs have a value).

**Statistics** (:mod:`apfjax.stats`), per matched pair of settings and measure: n paired
scenes; for an outcome the rates of A and B, their difference A - B with Newcombe's 95%
interval for paired proportions, the discordant counts ``only_a`` (A had the outcome, B
not) and ``only_b`` and the exact McNemar p; for a metric the medians of A and B, the
median paired difference with its distribution-free 95% interval, the pairs where A's
(``only_a``) or B's (``only_b``) value is the larger and the Wilcoxon signed-rank p.
``p_holm`` is Holm's adjustment over the settings of one measure. The **pooled row** of
a measure takes the scene as its unit (:func:`apfjax.stats.pooled_by_scene`): per scene
the mean over the matched settings of (A - B), so no run counts twice; its p is the
exact sign test over scenes, its interval a seeded bootstrap over scenes.

**Best against best** (``best=METRIC``): each side's best setting by METRIC is chosen on
one half of the scenes (a seeded split, stratified by source) and the two chosen
settings are compared on the other half, so that the side with more settings gains
nothing from choosing the luckiest one.

**Outputs**: ``compare.csv`` (one row per matched pair of settings and measure, then the
pooled rows), difference heatmaps ``difference_MEASURE_....png`` over the sweep's
heatmap axes (one per measure and combination of the other parameters that vary), and a
printed table (:func:`format_report`). In an apfjax run folder (the default
``DIR/compare/NAME/``, or any ``--out`` inside one) the folder's lock is held while
writing and every file is listed in its manifest before it is written, so that a later
``apfjax sweep --force`` removes exactly these files (and the folders left empty).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import textwrap
import tomllib
from pathlib import Path

import numpy as np

from apfjax.errors import InputError, short
from apfjax.limits import is_number
from apfjax.metrics import METRIC_KINDS, STATUS_NAMES
from apfjax.params import UNUSED_BY_VARIANT
from apfjax.plots import slug
from apfjax.stats import holm, paired_comparison, paired_counts, paired_values, pooled_by_scene
from apfjax.sweep import folder as runfolder
from apfjax.sweep.spec import ALL_PARAMS
from apfjax.tables import format_table, format_value

CSV = "compare.csv"
MARKER = "compare.json"  # in an --out folder outside any run folder: the files apfjax compare wrote there
MARKER_FORMAT = "apfjax-compare"
STAT_COLUMNS = ("n", "value_a", "value_b", "difference", "diff_ci_low", "diff_ci_high", "only_a", "only_b", "p", "p_holm")
ROW_LABELS = ("group", "a", "b", "measure", "test")  # the first columns of compare.csv
POOLED = "pooled"
FIGURE_PREFIX = "difference"
DPI = 200
TOP = 10
ALPHA = 0.05  # a Holm-adjusted p below it is marked in the printed table
OUTCOMES = STATUS_NAMES  # ("reached", "collided", "timeout"): the measures compared by default
# Per-run metrics of results.parquet that compare reads (the status is the outcomes).
METRICS = tuple(n for n, kind in METRIC_KINDS.items() if kind != "code") + ("optimality",)
# Which way is better, for the colours (blue: A better) and for --best.
LOWER_IS_BETTER = {"collided", "timeout", "steps", "path_length", "path_ratio", "optimality", "stall_events", "final_distance",
                   "turning", "max_cut", "cut_steps"}
RATE_NAMES = {"reached": "success rate", "collided": "collision rate", "timeout": "timeout rate"}
TESTS = {"outcome": "mcnemar", "metric": "wilcoxon", "pooled": "sign"}
SPLIT_SEED = 0
# The names compare writes into a folder: only these are ever replaced or removed there.
OWN_NAME = re.compile(r"compare\.csv|difference(_[A-Za-z0-9._=-]*)?\.png")
RESULTS, SWEEP, REFERENCE = "results.parquet", "sweep.toml", "reference.parquet"
# A run folder's report shows the comparisons written here (relative to the folder).
REPORTED_CSV = re.compile(r"compare/([^/]+(?:/[^/]+)*)/compare\.csv")
MINUS = "\u2212"
CMAP = "RdBu"  # diverging, white at 0; reversed where lower is better, so that blue is always A better


def is_outcome(measure: str) -> bool:
    return measure in OUTCOMES


def higher_is_better(measure: str) -> bool:
    return measure not in LOWER_IS_BETTER


def measure_label(measure: str) -> str:
    """"success rate", "collision rate", "timeout rate", or "median steps"."""
    return RATE_NAMES[measure] if is_outcome(measure) else f"median {measure}"


# ----------------------------------------------------------------------------- run folders


@dataclasses.dataclass
class Run:
    """A finished sweep folder, read for comparing."""

    folder: Path
    name: str  # the sweep's name
    manifest: dict
    grid: dict  # swept axes {name: [values]} (sweep.toml)
    params: dict  # fixed parameters (sweep.toml)
    heatmap: tuple  # (x, y) of sweep.toml's [heatmap], either may be None
    points: list  # per grid point, ascending grid index: {parameter: value, None where its variant does not read it}
    grid_index: np.ndarray  # (G,) the grid index of each point
    status: np.ndarray  # (G, S) int8: the STATUS_NAMES index of scene s's run at point g, -1 where there is none
    scenarios: list  # (S,) scenario names by scenario_index
    sources: list  # (S,) the scenario source (its label) of each scene
    results: Path  # the verified results table, read again for a metric
    metric_columns: tuple  # the METRICS the results table holds
    _values: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def present(self) -> np.ndarray:
        """(G, S) bool: there is a run of scene s at point g."""
        return self.status >= 0

    def values(self, measure: str) -> np.ndarray:
        """(G, S) float64: the 0/1 outcome or the metric of each run; nan where there is no
        run, or the metric has no value (a null in the results table)."""
        if measure not in self._values:
            if is_outcome(measure):
                v = (self.status == OUTCOMES.index(measure)).astype(np.float64)
            else:
                v = _read_metric(self, measure)
            v[~self.present] = np.nan
            self._values[measure] = v
        return self._values[measure]


def _arrow():
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    return pa, pc, pq
def _manifest(folder: Path) -> dict | None:
    """The folder's validated manifest (None without one), refusals worded for compare."""
    try:
        return runfolder.read_manifest(folder)
    except InputError as exc:
        head, _, tail = exc.detail.rpartition("; ")
        detail = head if head and "out folder" in tail else exc.detail  # advice about --out of apfjax sweep
        raise InputError(detail, source=exc.source, field=exc.field) from None


def _read_sweep_file(path: Path) -> dict:
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"cannot be read ({short(str(exc))})", source=str(path)) from None
    for key in ("grid", "params", "heatmap"):
        if not isinstance(data.get(key, {}), dict):
            raise InputError("must be a table", source=str(path), field=key)
    if not all(isinstance(v, list) for v in data.get("grid", {}).values()):
        raise InputError("every axis must be a list of values (a resolved sweep.toml)", source=str(path), field="grid")
    return data


ID_COLUMNS = ("grid_index", "scenario_index", "scenario", "status")


def _read_results(path: Path) -> tuple:
    """(points, grid indices, status (G, S), scenario names, sources, metric columns) of a
    results table, read batch by batch (the parameters once per grid point)."""
    pa, pc, pq = _arrow()
    try:
        pf = pq.ParquetFile(path)
    except (OSError, pa.ArrowException) as exc:
        raise InputError(f"cannot be read as Parquet ({short(str(exc))})", source=str(path)) from None
    names_in = pf.schema_arrow.names
    missing = [c for c in ID_COLUMNS if c not in names_in]
    if missing:
        raise InputError("is missing from the results table", source=str(path), field=missing[0])
    params = [c for c in ALL_PARAMS if c in names_in]  # a parameter newer than the folder: null throughout
    extra = ["source"] if "source" in names_in else []
    counts = [c for c, kind in METRIC_KINDS.items() if kind == "count" and c in names_in]  # checked: integers >= 0
    columns = [*ID_COLUMNS, *extra, *params, *counts]
    statuses = pa.array(list(OUTCOMES), pa.string())
    points, names = {}, {}
    gs, ss, codes = [], [], []
    try:
        for batch in pf.iter_batches(columns=columns, batch_size=65536):
            g = np.asarray(batch.column("grid_index"), dtype=np.int64)
            s = np.asarray(batch.column("scenario_index"), dtype=np.int64)
            code = pc.index_in(batch.column("status"), value_set=statuses)
            if code.null_count:
                bad = batch.column("status").filter(pc.is_null(code)).to_pylist()[0]
                raise InputError(f"a status is {short(bad)}, not one of {', '.join(OUTCOMES)}", source=str(path), field="status")
            for c in counts:
                column = batch.column(c)
                if column.null_count or (len(column) and pc.min(column).as_py() < 0):
                    raise InputError("holds a count that is negative or missing", source=str(path), field=c)
            gs.append(g)
            ss.append(s)
            codes.append(np.asarray(code, dtype=np.int8))
            for values, store, cols in ((g, points, params), (s, names, ["scenario", *extra])):
                uniq, first = np.unique(values, return_index=True)
                new = [(int(u), int(i)) for u, i in zip(uniq, first) if int(u) not in store]
                if new:
                    rows = batch.select(cols).take(pa.array([i for _, i in new])).to_pylist()
                    for (u, _), row in zip(new, rows):
                        store[u] = row
    except InputError:
        raise
    except (OSError, pa.ArrowException, TypeError, ValueError) as exc:
        raise InputError(f"cannot be read ({short(str(exc))})", source=str(path)) from None
    if not points:
        raise InputError("holds no runs", source=str(path))
    g, s, code = np.concatenate(gs), np.concatenate(ss), np.concatenate(codes)
    if s.min() < 0:
        raise InputError("has a negative scenario_index", source=str(path), field="scenario_index")
    grid_index = np.array(sorted(points), dtype=np.int64)
    S = int(s.max()) + 1
    status = np.full((len(grid_index), S), -1, dtype=np.int8)
    status[np.searchsorted(grid_index, g), s] = code
    if int((status >= 0).sum()) != len(g):
        raise InputError("holds a (grid_index, scenario_index) pair twice", source=str(path))
    if not (status >= 0).all():  # a sweep runs every scenario at every grid point
        gi, si = (int(v[0]) for v in np.nonzero(status < 0))
        raise InputError(f"is missing the run of scenario #{si} at grid point {int(grid_index[gi])} (a finished sweep has "
                         "every one)", source=str(path), field="scenario_index")
    normalised = []
    for gi in grid_index:
        p = {c: None for c in ALL_PARAMS} | points[int(gi)]
        if p["variant"] not in UNUSED_BY_VARIANT:
            raise InputError(f"grid point {int(gi)} has variant {short(p['variant'])}, not one of {', '.join(UNUSED_BY_VARIANT)}",
                             source=str(path), field="variant")
        for f in UNUSED_BY_VARIANT[p["variant"]]:
            p[f] = None  # not read by the point's variant (null in results written since that rule)
        unread = set(UNUSED_BY_VARIANT[p["variant"]])
        empty = [c for c in params if c not in unread and p[c] is None]
        if empty:
            raise InputError(f"grid point {int(gi)} ({p['variant']}) has no value of {empty[0]}, which its variant reads",
                             source=str(path), field=empty[0])
        normalised.append(p)
    scen = [names.get(i, {}) for i in range(S)]
    metric_columns = tuple(c for c in METRICS if c in names_in)
    return (normalised, grid_index, status, [r.get("scenario", "") for r in scen], [str(r.get("source") or "") for r in scen],
            metric_columns)


def _read_metric(run: Run, name: str) -> np.ndarray:
    """(G, S) float64 values of column ``name`` of the run's results table (nan: null or no run)."""
    pa, pc, pq = _arrow()
    out = np.full(run.status.shape, np.nan)
    try:
        for batch in pq.ParquetFile(run.results).iter_batches(columns=["grid_index", "scenario_index", name], batch_size=65536):
            g = np.searchsorted(run.grid_index, np.asarray(batch.column("grid_index"), dtype=np.int64))
            s = np.asarray(batch.column("scenario_index"), dtype=np.int64)
            v = pc.fill_null(pc.cast(batch.column(name), pa.float64()), math.nan)
            out[g, s] = np.asarray(v, dtype=np.float64)
    except (OSError, pa.ArrowException, TypeError, ValueError) as exc:
        raise InputError(f"cannot be read ({short(str(exc))})", source=str(run.results), field=name) from None
    return out


def load_run(folder, field: str = "DIR") -> Run:
    """Read a finished apfjax sweep folder (its manifest, ``sweep.toml`` and
    ``results.parquet``, checked against their checksums). InputError (naming the folder
    or file and the field) for a missing folder, a folder that is not apfjax's, an
    unfinished sweep, or a file that changed or is missing."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError("does not exist", source=str(folder), field=field)
    if not folder.is_dir():
        raise InputError("is not a folder", source=str(folder), field=field)
    manifest = _manifest(folder)
    if manifest is None:
        raise InputError(f"holds no {runfolder.MANIFEST}, so it is not an apfjax sweep folder", source=str(folder), field=field)
    if not manifest["complete"]:
        raise InputError("the sweep is unfinished (complete: false); finish it first (apfjax sweep SWEEP.toml --out DIR "
                         "--resume)", source=str(folder / runfolder.MANIFEST), field="complete")
    sweep = _read_sweep_file(runfolder.verified_output(folder, SWEEP, manifest))
    results = runfolder.verified_output(folder, RESULTS, manifest)
    points, grid_index, status, names, sources, metric_columns = _read_results(results)
    heatmap = sweep.get("heatmap", {})
    return Run(folder, str(sweep.get("name", folder.name)), manifest, dict(sweep.get("grid", {})), dict(sweep.get("params", {})),
               (heatmap.get("x"), heatmap.get("y")), points, grid_index, status, names, sources, results, metric_columns)


def _reference(run: Run):
    """(feasible (S,), shortest_length (S,)) of the run's reference.parquet, or None."""
    if not (run.folder / REFERENCE).is_file():
        return None
    import pyarrow.parquet as pq

    path = runfolder.verified_output(run.folder, REFERENCE, run.manifest)
    table = pq.read_table(path, columns=["scenario_index", "feasible", "shortest_length"])
    order = np.argsort(np.asarray(table.column("scenario_index")))
    return (np.asarray(table.column("feasible"), dtype=bool)[order], np.asarray(table.column("shortest_length"), dtype=float)[order])


def check_same_scenarios(a: Run, b: Run) -> None:
    """Refuse (InputError) two sweeps whose scenarios differ: names and order, and the
    scenes themselves where both folders hold the shortest-path reference."""
    where = str(b.folder / RESULTS)
    if len(a.scenarios) != len(b.scenarios):
        raise InputError(f"the sweeps run different scenarios: {len(a.scenarios):,} in {a.folder}, {len(b.scenarios):,} here",
                         source=where, field="scenarios")
    for i, (x, y) in enumerate(zip(a.scenarios, b.scenarios)):
        if x != y:
            raise InputError(f"the sweeps run different scenarios: #{i} is {short(x)} in {a.folder} and {short(y)} here",
                             source=where, field="scenarios")
    ra, rb = _reference(a), _reference(b)
    if ra is None or rb is None or len(ra[0]) != len(rb[0]):
        return
    same = (ra[0] == rb[0]) & ((ra[1] == rb[1]) | np.isclose(ra[1], rb[1], rtol=1e-9, atol=0.0))
    if not same.all():
        i = int(np.flatnonzero(~same)[0])
        raise InputError(f"scenario {short(a.scenarios[i])} (#{i}) is not the same scene in both sweeps (its shortest path is "
                         f"{ra[1][i]:.6g} in {a.folder}, {rb[1][i]:.6g} here)", source=str(b.folder / REFERENCE), field="scenarios")


# ----------------------------------------------------------------------------- matching


@dataclasses.dataclass
class Comparison:
    """What :func:`compare` found: the matched pairs of settings and their statistics."""

    title: str  # the sweep's name (or both)
    label_a: str  # "restore=reset", or the folder (and what it changes)
    label_b: str
    key: list  # the parameters matched on
    only_a: list  # parameters only A's runs have (B's leave them null)
    only_b: list
    columns: list  # the parameter columns of a row
    settings: list  # one per matched pair of settings: the columns, "_only_a" and "_only_b" (parameters one side alone reads)
    measures: tuple  # what is compared: outcomes (OUTCOMES) or one metric
    rows: list  # one per setting and measure: "group" (the setting's index), "measure", "test", the columns, STAT_COLUMNS
    pooled: list  # one row per measure, the scene as the unit (empty with a single setting)
    named: set  # the parameters the sweeps sweep or fix (shown in titles where constant)
    heatmap: tuple  # (x, y) preferred axes
    folder: Path | None  # where the files go by default (None: --out is needed)
    best: dict | None = None  # --best: {"metric", "seed", "chosen_on", "compared_on", "a", "b"} (the chosen settings)
    sources: tuple = ()  # the folders compared (a comparison is written into one of them, or outside every run folder)

    @property
    def constants(self) -> dict:
        """Columns with one value in every row that the sweep sweeps or fixes."""
        return _constants(self.settings, self.columns, self.named)

    def rows_of(self, measure: str) -> list:
        return [r for r in self.rows if r["measure"] == measure]


def _format(value) -> str:
    return format_value(value) if value is not None else ""


def _pick_value(axis: str, text: str, values: list, source: str):
    """The axis value the command line's ``text`` names (as written, or as printed)."""
    for v in values:
        if str(v) == text:
            return v
    try:
        x = float(text)
    except ValueError:
        x = None
    if x is not None and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        exact = [v for v in values if v == x]
        if exact:
            return exact[0]
        printed = [v for v in values if format_value(float(v)) == format_value(x)]
        if len(printed) == 1:
            return printed[0]
    raise InputError(f"{short(text)} is not a value of {axis} (its values: {', '.join(_format(v) for v in values)})",
                     source=source, field="--values")



def _groups(run: Run, idx: list, exclude) -> dict:
    """{every parameter but ``exclude`` (None where unread): (S,) int64, the point (row of
    ``run.points``) that ran each scene, -1 where none did} over the points ``idx`` of
    ``run``. Points alike in every parameter are one setting (the first run of each scene
    counts): a folder written before unread parameters were null repeats a variant's
    runs over the parameters it does not read."""
    names = [c for c in ALL_PARAMS if c not in exclude]
    members: dict = {}
    for i in idx:
        members.setdefault(tuple(run.points[i][c] for c in names), []).append(i)
    present = run.present
    out = {}
    for key, ids in members.items():
        rows = np.full(present.shape[1], -1, dtype=np.int64)
        for i in ids:
            rows[(rows < 0) & present[i]] = i
        out[key] = rows
    return out


def match(run_a: Run, idx_a: list, run_b: Run, idx_b: list, exclude=(), differing=()) -> tuple:
    """Match the points ``idx_a`` of ``run_a`` with the points ``idx_b`` of ``run_b``.

    A setting of A and one of B match when they agree on every parameter, except
    ``exclude`` (the axis) and ``differing`` (what two sweeps change), that neither
    leaves null; the parameters one side's variant does not read are not matched on.
    Returns (the parameters matched on, those only A's or only B's runs read, the row
    columns, the settings: dicts of the columns with "_rows_a", "_rows_b" (S,) the point
    of each side that ran each scene, -1 where that side has none or the other side
    lacks the scene)."""
    names = [c for c in ALL_PARAMS if c not in exclude]
    skip = set(differing)
    groups_a, groups_b = _groups(run_a, idx_a, exclude), _groups(run_b, idx_b, exclude)

    def read(values) -> frozenset:
        return frozenset(c for c, v in zip(names, values) if v is not None and c not in skip)

    patterns_b: dict = {}  # the parameters B's settings read -> those settings
    for gb in groups_b:
        patterns_b.setdefault(read(gb), []).append(gb)
    index: dict = {}  # (pattern of B, parameters matched on) -> {their values: B settings}

    def candidates(pattern, common, values_a):
        table = index.get((pattern, common))
        if table is None:
            table = index[(pattern, common)] = {}
            for gb in patterns_b[pattern]:
                vb = dict(zip(names, gb))
                table.setdefault(tuple(vb[c] for c in common), []).append(gb)
        return table.get(tuple(values_a[c] for c in common), [])

    settings, key, only_a, only_b = [], set(), set(), set()
    for ga, rows_a in groups_a.items():
        values_a, read_a = dict(zip(names, ga)), read(ga)
        for pattern in patterns_b:
            common = tuple(c for c in names if c in read_a and c in pattern)
            for gb in candidates(pattern, common, values_a):
                rows_b = groups_b[gb]
                both = (rows_a >= 0) & (rows_b >= 0)
                if not both.any():
                    continue
                values_b = dict(zip(names, gb))
                setting = {"group": len(settings)}
                for c in names:
                    if c in skip:
                        setting[f"{c}_a"], setting[f"{c}_b"] = values_a[c], values_b[c]
                    else:
                        setting[c] = values_a[c] if values_a[c] is not None else values_b[c]
                setting["_only_a"] = read_a - pattern
                setting["_only_b"] = pattern - read_a
                setting["_rows_a"] = np.where(both, rows_a, -1)
                setting["_rows_b"] = np.where(both, rows_b, -1)
                settings.append(setting)
                key.update(common)
                only_a.update(setting["_only_a"])
                only_b.update(setting["_only_b"])
    columns = []
    for c in names:
        if c in skip:
            columns += [f"{c}_a", f"{c}_b"]
        elif any(s[c] is not None for s in settings):
            columns.append(c)
    order = {c: i for i, c in enumerate(ALL_PARAMS)}
    return ([c for c in names if c in key], sorted(only_a, key=order.get), sorted(only_b, key=order.get), columns, settings)


def _paired(run: Run, rows: np.ndarray, measure: str) -> np.ndarray:
    """(S,) float64 the measure of the run at point ``rows[s]`` of each scene (nan at -1)."""
    v = run.values(measure)
    out = np.full(rows.shape, np.nan)
    at = np.flatnonzero(rows >= 0)
    out[at] = v[rows[at], at]
    return out


def measure_rows(run_a: Run, run_b: Run, settings: list, columns: list, measures) -> tuple[list, list]:
    """(rows, pooled): the statistics of every matched setting for every measure (with
    Holm's p over the settings of each measure), and per measure the pooled row with the
    scene as the unit (none with a single setting)."""
    rows, pooled = [], []
    S = run_a.status.shape[1]
    for measure in measures:
        outcome = is_outcome(measure)
        sums = np.zeros((4, S))  # per scene: sum of A - B, count of pairs, sum of A, sum of B
        mine = []
        for setting in settings:
            a, b = _paired(run_a, setting["_rows_a"], measure), _paired(run_b, setting["_rows_b"], measure)
            both = np.isfinite(a) & np.isfinite(b)
            a, b = a[both], b[both]
            if outcome:
                c = paired_counts(a > 0.5, b > 0.5)
                s = paired_comparison(*c)
                stats = {"n": s["n"], "value_a": s["success_a"], "value_b": s["success_b"], "difference": s["difference"],
                         "diff_ci_low": s["diff_ci_low"], "diff_ci_high": s["diff_ci_high"], "only_a": s["only_a"],
                         "only_b": s["only_b"], "p": s["mcnemar_p"] if s["n"] else math.nan}
            else:
                stats = paired_values(a, b)
            at = np.flatnonzero(both)
            sums[0, at] += a - b
            sums[1, at] += 1
            sums[2, at] += a
            sums[3, at] += b
            mine.append({"group": setting["group"], "measure": measure, "test": TESTS["outcome" if outcome else "metric"],
                         **{c: setting[c] for c in columns}, "_only_a": setting["_only_a"], "_only_b": setting["_only_b"], **stats})
        for r, p in zip(mine, holm([r["p"] for r in mine])):
            r["p_holm"] = p
        rows += mine
        if len(settings) > 1:
            pooled.append({"group": POOLED, "measure": measure, "test": TESTS["pooled"], **pooled_by_scene(*sums), "p_holm": math.nan})
    return rows, pooled


def _named(runs) -> set:
    """The parameters the sweeps sweep or fix (their values are shown in the titles)."""
    return {n for run in runs for n in (*run.grid, *run.params)}


def _constants(rows: list, columns: list, named: set) -> dict:
    """Columns with one (non-null) value in every row that a sweep sweeps or fixes."""
    out = {}
    for c in columns:
        values = {r[c] for r in rows}
        if len(values) == 1 and rows[0][c] is not None and c in named:  # (not NAME_a, NAME_b: they name A and B)
            out[c] = rows[0][c]
    return out



def _measures(outcome, metric) -> tuple:
    """The measures the command line asks for (checked before any folder is read)."""
    if outcome is not None and metric is not None:
        raise InputError("give --outcome or --metric, not both", source="command line", field="--metric")
    if outcome is not None:
        if outcome not in OUTCOMES:
            raise InputError(f"{short(outcome)} is not an outcome (one of {', '.join(OUTCOMES)})", source="command line",
                             field="--outcome")
        return (outcome,)
    if metric is not None:
        if metric not in METRICS:
            raise InputError(f"{short(metric)} is not a per-run metric (one of {', '.join(METRICS)}; for the outcomes use "
                             "--outcome)", source="command line", field="--metric")
        return (metric,)
    return OUTCOMES


def _check_best(best, split_seed) -> None:
    if best is not None and best not in (*OUTCOMES, *METRICS):
        raise InputError(f"{short(best)} is neither an outcome ({', '.join(OUTCOMES)}) nor a per-run metric ({', '.join(METRICS)})",
                         source="command line", field="--best")
    if isinstance(split_seed, bool) or not isinstance(split_seed, (int, np.integer)) or not 0 <= split_seed < 2**63:
        raise InputError(f"must be an integer >= 0, got {short(split_seed)}", source="command line", field="--split-seed")


def _check_columns(run: Run, measures, best) -> None:
    for what, field in [*((m, "--metric") for m in measures), (best, "--best")]:
        if what is not None and not is_outcome(what) and what not in run.metric_columns:
            raise InputError(f"{what} is not a column of this sweep's results table (it has {', '.join(run.metric_columns)})",
                             source=str(run.folder / RESULTS), field=field)


def compare(dirs, *, axis: str | None = None, values=None, outcome: str | None = None, metric: str | None = None,
            best: str | None = None, split_seed: int = SPLIT_SEED) -> Comparison:
    """Compare two settings of one finished sweep or two finished sweeps.

    Args:
      dirs: [DIR] (with ``axis``) or [DIR_A, DIR_B].
      axis: the swept parameter whose values are A and B (one folder).
      values: (A, B), two values of ``axis``; needed when it has more than two.
      outcome: compare one outcome ("reached", "collided" or "timeout"); default all three.
      metric: compare a per-run metric of results.parquet instead (one of :data:`METRICS`).
      best: compare each side's best setting by this outcome or metric, chosen on one half of
        the scenes and compared on the other (see the module docstring).
      split_seed: the seed of that split.

    InputError (one line) for any bad input, before anything is written; see the module
    docstring for what is matched and computed."""
    dirs = [Path(d) for d in dirs]
    if not 1 <= len(dirs) <= 2:
        raise InputError(f"give one sweep folder (with --axis) or two, got {len(dirs)}", source="command line", field="DIR")
    if len(dirs) == 1 and axis is None:
        raise InputError("with one sweep folder, say which swept parameter to compare (--axis AXIS)", source="command line",
                         field="--axis")
    if len(dirs) == 2 and axis is not None:
        raise InputError("compares two settings of one sweep folder; with two folders (A and B) leave it out",
                         source="command line", field="--axis")
    if values is not None and axis is None:
        raise InputError("needs --axis (the values are two of its values)", source="command line", field="--values")
    measures = _measures(outcome, metric)
    _check_best(best, split_seed)
    sides = _axis_sides(dirs[0], axis, values) if axis is not None else _folder_sides(dirs[0], dirs[1])
    for run in {id(sides.run_a): sides.run_a, id(sides.run_b): sides.run_b}.values():
        _check_columns(run, measures, best)
    if sides.folder is not None:  # the default output folder: compare/AXIS, with what else was asked
        suffix = (f"_best_{best}" if best is not None else "") + ("" if measures == OUTCOMES else f"_{measures[0]}")
        sides.folder = sides.folder.with_name(sides.folder.name + suffix)
    if best is not None:
        return _compare_best(sides, measures, best, int(split_seed))
    key, only_a, only_b, columns, settings = match(sides.run_a, sides.idx_a, sides.run_b, sides.idx_b, exclude=sides.exclude,
                                                   differing=sides.differing)
    if not settings:
        raise sides.no_match()
    rows, pooled = measure_rows(sides.run_a, sides.run_b, settings, columns, measures)
    return Comparison(sides.title, sides.label_a, sides.label_b, key, only_a, only_b, columns, settings, measures, rows, pooled,
                      _named([sides.run_a, sides.run_b]), sides.run_a.heatmap, sides.folder, None,
                      (sides.run_a.folder, sides.run_b.folder))


@dataclasses.dataclass
class Sides:
    """The runs of A and of B, before matching."""

    run_a: Run
    idx_a: list  # A's points (rows of run_a.points)
    run_b: Run
    idx_b: list
    exclude: set  # the axis (not matched on, not a column)
    differing: list  # what two sweeps change (A's and B's values as columns)
    label_a: str
    label_b: str
    title: str
    folder: Path | None  # the default output folder
    no_match: object  # () -> InputError, when nothing matches


def _no_match(source, why: str) -> InputError:
    return InputError(f"nothing to compare: {why}", source=str(source), field="matching")


def _axis_sides(folder: Path, axis: str, values) -> Sides:
    if axis not in ALL_PARAMS:  # before reading the folder: a typo is said at once
        raise InputError(f"{short(axis)} is not a parameter (one of {', '.join(ALL_PARAMS)})", source="command line", field="--axis")
    run = load_run(folder, "DIR")
    sweep_file = str(folder / SWEEP)
    if axis not in run.grid:
        swept = ", ".join(run.grid) or "none"
        raise InputError(f"{axis} is not swept in this sweep (its axes: {swept})", source=sweep_file, field="--axis")
    axis_values = list(run.grid[axis])
    if len(axis_values) < 2:
        raise InputError(f"{axis} has one value in this sweep ({', '.join(_format(v) for v in axis_values)}): there is nothing "
                         "to compare along it", source=sweep_file, field="--axis")
    if values is None:
        if len(axis_values) != 2:
            raise InputError(f"{axis} has {len(axis_values)} values ({', '.join(_format(v) for v in axis_values)}); say which "
                             f"two to compare (--values A B)", source=sweep_file, field="--values")
        value_a, value_b = axis_values
    else:
        if len(values) != 2:
            raise InputError(f"takes two values (A B), got {len(values)}", source="command line", field="--values")
        value_a, value_b = (_pick_value(axis, str(v), axis_values, sweep_file) for v in values)
        if value_a == value_b:
            raise InputError(f"A and B must differ, got {axis}={_format(value_a)} twice", source="command line", field="--values")
    idx_a = [i for i, p in enumerate(run.points) if p[axis] is not None and p[axis] == value_a]
    idx_b = [i for i, p in enumerate(run.points) if p[axis] is not None and p[axis] == value_b]
    for value, idx in ((value_a, idx_a), (value_b, idx_b)):
        if not idx:
            raise _no_match(folder / RESULTS, f"no run has {axis}={_format(value)} (a variant that does not read {axis} "
                                              "leaves it empty)")
    why = f"no run at {axis}={_format(value_a)} has a run at {axis}={_format(value_b)} of the same scene and parameters"
    return Sides(run, idx_a, run, idx_b, {axis}, [], f"{axis}={_format(value_a)}", f"{axis}={_format(value_b)}", run.name,
                 folder / "compare" / axis, lambda: _no_match(folder / RESULTS, why))


def _folder_sides(folder_a: Path, folder_b: Path) -> Sides:
    if os.path.abspath(folder_a) == os.path.abspath(folder_b) or (folder_a.is_dir() and folder_b.is_dir()
                                                                 and os.path.samefile(folder_a, folder_b)):
        raise InputError("is DIR_A itself; to compare two settings of one sweep, give one folder and --axis",
                         source=str(folder_b), field="DIR_B")
    run_a, run_b = load_run(folder_a, "DIR_A"), load_run(folder_b, "DIR_B")
    check_same_scenarios(run_a, run_b)
    idx_a, idx_b = list(range(len(run_a.points))), list(range(len(run_b.points)))
    seen_a = {c: {p[c] for p in run_a.points if p[c] is not None} for c in ALL_PARAMS}
    seen_b = {c: {p[c] for p in run_b.points if p[c] is not None} for c in ALL_PARAMS}
    # What the two sweeps change: a parameter with one value in each, not the same one.
    differing = [c for c in ALL_PARAMS if len(seen_a[c]) == 1 and len(seen_b[c]) == 1 and seen_a[c] != seen_b[c]]

    def no_match() -> InputError:
        apart = [c for c in ALL_PARAMS if c not in differing and seen_a[c] and seen_b[c] and not seen_a[c] & seen_b[c]]

        def listed(values):
            return ", ".join(_format(v) for v in _ordered(values))

        why = (f"no value of {apart[0]} is in both sweeps ({listed(seen_a[apart[0]])} in {folder_a}; {listed(seen_b[apart[0]])} "
               "here)" if apart else f"no setting of {folder_a} has one here with the same parameters")
        return _no_match(folder_b / RESULTS, why)

    extra_a, extra_b = [f"{c}={_format(run_a.points[0][c])}" for c in differing], [f"{c}={_format(run_b.points[0][c])}" for c in differing]
    for what in ("dtype", "max_steps"):
        if run_a.manifest.get(what) != run_b.manifest.get(what):
            extra_a.append(f"{what} {run_a.manifest.get(what)}")
            extra_b.append(f"{what} {run_b.manifest.get(what)}")
    if not extra_a and run_a.points == run_b.points:
        raise InputError(f"runs the same settings as {folder_a} (the same parameters, dtype and step limit): nothing tells A "
                         "from B; to compare two settings of one sweep, give one folder and --axis", source=str(folder_b), field="DIR_B")
    name_a, name_b = folder_a.name, folder_b.name
    if name_a == name_b:
        name_a, name_b = str(folder_a), str(folder_b)
    label_a = name_a + (f" ({', '.join(extra_a)})" if extra_a else "")
    label_b = name_b + (f" ({', '.join(extra_b)})" if extra_b else "")
    title = run_a.name if run_a.name == run_b.name else f"{run_a.name} vs {run_b.name}"
    return Sides(run_a, idx_a, run_b, idx_b, set(), differing, label_a, label_b, title, None, no_match)


# ----------------------------------------------------------------------------- best against best


def split_scenes(sources: list, present: np.ndarray, seed: int) -> np.ndarray:
    """(S,) bool, True for the scenes that choose the best settings, False for those that
    compare them (and for scenes no run ran). Per source (in order of first appearance)
    the present scenes are shuffled by one ``numpy.random.default_rng(seed)`` stream and
    the first half (rounded down) chooses: the halves keep every source's share."""
    rng = np.random.default_rng(seed)
    choose = np.zeros(len(sources), dtype=bool)
    for label in dict.fromkeys(sources):
        scenes = np.array([s for s, src in enumerate(sources) if src == label and present[s]], dtype=np.int64)
        if scenes.size:
            choose[rng.permutation(scenes)[: scenes.size // 2]] = True
    return choose


def _score(run: Run, rows: np.ndarray, measure: str, scenes: np.ndarray) -> float:
    """A setting's score on ``scenes`` (S,) bool: the rate of an outcome, the median of a metric."""
    v = _paired(run, np.where(scenes, rows, -1), measure)
    v = v[np.isfinite(v)]
    if not v.size:
        return math.nan
    return float(v.mean()) if is_outcome(measure) else float(np.median(v))


def _choose(run: Run, idx: list, exclude, measure: str, scenes: np.ndarray) -> tuple:
    """(parameters, rows (S,), score) of the best setting of ``idx`` by ``measure`` on ``scenes``
    (ties: the first setting by grid index)."""
    names = [c for c in ALL_PARAMS if c not in exclude]
    sign = 1.0 if higher_is_better(measure) else -1.0
    best = None
    for key, rows in _groups(run, idx, exclude).items():
        score = _score(run, rows, measure, scenes)
        if math.isfinite(score) and (best is None or sign * score > sign * best[2]):
            best = (dict(zip(names, key)), rows, score)
    return best


def _compare_best(sides: Sides, measures, best: str, seed: int) -> Comparison:
    run_a, run_b = sides.run_a, sides.run_b
    present = run_a.present[sides.idx_a].any(axis=0) | run_b.present[sides.idx_b].any(axis=0)
    choose = split_scenes(run_a.sources, present, seed)
    compare_on = present & ~choose
    if not choose.any() or not compare_on.any():
        raise InputError(f"needs at least two scenes to choose on one half and compare on the other, got {int(present.sum())}",
                         source=str(run_a.folder / RESULTS), field="--best")
    chosen = []
    for run, idx, label in ((run_a, sides.idx_a, sides.label_a), (run_b, sides.idx_b, sides.label_b)):
        pick = _choose(run, idx, sides.exclude, best, choose)
        if pick is None:
            raise InputError(f"no setting of {label} has a value of {best} on the {int(choose.sum())} choosing scenes",
                             source=str(run.folder / RESULTS), field="--best")
        chosen.append(pick)
    (pa, rows_a, score_a), (pb, rows_b, score_b) = chosen
    names = [c for c in ALL_PARAMS if c not in sides.exclude]
    differing = [c for c in names if pa[c] != pb[c]]
    setting = {"group": 0}
    columns = []
    for c in names:
        if c in differing:
            setting[f"{c}_a"], setting[f"{c}_b"] = pa[c], pb[c]
            columns += [f"{c}_a", f"{c}_b"]
        elif pa[c] is not None:
            setting[c] = pa[c]
            columns.append(c)
    both = compare_on & (rows_a >= 0) & (rows_b >= 0)
    setting.update(_only_a=frozenset(), _only_b=frozenset(), _rows_a=np.where(both, rows_a, -1), _rows_b=np.where(both, rows_b, -1))
    rows, pooled = measure_rows(run_a, run_b, [setting], columns, measures)
    info = {"metric": best, "seed": seed, "chosen_on": int(choose.sum()), "compared_on": int(both.sum()),
            "a": {c: v for c, v in pa.items() if v is not None}, "b": {c: v for c, v in pb.items() if v is not None},
            "score_a": score_a, "score_b": score_b, "swept": sorted({*run_a.grid, *run_b.grid})}
    return Comparison(sides.title, f"{sides.label_a}, best by {best}", f"{sides.label_b}, best by {best}", [], [], [], columns,
                      [setting], measures, rows, pooled, _named([run_a, run_b]), run_a.heatmap, sides.folder, info,
                      (run_a.folder, run_b.folder))




# ----------------------------------------------------------------------------- figures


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


def _ordered(values) -> tuple:
    values = list(dict.fromkeys(values))
    return tuple(sorted(values)) if all(is_number(v) for v in values) else tuple(values)


def _value_name(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def _varying(rows: list, columns: list) -> list:
    """The columns with more than one value (not counting null) over ``rows``."""
    return [c for c in columns if len({r[c] for r in rows if r[c] is not None}) > 1]


def plan_figures(comp: Comparison) -> list[Heatmap]:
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
        out += _plan_measure(comp, measure, [i for i, r in enumerate(comp.rows) if r["measure"] == measure], seen)
    return out


def _plan_measure(comp, measure: str, ids_of_measure: list, seen: set) -> list[Heatmap]:
    everywhere = _varying([comp.rows[i] for i in ids_of_measure], comp.columns)
    parts: dict = {}
    for i in ids_of_measure:
        parts.setdefault(frozenset(c for c in comp.columns if comp.rows[i][c] is None), []).append(i)
    out = []
    for members in parts.values():
        rows = [comp.rows[i] for i in members]
        columns = [c for c in comp.columns if rows[0][c] is not None]
        varying = _varying(rows, columns)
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
        xs = _ordered(r[x] for r in rows)
        ys = _ordered(r[y] for r in rows) if y else (None,)
        unread_b = tuple(c for c in (x, y) if c and all(c in r["_only_a"] for r in rows))
        unread_a = tuple(c for c in (x, y) if c and all(c in r["_only_b"] for r in rows))
        combos: dict = {}
        for i, r in zip(members, rows):
            combos.setdefault(tuple(r[c] for c in others), []).append(i)
        for combo, ids in combos.items():
            fixed = dict(zip(others, combo))
            mine = [comp.rows[i] for i in ids]
            constants = {c: v for c, v in _constants(mine, columns, comp.named).items() if c not in fixed and c not in (x, y)}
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




# ----------------------------------------------------------------------------- files


def _csv_value(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.10g}" if isinstance(v, float) else str(v)


def write_csv(comp: Comparison, path: Path) -> None:
    """``compare.csv``: one row per matched pair of settings and measure (``group`` 0, 1,
    ... the setting; ``measure`` the outcome or metric; ``test`` mcnemar or wilcoxon), then
    a pooled row per measure (``group`` = "pooled", ``test`` = sign, parameters empty)."""
    import csv

    from apfjax.files import atomic_write

    header = [*ROW_LABELS, *comp.columns, *STAT_COLUMNS]
    with atomic_write(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        for r in [*comp.rows, *comp.pooled]:
            writer.writerow([r["group"], comp.label_a, comp.label_b, r["measure"], r["test"], *(_csv_value(r.get(c)) for c in comp.columns),
                             *(_csv_value(r[c]) for c in STAT_COLUMNS)])


def _claims(folder: Path) -> bool:
    """Whether ``folder`` holds a manifest that says the folder is apfjax's."""
    try:
        data = json.loads((folder / runfolder.MANIFEST).read_bytes().decode("utf-8"))
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(data, dict) and data.get("format") == runfolder.FORMAT


def owning_run_folder(out: Path) -> tuple[Path, str] | None:
    """(the apfjax run folder that ``out`` is in or is, ``out`` relative to it in POSIX
    form, "" for the folder itself), or None when ``out`` is in none."""
    path = Path(os.path.abspath(out))
    for folder in (path, *path.parents):
        if _claims(folder):
            rel = path.relative_to(folder).as_posix()
            return folder, "" if rel == "." else rel
    return None


def _check_destination(out: Path, owner) -> None:
    """Refuse (before anything is written) an out folder that is a file, or one reached
    through a link or a file inside an apfjax run folder."""
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", source=str(out), field="--out")
    if owner is None:
        return
    folder, rel = owner
    if "\\" in rel or "\x00" in rel:
        raise InputError("a folder inside an apfjax run folder needs a plain name (no backslash)", source=str(out), field="--out")
    where = folder
    for part in rel.split("/") if rel else ():
        where = where / part
        if where.is_symlink() or (where.exists() and not where.is_dir()):
            raise InputError(f"{where} is a symbolic link or not a folder; apfjax writes into a run folder only through folders "
                             "it made", source=str(out), field="--out")


@dataclasses.dataclass
class Written:
    folder: Path
    csv: Path
    figures: list
    owner: Path | None  # the run folder whose manifest lists the files
    left: list  # files of an earlier compare in an out folder outside any run folder, not written this time


def write(comp: Comparison, out=None) -> Written:
    """Write ``compare.csv`` and the difference heatmaps into ``out`` (default: the
    comparison's folder, ``DIR/compare/AXIS``). Inside an apfjax run folder: under its
    lock, each file listed in its manifest before it is written; files an earlier compare
    wrote there that this one does not are removed (and unlisted)."""
    from apfjax.files import make_folder

    if out is None and comp.folder is None:
        raise InputError("is needed to compare two folders (where compare.csv and the heatmaps go)", source="command line",
                         field="--out")
    if out is not None and not str(out).strip():
        raise InputError("is empty; name the folder for compare.csv and the heatmaps", source="command line", field="--out")
    out = Path(out) if out is not None else comp.folder
    owner = owning_run_folder(out)
    if owner is not None and comp.sources and not any(_same_folder(owner[0], f) for f in comp.sources):
        raise InputError(f"is inside the apfjax run folder {owner[0]}, which this comparison does not compare; a comparison goes "
                         "into a folder it compares or outside every run folder", source=str(out), field="--out")
    _check_destination(out, owner)
    figures = plan_figures(comp)
    names = [CSV, *(f.name for f in figures)]
    if owner is None:
        ours = _marked(out)
        foreign = sorted(p.name for p in out.iterdir() if p.name in (*names, MARKER) and p.name not in ours) if out.is_dir() else []
        if foreign:
            raise InputError(f"holds {', '.join(foreign[:3])}, which apfjax compare did not write there (no {MARKER} lists "
                             "it); choose another --out", source=str(out), field="--out")
        made = _missing_folders(out)
        make_folder(out, "--out")
        try:
            _mark(out, sorted({*ours, *names}))  # listed before written
            left = sorted(p.name for p in out.iterdir() if p.is_file() and OWN_NAME.fullmatch(p.name) and p.name not in names)
            _write_files(comp, out, figures)
        except BaseException:
            if made:  # a folder this compare made: nothing of it is left behind
                _remove_made(out, [*names, MARKER], made)
            raise
        return Written(out, out / CSV, [out / f.name for f in figures], None, left)
    folder, rel = owner
    listed = [f"{rel}/{n}" if rel else n for n in names]
    try:
        lock = runfolder.FolderLock(folder)
    except InputError as exc:
        raise InputError(exc.detail, source=exc.source) from None
    try:
        manifest = _manifest(folder)  # again, under the lock
        if manifest is None:
            raise InputError(f"holds no {runfolder.MANIFEST} any more", source=str(folder))
        earlier = [n for n in manifest["files"] if n.rpartition("/")[0] == rel and OWN_NAME.fullmatch(n.rpartition("/")[2])]
        manifest["files"] = list(dict.fromkeys([*manifest["files"], *listed]))
        runfolder.write_manifest(folder, manifest)  # listed before written
        made = _missing_folders(out)
        make_folder(out, "--out")
        try:
            _write_files(comp, out, figures)
        except BaseException:
            if made:  # unlisted again, and the folders this compare made removed: as before the command
                _remove_made(out, names, made)
                manifest["files"] = [n for n in manifest["files"] if n not in listed or n in earlier]
                runfolder.write_manifest(folder, manifest)
            raise
        from apfjax.files import sha256_file

        sums = {n: v for n, v in (manifest.get("compare_outputs") or {}).items() if n not in earlier}
        manifest["compare_outputs"] = {**sums, **{n: sha256_file(folder / n) for n in listed}}  # verified when read back
        runfolder.write_manifest(folder, manifest)
        stale = [n for n in earlier if n not in listed]
        for name in stale:
            path = folder / name
            if path.is_file() and not path.is_symlink():
                _remove(path)
        if stale:
            manifest["files"] = [n for n in manifest["files"] if n not in stale]
            runfolder.write_manifest(folder, manifest)
    finally:
        lock.release()
    return Written(out, out / CSV, [out / f.name for f in figures], folder, [])


def _same_folder(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def _missing_folders(out: Path) -> list:
    """``out`` and its parents that do not exist yet, deepest first (what make_folder will make)."""
    return [p for p in (out, *out.parents) if not os.path.lexists(p)]


def _remove_made(out: Path, names: list, made: list) -> None:
    """Remove the files ``names`` this compare wrote into ``out``, a folder it made, then the
    folders ``made`` once empty; never anything else."""
    for name in names:
        path = out / name
        if path.is_file() and not path.is_symlink():
            path.unlink(missing_ok=True)
    for folder in made:
        try:
            folder.rmdir()  # only an empty folder
        except OSError:
            break


def _marked(out: Path) -> set:
    """The files ``out/compare.json`` says apfjax compare wrote (empty without a valid one)."""
    try:
        data = json.loads((out / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return set()
    if not isinstance(data, dict) or data.get("format") != MARKER_FORMAT or not isinstance(data.get("files"), list):
        return set()
    return {n for n in data["files"] if isinstance(n, str) and OWN_NAME.fullmatch(n)} | {MARKER}


def _mark(out: Path, names: list) -> None:
    from apfjax.files import atomic_write

    with atomic_write(out / MARKER) as tmp:
        tmp.write_text(json.dumps({"format": MARKER_FORMAT, "files": names}, indent=1) + "\n")


def _remove(path: Path) -> None:
    from apfjax.errors import OutputError

    try:
        path.unlink(missing_ok=True)
    except OSError as exc:
        raise OutputError(path, exc, action="cannot remove") from None


def _write_files(comp: Comparison, out: Path, figures: list) -> None:
    write_csv(comp, out / CSV)
    for fig in figures:
        draw_figure(comp, fig, out / fig.name)




# ----------------------------------------------------------------------------- report


def p_value(p: float) -> str:
    """A p-value as printed: 3 significant digits; one that underflowed to 0 as ``< 1e-300``; nan as ``-``."""
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return "-"
    return "< 1e-300" if p == 0 else f"{p:.3g}"


def _num(v, rate: bool) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3f}" if rate else format_value(v)


def _signed(v, rate: bool) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:+.3f}" if rate else (f"{v:+.4g}" if v else "0")


def _interval(r: dict, rate: bool) -> str:
    return f"{_signed(r['difference'], rate)} [{_signed(r['diff_ci_low'], rate)}, {_signed(r['diff_ci_high'], rate)}]"


def _marked_p(p) -> str:
    return p_value(p) + ("*" if p is not None and not math.isnan(p) and p < ALPHA else "")


def _setting_cells(rows: list, measures, single: bool) -> dict:
    """The printed cells of one setting (``rows``: its row of each measure, in order;
    ``single``: the comparison's only setting, whose Holm p is its p)."""
    if len(measures) > 1:  # the outcomes side by side
        cells = {"n": rows[0]["n"]}
        for r in rows:
            m = r["measure"]
            cells[f"{m} A/B"] = f"{_num(r['value_a'], True)}/{_num(r['value_b'], True)}"
            cells[f"{m} only"] = f"{r['only_a']}/{r['only_b']}"
            cells[f"{m} p" if single else f"{m} p_holm"] = _marked_p(r["p_holm"])
        return cells
    (r,) = rows
    rate = is_outcome(r["measure"])
    head = ("A", "B", "A-B [95% CI]", "only_a", "only_b", "McNemar p") if rate else \
        ("median A", "median B", "median A-B [95% CI]", "A>B", "B>A", "Wilcoxon p")
    values = (_num(r["value_a"], rate), _num(r["value_b"], rate), _interval(r, rate), r["only_a"], r["only_b"], p_value(r["p"]))
    return {"n": r["n"], **dict(zip(head, values)), **({} if single else {"p_holm": _marked_p(r["p_holm"])})}


def _setting_order(rows: list) -> tuple:
    def finite(v, default):
        return default if v is None or math.isnan(v) else v

    return (min(finite(r["p_holm"], 1.0) for r in rows), -max(abs(finite(r["difference"], 0.0)) for r in rows), rows[0]["group"])


def _pooled_lines(comp: Comparison) -> list:
    if not comp.pooled:
        return []
    cells = []
    for r in comp.pooled:
        rate = is_outcome(r["measure"])
        cells.append({"measure": r["measure"], "scenes": r["n"], "A": _num(r["value_a"], rate), "B": _num(r["value_b"], rate),
                      "mean A-B [95% CI]": _interval(r, rate), "A higher": r["only_a"], "B higher": r["only_b"],
                      "sign p": p_value(r["p"])})
    head = ("pooled with the scene as the unit (per scene the mean A-B over its matched settings; A, B: the scenes' mean "
            f"{'rates' if is_outcome(comp.measures[0]) else 'values'}; interval: bootstrap over scenes; exact sign test over the "
            "scenes where A or B is higher):")
    return [head, format_table(cells, list(cells[0]))]


def _scenes(n: int) -> str:
    return f"{n:,} scene{'s' if n != 1 else ''}"


def _best_lines(comp: Comparison) -> list:
    b = comp.best
    if b is None:
        return []
    rate = is_outcome(b["metric"])
    how = f"{'rate' if rate else 'median'} of {b['metric']}, {'highest' if higher_is_better(b['metric']) else 'lowest'}"
    lines = [f"best by {how}: chosen on {_scenes(b['chosen_on'])}, compared on {b['compared_on']:,} others (split seed "
             f"{b['seed']}, by source)"]
    for side in ("a", "b"):
        shown = {c: v for c, v in b[side].items() if c in b["swept"]} or b[side]
        params = ", ".join(f"{c}={_format(v)}" for c, v in shown.items())
        lines.append(f"  {side.upper()} chose {params} ({b['metric']} {_num(b['score_' + side], rate)} on the choosing scenes)")
    return lines


def _shown_in_report(written: Written) -> bool:
    """Whether the run folder's report shows this comparison (it reads compare/NAME/compare.csv)."""
    try:
        rel = Path(os.path.abspath(written.csv)).relative_to(os.path.abspath(written.owner)).as_posix()
    except ValueError:
        return False
    return REPORTED_CSV.fullmatch(rel) is not None


def format_report(comp: Comparison, written: Written | None = None, top: int = TOP) -> str:
    """The printed summary: what A and B are and what was matched, the settings where
    they differ most (by Holm-adjusted p), the pooled rows, and where the files are."""
    settings = comp.settings
    varying = _varying(settings, comp.columns)
    by_setting: dict = {}
    for r in comp.rows:
        by_setting.setdefault(r["group"], []).append(r)
    per = sorted({rows[0]["n"] for rows in by_setting.values()})
    scenes = f"{per[0]}" if len(per) == 1 else f"{per[0]}-{per[-1]}"
    matched_on = [c for c in comp.key if c in varying]
    what = "outcomes" if len(comp.measures) > 1 else comp.measures[0]
    lines = [f"{comp.title}: A = {comp.label_a}, B = {comp.label_b}",
             f"{len(settings)} matched setting{'s' if len(settings) != 1 else ''}, {scenes} paired scenes "
             f"{'each' if len(settings) > 1 else ''}".rstrip() + f"; comparing {what}"
             + (f"; matched on the scene and {', '.join(matched_on)}" if matched_on else "")
             + (f"; A alone reads {', '.join(comp.only_a)}" if comp.only_a else "")
             + (f"; B alone reads {', '.join(comp.only_b)}" if comp.only_b else "")]
    lines += _best_lines(comp)
    if comp.constants and comp.best is None:
        lines.append("the same in every setting: " + ", ".join(f"{c}={_format(v)}" for c, v in comp.constants.items()))
    shown = sorted(by_setting.values(), key=_setting_order)[:top]
    test = "exact McNemar" if is_outcome(comp.measures[0]) else "Wilcoxon signed-rank"
    if len(settings) > 1:
        lines.append(f"settings where A and B differ most ({len(shown)} of {len(settings)}, by Holm-adjusted p over the "
                     f"{len(settings)} settings; {test} test; * p_holm < {ALPHA}):")
    else:
        lines.append(f"the matched setting ({test} test; * p < {ALPHA}):")
    cells = [{**{c: "-" if settings[rows[0]["group"]][c] is None else settings[rows[0]["group"]][c] for c in varying},
              **_setting_cells(rows, comp.measures, len(settings) == 1)} for rows in shown]
    lines.append(format_table(cells, list(cells[0])))
    lines += _pooled_lines(comp)
    if written is not None:
        figs = len(written.figures)
        lines.append(f"wrote {written.csv} and {figs} difference heatmap{'s' if figs != 1 else ''}"
                     + (f" in {written.folder}" if figs else ""))
        if written.owner is not None and _shown_in_report(written):
            lines.append(f"apfjax report {written.owner} adds this comparison to {written.owner / 'report.html'}")
        if written.left:
            lines.append(f"note: {written.folder} also holds {len(written.left)} file(s) this compare did not write "
                         f"({', '.join(written.left[:3])}{', ...' if len(written.left) > 3 else ''}), left as they are")
    return "\n".join(lines)


def run_compare(dirs, *, axis=None, values=None, out=None, outcome=None, metric=None, best=None,
                split_seed=SPLIT_SEED) -> tuple[Comparison, Written]:
    """``apfjax compare``: :func:`compare` then :func:`write`."""
    if out is None and len(dirs) == 2 and axis is None:  # said before reading anything
        raise InputError("is needed to compare two folders (where compare.csv and the heatmaps go)", source="command line",
                         field="--out")
    comp = compare(dirs, axis=axis, values=values, outcome=outcome, metric=metric, best=best, split_seed=split_seed)
    return comp, write(comp, out)
