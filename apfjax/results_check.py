"""One value check of the run tables apfjax reads back: ``results.parquet`` against the
folder's own facts, and a resumed chunk's rows against the sweep.

A table whose checksum matches can still hold values no run can produce (a forgery made
consistent with its manifest, or a table written by a faulty program). Every reader
(``report``, ``compare``, ``sensitivity``, ``export``) calls :func:`check_results` before
it computes or writes anything, and ``--resume`` calls :func:`check_metric_values` on
every chunk it keeps, so the same rules hold everywhere:

* ``status`` is an outcome (``reached``, ``collided``, ``timeout``);
* counts are integers >= 0, ``steps`` at most the sweep's step budget, and
  ``stall_events`` and ``cut_steps`` at most ``steps``;
* lengths, ratios, ``turning``, ``max_cut`` and ``time`` are finite and >= 0;
  ``min_clearance`` is a number (``+inf`` without obstacles);
* ``grid_index`` and ``scenario_index`` lie in the sweep's grid and scenarios, and each
  (grid point, scenario) pair appears exactly once;
* every parameter column holds, at each row, the value ``sweep.toml`` gives that grid
  point (null where the point's variant does not read the parameter);
* ``reference_path_length`` is null or a finite length > 0, ``barn_score`` null or in
  [0, 0.5] (a score is at most ``T_opt / (2 T_opt)``);
* each scenario has one name, one scene digest and one source, a source of the sweep.
"""

from __future__ import annotations

import math

import numpy as np

from apfjax.errors import InputError, short
from apfjax.files import arrow_source
from apfjax.metrics import DERIVED_METRICS, METRIC_KINDS, STATUS_NAMES

NONNEGATIVE = ("path_length", "path_ratio", "final_distance", "turning", "max_cut", "time")  # finite and >= 0
NOT_NAN = ("min_clearance",)  # a number; +inf without obstacles, negative after a collision
BOUNDED_BY_STEPS = ("stall_events", "cut_steps")
KINDS = {**METRIC_KINDS, **dict.fromkeys(DERIVED_METRICS, "real")}  # the kernel's metrics, then those derived on the host
BATCH = 65536

__all__ = ["check_metric_values", "check_results"]


def _fail(source, field: str, why: str) -> InputError:
    return InputError(f"{why}; the table is not one apfjax wrote for this sweep: run the sweep again", source=str(source),
                      field=field)


def check_metric_values(batch, source, max_steps: int | None) -> np.ndarray:
    """(n,) int8 status codes (into ``STATUS_NAMES``) of a table or batch of run rows,
    after checking the values of every metric column it holds (the rules above).
    InputError naming ``source`` and the column otherwise."""
    import pyarrow as pa
    import pyarrow.compute as pc

    names = batch.schema.names
    if "status" not in names:
        raise _fail(source, "status", "is missing")
    status = batch.column("status")
    code = pc.index_in(status, value_set=pa.array(list(STATUS_NAMES), pa.string()))
    if code.null_count:
        bad = status.filter(pc.is_null(code)).to_pylist()[0]
        raise _fail(source, "status", f"a status is {short(bad)}, not one of {', '.join(STATUS_NAMES)}")
    steps = None
    for name, kind in KINDS.items():
        if name not in names or kind == "code":
            continue
        column = batch.column(name)
        if column.null_count:
            raise _fail(source, name, "a value is missing")
        if kind == "count":
            if not pa.types.is_integer(column.type):
                raise _fail(source, name, f"must be integers, not {column.type}")
            v = np.asarray(column.to_numpy(zero_copy_only=False), np.int64)
            if v.size and v.min() < 0:
                raise _fail(source, name, f"a count is {int(v.min())}, below 0")
            if name == "steps":
                steps = v
                if max_steps is not None and v.size and v.max() > max_steps:
                    raise _fail(source, name, f"a run took {int(v.max()):,} steps, more than the sweep's budget of {max_steps:,}")
            elif steps is not None and name in BOUNDED_BY_STEPS and (v > steps).any():
                raise _fail(source, name, "exceeds the run's steps")
        else:
            if not pa.types.is_floating(column.type):
                raise _fail(source, name, f"must be numbers, not {column.type}")
            v = np.asarray(column.to_numpy(zero_copy_only=False), np.float64)
            if name in NOT_NAN:
                if np.isnan(v).any():
                    raise _fail(source, name, "a value is NaN")
            elif not np.isfinite(v).all():
                raise _fail(source, name, "a value is NaN or infinite")
            elif name in NONNEGATIVE and v.size and v.min() < 0:
                raise _fail(source, name, f"a value is {float(v.min()):g}, below 0")
    for name, lo, hi in (("reference_path_length", 0.0, math.inf), ("barn_score", 0.0, 0.5)):
        if name in names:  # null for a scene without a benchmark reference path
            v = np.asarray(batch.column(name).to_numpy(zero_copy_only=False), np.float64)
            v = v[~np.isnan(v)]
            if v.size and not (np.isfinite(v).all() and v.min() >= lo and v.max() <= hi and (name != "reference_path_length"
                                                                                                 or v.min() > 0)):
                raise _fail(source, name, f"a value lies outside [{lo:g}, {hi:g}]" if name == "barn_score"
                            else "a value is not a finite length > 0")
    return np.asarray(code, dtype=np.int8)


