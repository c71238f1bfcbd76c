"""apfjax export DIR --ompl FILE.db: an OMPL benchmark database, read back with sqlite3 and with
Planner Arena's own loader (plannerarena.database.load_database)."""

import sqlite3

import numpy as np
import pyarrow.parquet as pq
import pytest

from apfjax.metrics import STATUS_NAMES
from tests.helpers import cli

pytestmark = pytest.mark.slow  # subprocesses and a sweep: left out of the quick loop (-m "not slow")


@pytest.fixture(scope="module")
def exported(small_run, tmp_path_factory):
    """The small two-source, two-variant sweep exported: (run folder, database path, process)."""
    _, folder, _ = small_run
    db = tmp_path_factory.mktemp("ompl") / "small.db"
    done = cli("export", str(folder), "--ompl", str(db))
    assert done.returncode == 0, done.stderr
    return folder, db, done


def _rows(db, sql):
    with sqlite3.connect(db) as conn:
        cur = conn.execute(sql)
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r)) for r in cur.fetchall()]


def test_schema_is_ompl_benchmark_statistics(exported):
    _, db, done = exported
    assert "wrote" in done.stdout and "Planner Arena" in done.stdout
    with sqlite3.connect(db) as conn:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        assert {"experiments", "plannerConfigs", "runs", "progress", "enums"} <= tables
        experiment_cols = [r[1] for r in conn.execute("PRAGMA table_info(experiments)")]
        assert experiment_cols[:12] == ["id", "name", "totaltime", "timelimit", "memorylimit", "runcount", "version",
                                        "hostname", "cpuinfo", "date", "seed", "setup"]
        assert [r[1] for r in conn.execute("PRAGMA table_info(plannerConfigs)")] == ["id", "name", "settings"]
        assert [r[1] for r in conn.execute("PRAGMA table_info(progress)")] == ["runid", "time"]
        run_cols = {r[1]: r[2] for r in conn.execute("PRAGMA table_info(runs)")}
        for name, kind in [("time", "REAL"), ("solved", "BOOLEAN"), ("status", "ENUM"), ("length", "REAL"),
                           ("steps", "INTEGER"), ("clearance", "REAL"), ("stall_events", "INTEGER"), ("smoothness", "REAL"),
                           ("optimality", "REAL"), ("feasible", "BOOLEAN"), ("param_sigma", "REAL"), ("param_w2", "REAL"),
                           ("param_variant", "TEXT")]:
            assert run_cols[name] == kind, name
    assert _rows(db, "SELECT * FROM enums ORDER BY value") == [
        {"name": "status", "value": i, "description": s} for i, s in enumerate(STATUS_NAMES)]


def test_runs_equal_results_parquet(exported):
    folder, db, _ = exported
    table = pq.read_table(folder / "results.parquet").to_pydict()
    runs = _rows(db, "SELECT r.*, e.name AS experiment, p.name AS planner FROM runs r JOIN experiments e ON e.id = r.experimentid "
                     "JOIN plannerConfigs p ON p.id = r.plannerid ORDER BY r.id")
    assert len(runs) == len(table["steps"])
    experiments = _rows(db, "SELECT * FROM experiments ORDER BY id")
    assert [e["name"] for e in experiments] == ["paper", "random"]
    assert [e["runcount"] for e in experiments] == [3, 13]
    assert {e["version"].split()[0] for e in experiments} == {"apfjax"}
    assert experiments[1]["generator"] == "random" and experiments[1]["seed"] == "2" and experiments[1]["scenarios"] == 13
    planners = _rows(db, "SELECT * FROM plannerConfigs ORDER BY id")
    assert len(planners) == 20  # 3 x 3 x 2 adaptive grid points, 2 traditional (lam)
    assert len({p["name"] for p in planners}) == len(planners)  # every grid point named apart
    code = {s: i for i, s in enumerate(STATUS_NAMES)}
    for i, run in enumerate(runs):
        assert run["experiment"] == table["source"][i]
        assert run["plannerid"] == table["grid_index"][i] + 1
        assert run["planner"].split()[0] == table["variant"][i]
        if table["sigma"][i] is not None:  # (None where the variant does not read it)
            assert f"sigma = {table['sigma'][i]:.6g}\n;" in planners[run["plannerid"] - 1]["settings"]
        assert run["status"] == code[table["status"][i]] and run["solved"] == (table["status"][i] == "reached")
        assert run["steps"] == table["steps"][i] and run["stall_events"] == table["stall_events"][i]
        for col, src in [("length", "path_length"), ("clearance", "min_clearance"), ("smoothness", "turning"),
                         ("path_ratio", "path_ratio"), ("optimality", "optimality")]:
            want = table[src][i]
            assert (run[col] is None) if not np.isfinite(want) else run[col] == want, (col, i)
        assert run["feasible"] == int(table["feasible"][i])
        assert run["param_sigma"] == table["sigma"][i] and run["param_variant"] == table["variant"][i]
    # time: each run's share of the kernel time, in proportion to its steps
    import json

    kernel_s = json.loads((folder / "manifest.json").read_text())["timings"]["kernel_s"]
    times = np.array([r["time"] for r in runs])
    assert abs(times.sum() - kernel_s) < 1e-9 and (times > 0).all()
    steps = np.array(table["steps"], float)
    np.testing.assert_allclose(times / times.sum(), steps / steps.sum(), rtol=1e-12)


