"""A finished sweep as an OMPL benchmark database, for Planner Arena (``apfjax export DIR --ompl FILE.db``).

The schema is the one OMPL's ``scripts/ompl_benchmark_statistics.py`` creates (OMPL 1.5 and
later) and Planner Arena's ``plannerarena/database.py`` reads:

* ``experiments``: ``id, name, totaltime, timelimit, memorylimit, runcount, version,
  hostname, cpuinfo, date, seed, setup`` (the twelve columns Planner Arena skips before the
  experiment's own properties), then the properties: one experiment per scenario source,
  its problem parameters as columns;
* ``plannerConfigs``: ``id, name, settings``: one planner configuration per grid point,
  named by its variant and swept values, every parameter in ``settings``;
* ``runs``: ``id, experimentid, plannerid``, then the run properties: one run per (grid
  point, scenario);
* ``progress``: ``runid, time`` (empty: a run of this planner has no anytime progress);
* ``enums``: ``name, value, description``: the ``status`` enum.

Pure functions build the rows from the verified run folder; :func:`export_ompl` writes them
to a temporary file beside the target and renames it into place.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import sqlite3
from pathlib import Path

import numpy as np

from apfjax.errors import InputError, OutputError
from apfjax.files import arrow_source
from apfjax.manifest import Manifest
from apfjax.metrics import STATUS_NAMES
from apfjax.params import NUMERIC_FIELDS
from apfjax.results_check import check_metric_values, check_results
from apfjax.run_folder import RunFolder, owning_run_folder

# The twelve experiment columns of ompl_benchmark_statistics.py, in its order.
EXPERIMENT_COLUMNS = (
    ("id", "INTEGER PRIMARY KEY AUTOINCREMENT"), ("name", "VARCHAR(512)"), ("totaltime", "REAL"), ("timelimit", "REAL"),
    ("memorylimit", "REAL"), ("runcount", "INTEGER"), ("version", "VARCHAR(128)"), ("hostname", "VARCHAR(1024)"),
    ("cpuinfo", "TEXT"), ("date", "DATETIME"), ("seed", "VARCHAR(24)"), ("setup", "TEXT"),
)
# Run properties: (column, SQL type, results.parquet column or None when derived).
RUN_COLUMNS = (
    ("time", "REAL"), ("solved", "BOOLEAN"), ("status", "ENUM"), ("length", "REAL"), ("steps", "INTEGER"),
    ("clearance", "REAL"), ("stall_events", "INTEGER"), ("smoothness", "REAL"), ("path_ratio", "REAL"),
    ("final_distance", "REAL"), ("max_cut", "REAL"), ("cut_steps", "INTEGER"), ("optimality", "REAL"), ("feasible", "BOOLEAN"),
    ("scenario_index", "INTEGER"),
)
# Where each status sits among OMPL's planner statuses (ompl::base::PlannerStatus), for the README.
OMPL_STATUS = {"reached": "Exact solution", "collided": "(none: an OMPL planner never returns a colliding path)",
               "timeout": "Timeout"}
SCHEMA = """
CREATE TABLE experiments ({experiments});
CREATE TABLE plannerConfigs (id INTEGER PRIMARY KEY AUTOINCREMENT, name VARCHAR(512) NOT NULL, settings TEXT);
CREATE TABLE enums (name VARCHAR(512), value INTEGER, description TEXT, PRIMARY KEY (name, value));
CREATE TABLE runs (id INTEGER PRIMARY KEY AUTOINCREMENT, experimentid INTEGER, plannerid INTEGER, {runs},
    FOREIGN KEY (experimentid) REFERENCES experiments(id) ON DELETE CASCADE,
    FOREIGN KEY (plannerid) REFERENCES plannerConfigs(id) ON DELETE CASCADE);
CREATE TABLE progress (runid INTEGER, time REAL, PRIMARY KEY (runid, time),
    FOREIGN KEY (runid) REFERENCES runs(id) ON DELETE CASCADE);
