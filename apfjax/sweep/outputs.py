"""The sweep's tables: ``results.parquet`` (one row per run) and ``summary.csv`` (one
row per grid point and scenario source, and one pooling the sources), written atomically
(a reader never sees half a file). A parameter the run's variant does not read is null
(empty in the CSV): it was not used."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from apfjax.files import arrow_source, atomic_write
from apfjax.metrics import run_time
from apfjax.params import NUMERIC_FIELDS, UNUSED_BY_VARIANT
from apfjax.scenarios import Scenarios
from apfjax.stats import bootstrap_mean_interval, wilson_interval
from apfjax.sweep.spec import ALL_PARAMS, POOLED, SUMMARY_COLUMNS, SweepSpec

# A reached run whose path plus its final distance to the goal is shorter than the
# shortest free path (by more than this relative margin, the dtype's rounding of a path
# length summed step by step) crossed an obstacle between two step positions.
BELOW_REFERENCE = {"float32": 1e-4, "float64": 1e-9}


def below_reference(reached: np.ndarray, path_length: np.ndarray, final_distance: np.ndarray, shortest: np.ndarray,
                    dtype: str) -> np.ndarray:
    """(runs,) reached runs shorter than any free path allows (every reached run of an
    infeasible scenario included): arrays of one value per run."""
    return reached & ~(path_length + final_distance >= shortest * (1.0 - BELOW_REFERENCE[dtype]))


def param_types() -> dict[str, pa.DataType]:
    types = {f: pa.float64() for f in NUMERIC_FIELDS}
    types.update(K=pa.int32(), restore=pa.string(), variant=pa.string(), collision_check=pa.string())
    return {f: types[f] for f in ALL_PARAMS}


def used_params(point: dict) -> dict:
    """``point``'s parameters, None where its variant does not read them."""
    unused = UNUSED_BY_VARIANT[point["variant"]]
    return {f: (None if f in unused else point[f]) for f in ALL_PARAMS}


def grid_table(spec: SweepSpec) -> pa.Table:
    """(G rows) grid_index and every parameter's value at that grid point (null where
    the point's variant does not read it)."""
    points = [used_params(p) for p in spec.grid_points()]
    cols = {"grid_index": pa.array(np.arange(len(points), dtype=np.int32))}
    for f, typ in param_types().items():
        cols[f] = pa.array([p[f] for p in points], typ)
    return pa.table(cols)


def reference_columns(scenario_index: np.ndarray, status: np.ndarray, path_length: np.ndarray, reference) -> dict:
    """Per run (arrays of one value per run): ``feasible`` and ``shortest_length`` of its scenario, and
    ``optimality = path_length / shortest_length`` for reached runs of feasible
    scenarios (NaN otherwise). status: (runs,) the status names."""
    feasible = reference.feasible[scenario_index]
    shortest = reference.length[scenario_index]
    ok = (status == "reached") & feasible
    with np.errstate(divide="ignore", invalid="ignore"):
        optimality = np.where(ok, path_length / np.where(ok, shortest, 1.0), np.nan)
    return {"feasible": pa.array(feasible), "shortest_length": pa.array(shortest, pa.float64()),
            "optimality": pa.array(optimality, pa.float64())}


def barn_scores(reached: np.ndarray, time: np.ndarray, reference_path_length: np.ndarray) -> np.ndarray:
    """(runs,) float64 the BARN challenge's score of each run: ``success * T_opt /
    clip(time, 2 T_opt, 8 T_opt)`` with ``T_opt`` the scene's reference path length / 2
    (its ``run.py``); NaN for a scene without a reference path. Arrays of one value per run."""
    t_opt = np.asarray(reference_path_length, np.float64) / 2.0
    with np.errstate(invalid="ignore"):
        score = np.where(reached, t_opt / np.clip(np.asarray(time, np.float64), 2.0 * t_opt, 8.0 * t_opt), 0.0)
    return np.where(np.isnan(t_opt), np.nan, score)


def scene_digests(scenarios: Scenarios) -> list[str]:
    """(S,) the SHA-256 of each scene: its start, goal, robot radius and its obstacles
    (centre, radius, influence, in order) as float64 bytes. Two sweeps ran the same scene
    exactly when the digests are equal, whatever the scenes are named."""
    import hashlib

    out = []
    for s in range(len(scenarios)):
        keep = scenarios.obstacle_mask[s]
        parts = (scenarios.start[s], scenarios.goal[s], scenarios.robot_radius[s:s + 1], scenarios.obstacle_xy[s][keep],
                 scenarios.obstacle_radius[s][keep], scenarios.obstacle_influence[s][keep])
        h = hashlib.sha256(b"apfjax-scene-1")
        for part in parts:
            h.update(np.ascontiguousarray(part, dtype="<f8").tobytes())
        out.append(h.hexdigest())
    return out