def test_planner_arena_reads_it(exported):
    """Planner Arena's own loader finds the experiments, planners, run counts and status enum."""
    database = pytest.importorskip("plannerarena.database", reason="plannerarena is not installed (the test extra has it)")
    folder, db, _ = exported
    data = database.load_database(db)
    assert data["problem_names"] == ["paper", "random"]
    assert {"source", "generator", "scenarios", "max steps", "dtype"} <= set(data["parameters"])
    assert data["planner_configs"].height == 20
    enums = data["enums"].filter(data["enums"]["name"] == "status")
    assert enums["description"].to_list() == list(STATUS_NAMES)
    runs = data["runs"]
    table = pq.read_table(folder / "results.parquet")
    assert runs.height == table.num_rows
    for attr in ("time", "solved", "status", "length", "steps", "clearance", "stall events", "smoothness", "optimality",
                 "feasible", "param sigma"):
        assert attr in data["attributes"], attr
    counts = runs.group_by("experiment").len().sort("experiment")
    assert counts["len"].to_list() == [3 * 20, 13 * 20]
    got = runs.sort("id")["steps"].to_numpy()
    np.testing.assert_array_equal(got, table.column("steps").to_numpy())


def test_bad_input_exits_2_and_writes_nothing(exported, tmp_path):
    folder, db, _ = exported
    before = db.read_bytes()
    again = cli("export", str(folder), "--ompl", str(db))  # exists, no --force
    assert again.returncode == 2 and "--force" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert db.read_bytes() == before
    forced = cli("export", str(folder), "--ompl", str(db), "--force")
    assert forced.returncode == 0, forced.stderr
    for args, words in [((str(tmp_path / "nope"), "--ompl", str(tmp_path / "a.db")), "no such folder"),
                        ((str(folder), "--ompl", str(folder / "inside.db")), "inside the run folder"),
                        ((str(folder), "--ompl", str(tmp_path / "no" / "a.db")), "no folder"),
                        ((str(folder), "--ompl", str(tmp_path)), "is a folder")]:
        done = cli("export", *args)
        assert done.returncode == 2 and words in done.stderr, (args, done.stderr)
        assert len(done.stderr.strip().splitlines()) == 1
    assert not (folder / "inside.db").exists() and not (tmp_path / "a.db").exists()
    # an unfinished sweep, and one whose results changed
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    import json
    import shutil

    for name in ("manifest.json", "sweep.toml", "results.parquet"):
        shutil.copy(folder / name, unfinished / name)
    manifest = json.loads((unfinished / "manifest.json").read_text())
    (unfinished / "manifest.json").write_text(json.dumps({**manifest, "complete": False}))
    done = cli("export", str(unfinished), "--ompl", str(tmp_path / "u.db"))
    assert done.returncode == 2 and "unfinished" in done.stderr and not (tmp_path / "u.db").exists()
    (unfinished / "manifest.json").write_text(json.dumps(manifest))
    data = bytearray((unfinished / "results.parquet").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (unfinished / "results.parquet").write_bytes(bytes(data))
    done = cli("export", str(unfinished), "--ompl", str(tmp_path / "u.db"))
    assert done.returncode == 2 and "results.parquet" in done.stderr and not (tmp_path / "u.db").exists()
    assert not list(tmp_path.glob("*.tmp*")) and not list(tmp_path.glob(".*tmp*"))


def test_targets_that_are_not_regular_files_are_refused(exported, tmp_path):
    import os

    folder, _, _ = exported
    fifo = tmp_path / "pipe.db"
    os.mkfifo(fifo)
    link = tmp_path / "link.db"
    link.symlink_to(tmp_path / "elsewhere.db")
    for target in (fifo, link):
        done = cli("export", str(folder), "--ompl", str(target), "--force")
        assert done.returncode == 2 and "not a regular file" in done.stderr, done.stderr
    assert fifo.is_fifo() and link.is_symlink() and not (tmp_path / "elsewhere.db").exists()
    done = cli("export", str(folder), "--ompl", "/proc/apfjax-test.db")  # the system refuses the write: one line, exit 1
    assert done.returncode == 1 and "cannot write" in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_damaged_manifest_values_and_missing_hashes(exported, tmp_path):
    import json
    import shutil

    folder, _, _ = exported
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("manifest.json", "sweep.toml", "results.parquet"):
        shutil.copy(folder / name, copy / name)
    manifest = json.loads((copy / "manifest.json").read_text())
    damaged = [({"runs": "abc"}, "runs"), ({"runs": None}, "runs"), ({"timings": "x"}, "kernel_s"),
               ({"timings": {"kernel_s": -5}}, "kernel_s"), ({"devices": [1, 2]}, "devices"), ({"grid_points": 3}, "grid_points"),
               ({"scenarios": 3}, "scenarios"), ({"outputs": {}}, "SHA-256")]
    for change, words in damaged:
        (copy / "manifest.json").write_text(json.dumps({**manifest, **change}))
        done = cli("export", str(copy), "--ompl", str(tmp_path / "d.db"))
        assert done.returncode == 2 and words in done.stderr and "manifest.json" in done.stderr, (change, done.stderr)
        assert len(done.stderr.strip().splitlines()) == 1 and not (tmp_path / "d.db").exists()


def test_planner_names_tell_close_values_apart(tmp_path):
    """Values alike to six digits, and a traditional point named without the parameters it does not read."""
    path = tmp_path / "close.toml"
    path.write_text('name = "close"\nmax_steps = 40\n[[scenarios]]\ngenerator = "paper"\n[grid]\n'
                    'variant = ["adaptive", "traditional"]\nsigma = [0.5, 0.5000001]\nw2 = [1000000.0, 1000001.0]\n')
    out, db = tmp_path / "out", tmp_path / "close.db"
    assert cli("sweep", str(path), "--out", str(out), "--no-report", "--trajectories", "none").returncode == 0
    done = cli("export", str(out), "--ompl", str(db))
    assert done.returncode == 0, done.stderr
    names = [r["name"] for r in _rows(db, "SELECT name FROM plannerConfigs ORDER BY id")]
    assert names == ["adaptive sigma=0.5 w2=1000000", "adaptive sigma=0.5 w2=1000001", "adaptive sigma=0.5000001 w2=1000000",
                     "adaptive sigma=0.5000001 w2=1000001", "traditional"]


def test_a_killed_exports_temporary_is_cleared_and_nothing_else(exported, tmp_path):
    """What an export killed with SIGKILL leaves (its temporary, under a PID now gone) is
    removed by the next export to the same file; a file of the same name pattern that
    apfjax did not write, and a target named like a temporary, are left alone."""
    import shutil
    import subprocess
    import sys

    folder, db, _ = exported
    def dead_pid():
        return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                                  text=True).stdout)

    pid = dead_pid()
    target = tmp_path / "again.db"
    stale = tmp_path / f".again.tmp-{pid}.db"
    shutil.copyfile(db, stale)
    foreign = tmp_path / f".again.tmp-{dead_pid()}.db"
    foreign.write_bytes(b"SQLite format 3\x00" + bytes(100))  # an SQLite header without apfjax's id
    done = cli("export", str(folder), "--ompl", str(target))
    assert done.returncode == 0, done.stderr
    assert target.is_file() and not stale.exists() and foreign.read_bytes()[:16] == b"SQLite format 3\x00"
    named = tmp_path / ".x.tmp-12.db"
    done = cli("export", str(folder), "--ompl", str(named))
    assert done.returncode == 2 and "named like the temporary" in done.stderr and not named.exists(), done.stderr