"""


def column_name(name: str) -> str:
    """A name as an SQL column: letters, digits and underscores (as the OMPL script makes them)."""
    out = re.sub(r"[^0-9A-Za-z_]", "_", name.strip())
    return out if out and not out[0].isdigit() else f"p_{out}"


def _sql_value(value):
    """A property value for SQLite: numbers and text as they are, lists as JSON text."""
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, (int, float, str)) or value is None:
        return value
    return json.dumps(value)


def _sql_type(values) -> str:
    if all(isinstance(v, bool) or v is None for v in values):
        return "BOOLEAN"
    if all(isinstance(v, int) and not isinstance(v, bool) or v is None for v in values):
        return "INTEGER"
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) or v is None for v in values):
        return "REAL"
    return "TEXT"


def planner_name(point: dict, swept: list[str]) -> str:
    """A grid point's planner name: its variant and the swept values it reads
    (``adaptive sigma=0.5 w2=100``); values as Python writes them (the shortest text that
    reads back as the same number), so that two grid points never share a name."""
    from apfjax.params import reads

    parts = [point["variant"]] + [f"{k}={_short(point[k])}" for k in swept if k != "variant" and reads(point["variant"], k)]
    return " ".join(parts)


def _short(value) -> str:
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() and abs(value) < 1e15 else repr(value)
    return str(value)


def planner_settings(point: dict) -> str:
    """Every parameter of a grid point, one ``name = value`` per line, each line ended by ``;``
    as OMPL writes a planner's settings."""
    return "".join(f"{k} = {_short(v)}\n;" for k, v in point.items())


def experiment_rows(spec, manifest, counts: dict, times: dict) -> tuple[list[tuple[str, str]], list[dict]]:
    """(property columns [(name, SQL type)], one row per source): the experiments table.

    counts: {label: scenarios}, times: {label: kernel seconds of its runs}."""
    from apfjax import __version__

    rows, props = [], []
    for src in spec.sources:
        args = dict(src.args) if src.generator else {}
        seed = args.pop("seed", None)
        problem = {"source": src.label, "generator": src.generator or "file",
                   "scenario_file": Path(src.file).name if src.file else None, "scenarios": counts[src.label],
                   "max_steps": spec.max_steps, "dtype": spec.dtype}
        problem.update({f"arg_{column_name(k)}": _sql_value(v) for k, v in args.items()})
        props.append(problem)
        rows.append({
            "name": src.label, "totaltime": times[src.label], "timelimit": None, "memorylimit": None,
            "runcount": counts[src.label], "version": f"apfjax {__version__}", "hostname": "",
            "cpuinfo": ", ".join(manifest.devices), "date": manifest.started,
            "seed": None if seed is None else str(seed), "setup": _setup_text(spec, src),
        })
    names = list(dict.fromkeys(k for p in props for k in p))
    columns = [(n, _sql_type([p.get(n) for p in props])) for n in names]
    for row, p in zip(rows, props):
        row.update({n: p.get(n) for n in names})
    return columns, rows


def _setup_text(spec, src) -> str:
    what = f"scenario file {Path(src.file).name}" if src.file else f"generator {src.generator} {json.dumps(src.args)}"
    return f"apfjax sweep {spec.name!r}, source {src.label!r}: {what}; max_steps {spec.max_steps}"