def write_results(path: Path, chunk_tables: Iterable[pa.Table], spec: SweepSpec, scenarios: Scenarios, reference,
                  sources: np.ndarray) -> int:
    """Stream chunk tables (in grid-index order) into ``results.parquet``, joined with the
    grid's parameters, each scenario's source label (``sources`` (S,)), the metrics derived
    on the host (``time``, float64: ``steps * lam / speed``) and the scenarios' reference
    (:func:`reference_columns`); returns rows."""
    grid = grid_table(spec)
    names = pa.array(scenarios.names, pa.string())
    labels = pa.array(list(sources), pa.string())
    digests = pa.array(scene_digests(scenarios), pa.string())
    paths = np.asarray(scenarios.reference_path_length, np.float64)
    writer = None
    rows = 0
    with atomic_write(path) as tmp:
        try:
            for table in chunk_tables:
                g = table.column("grid_index")
                cols = {
                    "scenario": names.take(table.column("scenario_index")),
                    "scenario_index": table.column("scenario_index"),
                    "source": labels.take(table.column("scenario_index")),
                    "scene_sha256": digests.take(table.column("scenario_index")),
                    "grid_index": g,
                }
                for f in ALL_PARAMS:
                    cols[f] = grid.column(f).take(g)
                for name in table.column_names:
                    if name not in cols:
                        cols[name] = table.column(name)
                cols["time"] = pa.array(run_time(table.column("steps").to_numpy(), cols["lam"].to_numpy(zero_copy_only=False),
                                                 cols["speed"].to_numpy(zero_copy_only=False)), pa.float64())
                status = np.asarray(table.column("status").to_pylist(), dtype=object)
                cols.update(reference_columns(table.column("scenario_index").to_numpy(), status,
                                              table.column("path_length").to_numpy(), reference))
                length = paths[table.column("scenario_index").to_numpy()]
                none = np.isnan(length)  # a scene without a benchmark reference path: null, not a number
                cols["reference_path_length"] = pa.array(length, pa.float64(), mask=none)
                cols["barn_score"] = pa.array(barn_scores(status == "reached", cols["time"].to_numpy(), length), pa.float64(),
                                              mask=none)
                out = pa.table(cols)
                if writer is None:
                    writer = pq.ParquetWriter(tmp, out.schema, compression="zstd")
                writer.write_table(out)
                rows += out.num_rows
        finally:
            if writer is not None:
                writer.close()
    return rows


SUMMARY_INPUTS = ("status", "steps", "time", "path_ratio", "path_length", "final_distance", "feasible", "shortest_length", "optimality",
                  "max_cut", "barn_score")  # the results columns a summary row is made of
LATER_INPUTS = ("max_cut", "time", "barn_score")  # not in a results table written before them


def _summary_row(c: dict, dtype: str) -> dict:
    """The summary columns of one group of runs (``c``: column name -> (n,) array)."""
    status = c["status"]
    n = len(status)
    ok = status == "reached"
    k = int(ok.sum())
    lo, hi = wilson_interval(k, n)
    feasible = c["feasible"].astype(bool)
    nf, kf = int(feasible.sum()), int((ok & feasible).sum())
    flo, fhi = wilson_interval(kf, nf)
    below = below_reference(ok, c["path_length"], c["final_distance"], c["shortest_length"], dtype)
    optimal = c["optimality"][ok & feasible]
    cut = c["max_cut"] > 0 if "max_cut" in c else None  # (a results table written before max_cut has none)
    score = c["barn_score"].astype(np.float64) if "barn_score" in c else np.zeros(0)
    score = score[~np.isnan(score)]  # the runs of scenes with a BARN reference path
    score_lo, score_hi = bootstrap_mean_interval(score)
    return dict(
        runs=n,
        success_rate=k / n,
        collision_rate=float((status == "collided").mean()),
        timeout_rate=float((status == "timeout").mean()),
        success_ci_low=lo,
        success_ci_high=hi,
        median_steps_success=float(np.median(c["steps"][ok])) if k else math.nan,
        median_time_success=float(np.median(c["time"][ok])) if k and "time" in c else math.nan,
        median_path_ratio_success=float(np.median(c["path_ratio"][ok])) if k else math.nan,
        feasible_runs=nf,
        success_rate_feasible=kf / nf if nf else math.nan,
        success_feasible_ci_low=flo,
        success_feasible_ci_high=fhi,
        median_optimality_success=float(np.median(optimal)) if len(optimal) else math.nan,
        below_reference_runs=int(below.sum()),
        cut_runs=int(cut.sum()) if cut is not None else None,
        success_rate_clean=float((ok & ~cut).mean()) if cut is not None else math.nan,
        barn_runs=int(score.size),
        mean_barn_score=float(score.mean()) if score.size else math.nan,
        barn_score_ci_low=score_lo,
        barn_score_ci_high=score_hi,
    )