def test_a_foreign_file_under_this_processs_temporary_name_is_not_written_over(exported, tmp_path):
    from apfjax import files
    from apfjax.errors import InputError
    from apfjax.ompl import export_ompl

    folder, _, _ = exported
    target = tmp_path / "mine.db"
    foreign = files.temporary(target)
    foreign.write_text("not apfjax's")
    with pytest.raises(InputError, match="apfjax did not write"):
        export_ompl(folder, target)
    assert foreign.read_text() == "not apfjax's" and not target.exists()


def test_stale_temporaries_under_this_pid_or_with_pid_like_names(exported, tmp_path):
    """A killed export's temporary whose PID this process now has is stale (no write of
    ours holds it) and is removed; for a target whose own name holds ``.tmp-N``, the PID is
    read from the end of the temporary's name, so a live export's temporary is kept."""
    import os
    import shutil

    from apfjax import files
    from apfjax.ompl import export_ompl, remove_stale_temporaries

    folder, db, _ = exported
    target = tmp_path / "mine.db"
    shutil.copyfile(db, files.temporary(target))  # what a killed export with this PID left
    export_ompl(folder, target)
    assert target.is_file() and not files.temporary(target).exists()
    import subprocess
    import sys

    gone = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout)
    odd = tmp_path / f"x.tmp-{gone}.db"  # a name holding a dead PID; the temporary's own PID (the parent's) is alive
    live = tmp_path / f".x.tmp-{gone}.tmp-{os.getppid()}.db"
    shutil.copyfile(db, live)
    assert remove_stale_temporaries(odd) == [] and live.exists()