def build(run_folder: RunFolder, manifest: Manifest):
    """Every row of the database from a finished, verified run folder:
    (experiment columns, experiments, planner configs, run columns, runs)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from apfjax.sweep.spec import load_sweep

    manifest_path = run_folder.manifest_path
    for name in ("sweep.toml", "results.parquet"):
        if name not in manifest.outputs:
            raise InputError(f"is damaged (outputs: no SHA-256 recorded for {name}, so it cannot be verified)", source=str(manifest_path))
    kernel_s = manifest.timings.get("kernel_s")
    if kernel_s is None:
        raise InputError("is damaged (timings.kernel_s: must be a finite number of seconds, got None)", source=str(manifest_path))
    sweep_file = run_folder.verified(manifest, "sweep.toml")
    results = run_folder.verified(manifest, "results.parquet")
    spec = load_sweep(sweep_file, files_must_exist=False)
    check_results(results, spec, manifest)
    try:
        table = pq.read_table(arrow_source(results))
        cols = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
        needed = ("source", "grid_index", "scenario_index", "status", "steps", "path_length", "min_clearance", "stall_events",
                  "turning", "path_ratio", "final_distance")
        missing = [n for n in needed if n not in cols]
        if missing:
            raise InputError(f"has no column {missing[0]!r}", source=str(results))
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"cannot be read as the sweep's results table ({str(exc).splitlines()[0][:160]})", source=str(results)) from None
    if len(cols["steps"]) != manifest.runs:
        raise InputError(f"holds {len(cols['steps'])} runs, not the {manifest.runs} manifest.json says", source=str(results))
    points = spec.grid_points()
    swept = [a.name for a in spec.grid]
    planners = [{"name": planner_name(p, swept), "settings": planner_settings(p)} for p in points]
    seen: dict = {}
    for i, planner in enumerate(planners):  # (names are unique by construction; a clash is told apart, never merged)
        if planner["name"] in seen:
            planner["name"] += f" #{i}"
        seen[planner["name"]] = i
    if spec.grid_size != manifest.grid_points:
        raise InputError(f"is damaged (grid_points: {manifest.grid_points!r}, but sweep.toml has {spec.grid_size})",
                         source=str(manifest_path))
    bad = next((v for v in np.unique(cols["status"].astype(str)) if v not in STATUS_NAMES), None)
    unknown = next((v for v in np.unique(cols["source"].astype(str)) if v not in spec.source_labels), None)
    grid = cols["grid_index"]
    if bad is not None or unknown is not None or len(grid) and (grid.min() < 0 or grid.max() >= len(points)):
        what = (f"status {bad!r}" if bad is not None else f"source {unknown!r}" if unknown is not None
                else f"grid_index outside 0..{len(points) - 1}")
        raise InputError(f"holds a value the sweep does not have ({what})", source=str(results))
    steps = cols["steps"].astype(np.float64)
    kernel_s = float(kernel_s)
    share = kernel_s * steps / steps.sum() if steps.sum() > 0 else np.zeros_like(steps)  # each run's share of kernel time
    labels = spec.source_labels
    source = cols["source"].astype(str)
    counts = {lab: int(len(np.unique(cols["scenario_index"][source == lab]))) for lab in labels}
    times = {lab: float(share[source == lab].sum()) for lab in labels}
    if sum(counts.values()) != manifest.scenarios:
        raise InputError(f"is damaged (scenarios: {manifest.scenarios!r}, but results.parquet holds {sum(counts.values())})",
                         source=str(manifest_path))
    _check_runs(cols, table, len(points), manifest.scenarios, results)
    exp_columns, experiments = experiment_rows(spec, manifest, counts, times)
    status_code = {name: i for i, name in enumerate(STATUS_NAMES)}
    status = np.array([status_code[s] for s in cols["status"].astype(str)])
    run_columns = list(RUN_COLUMNS)
    if "optimality" not in cols:
        run_columns = [c for c in run_columns if c[0] not in ("optimality", "feasible")]
    if "max_cut" not in cols or "cut_steps" not in cols:  # a folder written before these metrics
        run_columns = [c for c in run_columns if c[0] not in ("max_cut", "cut_steps")]
    param_columns = [(column_name(f"param_{n}"), "REAL" if n in NUMERIC_FIELDS else ("INTEGER" if n == "K" else "TEXT"))
                     for n in swept]
    values = {
        "time": share, "solved": status == status_code["reached"], "status": status, "length": cols["path_length"],
        "steps": cols["steps"], "clearance": cols["min_clearance"], "stall_events": cols["stall_events"],
        "smoothness": cols["turning"], "path_ratio": cols["path_ratio"], "final_distance": cols["final_distance"],
        "scenario_index": cols["scenario_index"],
    }
    if "optimality" in cols:
        values["optimality"], values["feasible"] = cols["optimality"], cols["feasible"]
    if "max_cut" in cols and "cut_steps" in cols:
        values["max_cut"], values["cut_steps"] = cols["max_cut"], cols["cut_steps"]
    for (col, _), n in zip(param_columns, swept):
        values[col] = cols[n]
    experiment_id = {lab: i + 1 for i, lab in enumerate(labels)}
    names = [c for c, _ in run_columns + param_columns]
    data = [_column(values[n]) for n in names]
    runs = [(experiment_id[s], int(g) + 1, *row) for s, g, *row in zip(source, cols["grid_index"], *data)]
    return exp_columns, experiments, planners, run_columns + param_columns, runs


def _column(a) -> list:
    """A column as SQLite values: NaN and infinities as NULL (as the OMPL script stores them)."""
    a = np.asarray(a)
    if a.dtype.kind == "f":
        return [None if not math.isfinite(v) else float(v) for v in a.tolist()]
    if a.dtype.kind == "b":
        return [int(v) for v in a.tolist()]
    return a.tolist()


APPLICATION_ID = 0x61706A78  # "apjx": SQLite's application_id of the databases apfjax writes


def write_database(path: Path, exp_columns, experiments, planners, run_columns, runs) -> None:
    """The tables, written to a new SQLite file at ``path`` (which must not exist), marked
    with :data:`APPLICATION_ID`."""
    experiments_sql = ", ".join(f"{n} {t}" for n, t in EXPERIMENT_COLUMNS + tuple(exp_columns))
    runs_sql = ", ".join(f"{n} {t}" for n, t in run_columns)
    conn = sqlite3.connect(path)
    try:
        conn.execute("PRAGMA journal_mode = OFF")  # a new file renamed into place when complete: no journal file to leave behind
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        conn.executescript(SCHEMA.format(experiments=experiments_sql, runs=runs_sql))
        names = [n for n, _ in EXPERIMENT_COLUMNS[1:]] + [n for n, _ in exp_columns]
        conn.executemany(f"INSERT INTO experiments ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})",
                         [tuple(_sql_value(e[n]) for n in names) for e in experiments])
        conn.executemany("INSERT INTO plannerConfigs (name, settings) VALUES (?, ?)", [(p["name"], p["settings"]) for p in planners])
        conn.executemany("INSERT INTO enums VALUES (?, ?, ?)", [("status", i, name) for i, name in enumerate(STATUS_NAMES)])
        cols = ["experimentid", "plannerid"] + [n for n, _ in run_columns]
        conn.executemany(f"INSERT INTO runs ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})", runs)
        conn.commit()
    finally:
        conn.close()


def _check_runs(cols: dict, table, G: int, S: int, results: Path) -> None:
    """InputError naming the column when the results do not hold every (grid point,
    scenario) run once, or hold a count that is negative or missing, or a scenario index
    outside the sweep's."""
    check_metric_values(table, results, None)
    s = np.asarray(cols["scenario_index"], dtype=np.int64)
    if len(s) and (s.min() < 0 or s.max() >= S):
        raise InputError(f"holds a value the sweep does not have (scenario_index outside 0..{S - 1})", source=str(results))
    runs = np.asarray(cols["grid_index"], dtype=np.int64) * S + s
    if len(np.unique(runs)) != G * S:
        raise InputError("does not hold every run of the sweep once (a (grid_index, scenario_index) pair is missing or twice)",
                         source=str(results), field="scenario_index")