def group_rows(keys: dict, c: dict, labels, dtype: str) -> list[dict]:
    """The summary rows of one group of runs (``c``: column name -> (n,) array, ``source``
    among them): the row pooling every source, then, when the sweep has more than one
    source (``labels``), one row per source with runs in the group; each starts with
    ``keys``."""
    rows = [{**keys, "source": POOLED, **_summary_row(c, dtype)}]
    if len(labels) > 1:
        for label in labels:
            mine = c["source"] == label
            if mine.any():
                rows.append({**keys, "source": label, **_summary_row({k: v[mine] for k, v in c.items()}, dtype)})
    return rows


def column_arrays(batch, names) -> dict:
    """{name: (n,) array} of a pyarrow table or record batch: ``status`` and ``source`` as
    object arrays of strings, the rest as NumPy's."""
    return {k: (np.asarray(batch.column(k).to_pylist(), dtype=object) if k in ("status", "source")
                else batch.column(k).to_numpy(zero_copy_only=False)) for k in names}


def summarise(results_path: Path, spec: SweepSpec) -> list[dict]:
    """Summary rows from ``results.parquet``, streamed batch by batch (rows of a grid point
    are contiguous), so memory stays bounded by one grid point's runs.

    Per grid point: the row pooling every source (``source = "all"``), then, when the
    sweep has more than one source, one row per source in the sweep's order. Parameters a
    point's variant does not read are None.
    """
    points = spec.grid_points()
    labels = spec.source_labels
    rows: list[dict] = []
    columns = ["grid_index", "source", *SUMMARY_INPUTS]
    pf = pq.ParquetFile(arrow_source(results_path))
    columns = [c for c in columns if c not in LATER_INPUTS or c in pf.schema_arrow.names]  # (not in a table written before them)
    values = columns[2:]
    state: dict = {"g": None}

    def flush():
        if state["g"] is None:
            return
        c = {k: np.concatenate(state[k]) for k in ["source", *values]}
        rows.extend(group_rows({"grid_index": state["g"], **used_params(points[state["g"]])}, c, labels, spec.dtype))

    for batch in pf.iter_batches(columns=columns, batch_size=65536):
        g = batch.column("grid_index").to_numpy()
        arrays = column_arrays(batch, columns[1:])
        cuts = np.flatnonzero(np.diff(g)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(g)]):
            if g[a] != state["g"]:
                flush()
                state.update({"g": int(g[a]), **{k: [] for k in columns[1:]}})
            for k in columns[1:]:
                state[k].append(arrays[k][a:b])
    flush()
    return rows


def expected_rows(spec: SweepSpec, sources: np.ndarray, feasible: np.ndarray | None = None) -> list[dict]:
    """Summary rows as :func:`summarise` will give them, before any run: the grid
    points' parameters, ``source``, ``runs`` and ``feasible_runs`` only (what the heatmaps'
    titles say), from each scenario's source label and feasibility (S,; None: unknown
    yet, and the rows hold no ``feasible_runs``)."""
    labels = spec.source_labels
    sources = np.asarray(sources, dtype=object)
    known = feasible is not None
    feasible = np.asarray(feasible, bool) if known else np.ones(len(sources), bool)
    counts = [(POOLED, len(sources), int(feasible.sum()))]
    if len(labels) > 1:
        counts += [(label, int((sources == label).sum()), int((feasible & (sources == label)).sum())) for label in labels]
    rows = []
    for g, point in enumerate(spec.grid_points()):
        params = used_params(point)
        rows += [{"grid_index": g, **params, "source": label, "runs": n, **({"feasible_runs": f} if known else {})}
                 for label, n, f in counts if n]
    return rows


def pooled(rows: list[dict]) -> list[dict]:
    """The summary rows that pool every source (one per grid point)."""
    return [r for r in rows if r["source"] == POOLED]


def by_source(rows: list[dict]) -> list[dict]:
    """Per scenario source (then ``all``), over every grid point: runs, and the share of
    them reached ("success"), collided, timed out, and whose scenario is feasible."""
    labels = list(dict.fromkeys(r["source"] for r in rows if r["source"] != POOLED)) + [POOLED]
    out = []
    for label in labels:
        mine = [r for r in rows if r["source"] == label]
        n = sum(r["runs"] for r in mine)
        if not n:
            continue
        share = {k: sum(r[f"{k}_rate"] * r["runs"] for r in mine) / n for k in ("success", "collision", "timeout")}
        out.append({"source": label, "runs": n, "success": round(share["success"], 4), "collided": round(share["collision"], 4),
                    "timeout": round(share["timeout"], 4), "feasible": round(sum(r["feasible_runs"] for r in mine) / n, 4)})
    return out


def write_summary(path: Path, rows: list[dict]) -> None:
    columns = ["grid_index", *ALL_PARAMS, "source", *SUMMARY_COLUMNS]
    with atomic_write(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else (f"{v:.10g}" if isinstance(v, float) else v)) for k, v in row.items()})
