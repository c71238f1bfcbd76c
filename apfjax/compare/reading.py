"""A finished sweep folder read for comparing: :class:`Run` (its manifest, ``sweep.toml``
and ``results.parquet``, checked against their checksums), the values of a measure per
run, and the check that two sweeps ran the same scenarios."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np

from apfjax.compare.measures import METRICS, OUTCOMES, is_outcome
from apfjax.errors import InputError, short
from apfjax.files import VerifiedFile, arrow_source
from apfjax.manifest import Manifest
from apfjax.metrics import METRIC_KINDS
from apfjax.params import UNUSED_BY_VARIANT
from apfjax.results_check import check_metric_values, check_results
from apfjax.run_folder import MANIFEST, RunFolder
from apfjax.sweep.spec import ALL_PARAMS, load_sweep

RESULTS, SWEEP, REFERENCE = "results.parquet", "sweep.toml", "reference.parquet"


@dataclasses.dataclass
class Run:
    """A finished sweep folder, read for comparing."""

    folder: Path
    name: str  # the sweep's name
    manifest: Manifest
    grid: dict  # swept axes {name: [values]} (sweep.toml)
    params: dict  # fixed parameters (sweep.toml)
    heatmap: tuple  # (x, y) of sweep.toml's [heatmap], either may be None
    points: list  # per grid point, ascending grid index: {parameter: value, None where its variant does not read it}
    grid_index: np.ndarray  # (G,) the grid index of each point
    status: np.ndarray  # (G, S) int8: the STATUS_NAMES index of scene s's run at point g, -1 where there is none
    scenarios: list  # (S,) scenario names by scenario_index
    sources: list  # (S,) the scenario source (its label) of each scene
    digests: list  # (S,) each scene's SHA-256 (start, goal, robot, obstacles); None in a folder written before it was recorded
    results: VerifiedFile  # the verified results table's bytes, read again for a metric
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



def run_folder_manifest(folder: Path) -> Manifest | None:
    """The folder's validated manifest (None without one), refusals worded for compare."""
    try:
        return RunFolder(folder).read()
    except InputError as exc:
        head, _, tail = exc.detail.rpartition("; ")
        detail = head if head and "out folder" in tail else exc.detail  # advice about --out of apfjax sweep
        raise InputError(detail, source=exc.source, field=exc.field) from None



def _read_sweep_file(path: VerifiedFile) -> dict:
    try:
        data = tomllib.loads(path.text())
    except (InputError, tomllib.TOMLDecodeError, RecursionError, ValueError) as exc:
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
        pf = pq.ParquetFile(arrow_source(path))
    except (OSError, pa.ArrowException) as exc:
        raise InputError(f"cannot be read as Parquet ({short(str(exc))})", source=str(path)) from None
    names_in = pf.schema_arrow.names
    missing = [c for c in ID_COLUMNS if c not in names_in]
    if missing:
        raise InputError("is missing from the results table", source=str(path), field=missing[0])
    params = [c for c in ALL_PARAMS if c in names_in]  # a parameter newer than the folder: null throughout
    extra = [c for c in ("source", "scene_sha256") if c in names_in]
    counts = [c for c, kind in METRIC_KINDS.items() if kind == "count" and c in names_in]  # checked: integers >= 0
    columns = [*ID_COLUMNS, *extra, *params, *counts]
    points, names = {}, {}
    gs, ss, codes = [], [], []
    try:
        for batch in pf.iter_batches(columns=columns, batch_size=65536):
            g = np.asarray(batch.column("grid_index"), dtype=np.int64)
            s = np.asarray(batch.column("scenario_index"), dtype=np.int64)
            code = check_metric_values(batch, path, None)
            gs.append(g)
            ss.append(s)
            codes.append(code)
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
            [r.get("scene_sha256") for r in scen], metric_columns)