def export_ompl(folder, db, *, force: bool = False) -> dict:
    """Write finished run folder ``folder`` as an OMPL benchmark database at ``db``.

    InputError (exit 2, nothing written) for a folder that is not a finished apfjax sweep, a
    changed file, an existing ``db`` without ``force``, a ``db`` inside the run folder or in
    a missing folder. Returns {"experiments", "planners", "runs", "bytes"}."""
    from apfjax import files

    folder, db = Path(folder), Path(db)
    if db.exists() and db.is_dir():
        raise InputError("is a folder; name the database file to write", source=str(db), field="--ompl")
    if db.exists() and not force:
        raise InputError("exists; pass --force to replace it", source=str(db), field="--ompl")
    if db.is_symlink() or (db.exists() and not db.is_file()):
        raise InputError("is not a regular file (a link, a device, a pipe); name a database file to write", source=str(db),
                         field="--ompl")
    if not db.parent.is_dir():
        raise InputError(f"cannot be written: no folder {db.parent}", source=str(db), field="--ompl")
    if files.temporary_target(db.name) is not None:
        raise InputError("is named like the temporary file apfjax writes a file under first; choose another name",
                         source=str(db), field="--ompl")
    run_folder = RunFolder(folder)
    manifest = run_folder.finished()
    if folder.resolve() in db.resolve().parents:
        raise InputError("is inside the run folder, which holds only the files apfjax lists in its manifest; write it "
                         "elsewhere", source=str(db), field="--ompl")
    owner = owning_run_folder(db.parent)
    if owner is not None:  # another sweep's folder: apfjax writes there only what its manifest lists, under its lock
        raise InputError(f"is inside the apfjax run folder {owner[0].path}, which holds only the files apfjax lists in its "
                         "manifest; write it outside every run folder", source=str(db), field="--ompl")
    tables = build(run_folder, manifest)
    remove_stale_temporaries(db)
    if os.path.lexists(files.temporary(db)):  # not apfjax's (or it would have been removed): never written over
        raise InputError(f"cannot be written: {files.temporary(db).name} beside it, the name of this process's temporary, "
                         "is taken by a file apfjax did not write", source=str(db), field="--ompl")
    with files.atomic_write(db) as tmp:
        try:
            write_database(tmp, *tables)
        except sqlite3.Error as exc:
            raise OutputError(db, str(exc)) from None
    return {"experiments": len(tables[1]), "planners": len(tables[2]), "runs": len(tables[4]), "bytes": db.stat().st_size}