def test_forged_results_are_refused_by_export_and_report(exported, tmp_path):
    """A results table damaged with its checksum made to match: its values are checked
    (statuses, counts, every run once), one line and exit 2, and nothing is written."""
    import pyarrow as pa

    from tests.test_compare import _set, copy_run, rewrite

    folder, _, _ = exported

    def twice(t):  # the first run again in place of the second: as many rows, one run missing
        return pa.concat_tables([t.slice(0, 1), t.slice(0, 1), t.slice(2)])

    changes = {"status": (lambda t: _set(t, "status", 3, "<script>x</script>"), "status"),
               "steps": (lambda t: _set(t, "steps", 0, -5), "steps"),
               "stall_events": (lambda t: _set(t, "stall_events", 1, None), "stall_events"),
               "twice": (twice, "scenario_index")}
    for name, (change, field) in changes.items():
        copy = copy_run(folder, tmp_path / name)
        rewrite(copy, "results.parquet", change)
        db = tmp_path / f"{name}.db"
        done = cli("export", str(copy), "--ompl", str(db))
        assert done.returncode == 2 and field in done.stderr and "results.parquet" in done.stderr, (name, done.stderr)
        assert len(done.stderr.strip().splitlines()) == 1 and not db.exists()
        if name in ("status", "steps", "twice"):
            page = (copy / "report.html").read_bytes()
            done = cli("report", str(copy))
            assert done.returncode == 2 and "results.parquet" in done.stderr, (name, done.stderr)
            assert len(done.stderr.strip().splitlines()) == 1 and (copy / "report.html").read_bytes() == page