def _read_metric(run: Run, name: str) -> np.ndarray:
    """(G, S) float64 values of column ``name`` of the run's results table (nan: null or no run)."""
    pa, pc, pq = _arrow()
    out = np.full(run.status.shape, np.nan)
    try:
        for batch in pq.ParquetFile(arrow_source(run.results)).iter_batches(columns=["grid_index", "scenario_index", name], batch_size=65536):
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
    manifest = run_folder_manifest(folder)
    if manifest is None:
        raise InputError(f"holds no {MANIFEST}, so it is not an apfjax sweep folder", source=str(folder), field=field)
    if not manifest.complete:
        raise InputError("the sweep is unfinished (complete: false); finish it first (apfjax sweep SWEEP.toml --out DIR "
                         "--resume)", source=str(folder / MANIFEST), field="complete")
    sweep_file = RunFolder(folder).verified(manifest, SWEEP)
    sweep = _read_sweep_file(sweep_file)
    results = RunFolder(folder).verified(manifest, RESULTS)
    check_results(results, load_sweep(sweep_file, files_must_exist=False), manifest)
    points, grid_index, status, names, sources, digests, metric_columns = _read_results(results)
    heatmap = sweep.get("heatmap", {})
    return Run(folder, str(sweep.get("name", folder.name)), manifest, dict(sweep.get("grid", {})), dict(sweep.get("params", {})),
               (heatmap.get("x"), heatmap.get("y")), points, grid_index, status, names, sources, digests, results, metric_columns)



def _reference(run: Run):
    """(feasible (S,), shortest_length (S,)) of the run's reference.parquet, or None."""
    if not (run.folder / REFERENCE).is_file():
        return None
    import pyarrow.parquet as pq

    path = RunFolder(run.folder).verified(run.manifest, REFERENCE)
    table = pq.read_table(arrow_source(path), columns=["scenario_index", "feasible", "shortest_length"])
    order = np.argsort(np.asarray(table.column("scenario_index")))
    return (np.asarray(table.column("feasible"), dtype=bool)[order], np.asarray(table.column("shortest_length"), dtype=float)[order])



def check_same_scenarios(a: Run, b: Run) -> None:
    """Refuse (InputError) two sweeps whose scenarios differ: names and order, and the
    scenes themselves (start, goal, robot and obstacles, by their digests; for folders
    written before digests were recorded, the shortest-path references where both have one)."""
    where = str(b.folder / RESULTS)
    if len(a.scenarios) != len(b.scenarios):
        raise InputError(f"the sweeps run different scenarios: {len(a.scenarios):,} in {a.folder}, {len(b.scenarios):,} here",
                         source=where, field="scenarios")
    for i, (x, y) in enumerate(zip(a.scenarios, b.scenarios)):
        if x != y:
            raise InputError(f"the sweeps run different scenarios: #{i} is {short(x)} in {a.folder} and {short(y)} here",
                             source=where, field="scenarios")
    if None not in a.digests and None not in b.digests:
        for i, (x, y) in enumerate(zip(a.digests, b.digests)):
            if x != y:
                raise InputError(f"scenario {short(a.scenarios[i])} (#{i}) is not the same scene in both sweeps (its start, goal, "
                                 f"robot or obstacles differ between {a.folder} and here)", source=where, field="scenarios")
        return
    ra, rb = _reference(a), _reference(b)
    if ra is None or rb is None or len(ra[0]) != len(rb[0]):
        return
    same = (ra[0] == rb[0]) & ((ra[1] == rb[1]) | np.isclose(ra[1], rb[1], rtol=1e-9, atol=0.0))
    if not same.all():
        i = int(np.flatnonzero(~same)[0])
        raise InputError(f"scenario {short(a.scenarios[i])} (#{i}) is not the same scene in both sweeps (its shortest path is "
                         f"{ra[1][i]:.6g} in {a.folder}, {rb[1][i]:.6g} here)", source=str(b.folder / REFERENCE), field="scenarios")



def scene_values(run: Run, rows: np.ndarray, measure: str) -> np.ndarray:
    """(S,) float64 the measure of the run at point ``rows[s]`` of each scene (nan at -1)."""
    v = run.values(measure)
    out = np.full(rows.shape, np.nan)
    at = np.flatnonzero(rows >= 0)
    out[at] = v[rows[at], at]
    return out