def remove_stale_temporaries(db: Path) -> list[Path]:
    """Remove the temporaries an earlier export to ``db`` left when it was killed: files
    beside ``db`` named as its temporaries (``.NAME.tmp-PID.db``) whose process is gone
    (or is this one, reusing a dead export's PID, without a write of its own in progress)
    and whose SQLite header carries :data:`APPLICATION_ID`; any other file is left alone.
    A process in another PID namespace sharing the folder is not seen. Returns what was
    removed."""
    from apfjax import files

    removed = []
    name = Path(db.name)
    pattern = re.compile(rf"\.{re.escape(name.stem)}\.tmp-(\d+){re.escape(name.suffix)}")
    for entry in os.scandir(db.parent):
        m = pattern.fullmatch(entry.name)
        if m is None or not entry.is_file(follow_symlinks=False):
            continue
        pid = int(m.group(1))
        live = Path(entry.path) in files.live_temporaries() if pid == os.getpid() else _alive(pid)
        if live or not _written_here(Path(entry.path)):  # our own PID reused: stale unless a write of ours holds it
            continue
        with contextlib.suppress(OSError):
            os.unlink(entry.path)
            removed.append(Path(entry.path))
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def _written_here(path: Path) -> bool:
    """True when ``path`` starts as an SQLite file with apfjax's application id."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(72)
    except OSError:
        return False
    return len(head) == 72 and head[:16] == b"SQLite format 3\x00" and int.from_bytes(head[68:72], "big") == APPLICATION_ID