def check_results(results, spec, manifest) -> None:
    """Check ``results.parquet`` (a :class:`~apfjax.files.VerifiedFile` or a path) of a
    finished sweep against the folder's facts: ``spec`` (its parsed ``sweep.toml``) and
    ``manifest``. Reads the table batch by batch (memory: one bit per run besides a batch).
    InputError naming the file and the column for the first value that breaks a rule."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from apfjax.sweep.outputs import grid_table

    G, S = spec.grid_size, manifest.scenarios
    if manifest.grid_points is not None and manifest.grid_points != G:
        raise _fail(manifest_path(results), "grid_points", f"is {manifest.grid_points:,}, but sweep.toml has {G:,} grid points")
    try:
        pf = pq.ParquetFile(arrow_source(results))
    except (OSError, pa.ArrowException) as exc:
        raise InputError(f"cannot be read as Parquet ({short(str(exc))})", source=str(results)) from None
    present = pf.schema_arrow.names
    for name in ("grid_index", "scenario_index", "scenario", "status", "variant"):
        if name not in present:
            raise _fail(results, name, "is missing from the results table")
    grid = grid_table(spec)
    params = [c for c in grid.column_names if c != "grid_index" and c in present]
    labels = set(spec.source_labels)
    seen = np.zeros(G * S, dtype=bool)
    names = np.full(S, None, dtype=object)
    sources = np.full(S, None, dtype=object)
    digests = np.full(S, None, dtype=object)
    rows = 0
    try:
        for batch in pf.iter_batches(batch_size=BATCH):
            rows += batch.num_rows
            g = _indices(batch, "grid_index", G, results)
            s = _indices(batch, "scenario_index", S, results)
            check_metric_values(batch, results, spec.max_steps or manifest.max_steps)
            pair = g * S + s
            if seen[pair].any() or len(np.unique(pair)) != len(pair):
                at = int(np.flatnonzero(seen[pair])[0]) if seen[pair].any() else 0
                raise _fail(results, "scenario_index", f"holds the run of scenario #{int(s[at])} at grid point {int(g[at])} twice"
                            if seen[pair].any() else "holds a (grid_index, scenario_index) pair twice")
            seen[pair] = True
            take = pa.array(g)
            for c in params:
                want = grid.column(c).take(take).combine_chunks()
                got = batch.column(c)
                if got.type != want.type:
                    try:
                        got = got.cast(want.type)
                    except (pa.ArrowException, ValueError):
                        raise _fail(results, c, f"holds {got.type}, not {want.type}") from None
                if not got.equals(want):
                    i = next(i for i, (x, y) in enumerate(zip(got.to_pylist(), want.to_pylist())) if x != y)
                    raise _fail(results, c, f"grid point {int(g[i])} has {c} = {short(got[i].as_py())}, but sweep.toml gives "
                                            f"{short(want[i].as_py())}")
            _one_each(batch, "scenario", s, names, results)
            if "source" in batch.schema.names:
                _one_each(batch, "source", s, sources, results)
            if "scene_sha256" in batch.schema.names:
                _one_each(batch, "scene_sha256", s, digests, results)
    except InputError:
        raise
    except (OSError, pa.ArrowException, TypeError, ValueError) as exc:
        raise InputError(f"cannot be read ({short(str(exc))})", source=str(results)) from None
    if rows != G * S:
        raise _fail(results, "scenario_index", f"holds {rows:,} runs, not the sweep's {G:,} grid points x {S:,} scenarios")
    strange = [x for x in sources if x is not None and x not in labels]
    if strange:
        raise _fail(results, "source", f"{short(strange[0])} is not a scenario source of this sweep")


def manifest_path(results) -> str:
    from pathlib import Path

    return str(Path(str(results)).parent / "manifest.json")


def _indices(batch, name: str, size: int, source) -> np.ndarray:
    import pyarrow as pa

    column = batch.column(name)
    if column.null_count or not pa.types.is_integer(column.type):
        raise _fail(source, name, "must be integers, none missing")
    v = np.asarray(column.to_numpy(zero_copy_only=False), np.int64)
    if v.size and (v.min() < 0 or v.max() >= size):
        bad = int(v.min()) if v.min() < 0 else int(v.max())
        raise _fail(source, name, f"{bad:,} is outside the sweep's 0..{size - 1:,}")
    return v


def _one_each(batch, name: str, s: np.ndarray, store: np.ndarray, source) -> None:
    """Each scenario index keeps one value of column ``name`` across the table."""
    column = batch.column(name)
    if column.null_count:
        raise _fail(source, name, "a value is missing")
    values = np.asarray(column.to_pylist(), dtype=object)
    uniq, first = np.unique(s, return_index=True)
    new = store[uniq] == None  # noqa: E711 (an object array compared element-wise)
    store[uniq[new]] = values[first[new]]
    if not (values == store[s]).all():
        i = int(np.flatnonzero(values != store[s])[0])
        raise _fail(source, name, f"scenario #{int(s[i])} has both {short(store[s[i]])} and {short(values[i])} as its {name}")
