"""Readers of a finished run folder use the bytes they verified, check every value of the
results table against the folder's own facts, write into the folder only while it still
holds the sweep they read, pair only the same scenes, and write nowhere they do not own."""

import hashlib
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from apfjax import cli as apfjax_cli
from apfjax.errors import InputError
from apfjax.run_folder import RunFolder
from apfjax.sweep.runner import run_sweep
from apfjax.sweep.spec import load_sweep
from tests.helpers import tables_equal


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _manifest(out) -> dict:
    return json.loads((out / "manifest.json").read_text())


def _save_manifest(out, m: dict) -> None:
    (out / "manifest.json").write_text(json.dumps(m, indent=1))


def _forge(out, change) -> None:
    """results.parquet replaced by ``change(table)``, its checksum recorded in the manifest:
    a forgery that every checksum agrees with."""
    table = change(pq.read_table(out / "results.parquet"))
    pq.write_table(table, out / "results.parquet")
    m = _manifest(out)
    m["outputs"]["results.parquet"] = hashlib.sha256((out / "results.parquet").read_bytes()).hexdigest()
    _save_manifest(out, m)


def _set(table, name, values):
    i = table.column_names.index(name)
    return table.set_column(i, table.field(i), pa.array(values, table.field(i).type))


def _main(capsys, *argv) -> tuple[int, str]:
    code = apfjax_cli.main(list(argv))
    return code, capsys.readouterr().err


# ----------------------------------------------------------------------------- verified bytes


def _swap_after_verifying(monkeypatch):
    """RunFolder.verified as before, but results.parquet is replaced on disk right after it
    was checked (all runs 'collided'): a reader that opens the path again reads the forgery."""
    original = RunFolder.verified

    def verified(self, manifest, name):
        checked = original(self, manifest, name)
        if name == "results.parquet":
            path = self.path / name
            table = pq.read_table(path)
            pq.write_table(_set(table, "status", ["collided"] * table.num_rows), path)
        return checked

    monkeypatch.setattr(RunFolder, "verified", verified)


def test_compare_parses_the_bytes_it_verified(tiny, tmp_path, monkeypatch):
    from apfjax.compare.reading import load_run

    path, ref, table = tiny
    out = _copy(ref, tmp_path / "t")
    want = load_run(out).status.copy()
    _swap_after_verifying(monkeypatch)
    assert np.array_equal(load_run(out).status, want)


def test_report_and_export_parse_the_bytes_they_verified(tiny, tmp_path, monkeypatch):
    from apfjax import ompl
    from apfjax.report.build import gather

    path, ref, table = tiny
    out = _copy(ref, tmp_path / "t")
    want = gather(out)
    rows = ompl.build(RunFolder(out), RunFolder(out).finished())[4]
    _swap_after_verifying(monkeypatch)
    got = gather(out)
    for key in ("table", "heatmaps", "distributions", "overview"):
        assert got[key] == want[key], key
    shutil.copy(ref / "results.parquet", out / "results.parquet")
    assert ompl.build(RunFolder(out), RunFolder(out).finished())[4] == rows


# ----------------------------------------------------------------------------- missing checksums


@pytest.mark.parametrize("name", ["results.parquet", "sweep.toml"])
def test_a_file_without_a_recorded_checksum_is_damage_not_trusted(tiny, tmp_path, capsys, name):
    path, ref, table = tiny
    out = _copy(ref, tmp_path / "t")
    m = _manifest(out)
    del m["outputs"][name]
    _save_manifest(out, m)
    before = (out / "report.html").read_bytes()
    for argv in (["report", str(out)], ["compare", str(out), "--axis", "sigma"]):
        code, err = _main(capsys, *argv)
        assert code == 2 and err.count("\n") == 1, (argv, err)
        assert "manifest.json" in err and f"no SHA-256 recorded for {name}" in err, err
    assert (out / "report.html").read_bytes() == before and not (out / "compare").exists()


# ----------------------------------------------------------------------------- the value check

FORGERIES = {
    "negative path length": (lambda t: _set(t, "path_length", [-5.0] + t.column("path_length").to_pylist()[1:]),
                             "path_length", "below 0"),
    "steps beyond the budget": (lambda t: _set(t, "steps", [10**6] + t.column("steps").to_pylist()[1:]), "steps", "budget"),
    "negative count": (lambda t: _set(t, "stall_events", [-5] + t.column("stall_events").to_pylist()[1:]), "stall_events",
                       "below 0"),
    "all-NaN metric": (lambda t: _set(t, "final_distance", [float("nan")] * t.num_rows), "final_distance", "NaN"),
    "a value sweep.toml never sweeps": (lambda t: _set(t, "sigma", [0.7] + t.column("sigma").to_pylist()[1:]), "sigma",
                                        "sweep.toml gives"),
    "grid index beyond the grid": (lambda t: _set(t, "grid_index", t.column("grid_index").to_pylist()[:-1] + [99]),
                                   "grid_index", "outside"),
    "a pair twice": (lambda t: _set(t, "scenario_index", [1] + t.column("scenario_index").to_pylist()[1:]), "scenario_index",
                     "twice"),
    "unknown status": (lambda t: _set(t, "status", ["escaped"] + t.column("status").to_pylist()[1:]), "status", "escaped"),
    "a scene named twice": (lambda t: _set(t, "scenario", ["other"] + t.column("scenario").to_pylist()[1:]), "scenario",
                            "both"),
}


@pytest.mark.parametrize("forgery", list(FORGERIES))
def test_checksum_consistent_forgeries_are_refused_by_every_reader(tiny, tmp_path, capsys, forgery):
    change, column, words = FORGERIES[forgery]
    path, ref, table = tiny
    out = _copy(ref, tmp_path / "t")
    _forge(out, change)
    before = (out / "report.html").read_bytes()
    db = tmp_path / "x.db"
    for argv in (["report", str(out)], ["compare", str(out), "--axis", "sigma"], ["export", str(out), "--ompl", str(db)]):
        code, err = _main(capsys, *argv)
        assert code == 2 and err.count("\n") == 1, (argv, err)
        assert f"results.parquet: {column}:" in err and words in err, (argv, err)
    assert (out / "report.html").read_bytes() == before and not (out / "compare").exists() and not db.exists()


# ----------------------------------------------------------------------------- writes under the lock, of the sweep read


@pytest.mark.slow  # a sweep run in between
def test_compare_refuses_to_write_into_a_folder_swept_again_meanwhile(tiny, tmp_path):
    from apfjax.compare.statistics import compare
    from apfjax.compare.writing import write

    path, ref, table = tiny
    out = _copy(ref, tmp_path / "t")
    comp = compare([out], axis="sigma")
    run_sweep(load_sweep(path), out, force=True, chunk_runs=8, progress=False, report=False)
    listed = _manifest(out)["files"]
    with pytest.raises(InputError, match="changed while apfjax compare ran"):
        write(comp)
    assert not (out / "compare").exists() and _manifest(out)["files"] == listed


@pytest.mark.slow  # a design sweep, then another in between
def test_sensitivity_refuses_to_write_into_a_folder_swept_again_meanwhile(design_run, tmp_path):
    from apfjax.sensitivity.command import compute, write

    path, ref = design_run
    out = _copy(ref, tmp_path / "d")
    result = compute(out)
    run_sweep(load_sweep(path), out, force=True, chunk_runs=24, progress=False, report=False)
    with pytest.raises(InputError, match="changed while apfjax sensitivity ran"):
        write(result)
    assert not (out / "sensitivity.csv").exists() and "sensitivity.csv" not in _manifest(out)["files"]


@pytest.mark.slow  # a design sweep first
@pytest.mark.parametrize("forgery", ["negative count", "unknown status", "steps beyond the budget"])
def test_sensitivity_checks_every_value_before_it_writes(design_run, tmp_path, capsys, forgery):
    change, column, words = FORGERIES[forgery]
    path, ref = design_run
    out = _copy(ref, tmp_path / "d")
    _forge(out, change)
    code, err = _main(capsys, "sensitivity", str(out), "--metric", "steps")
    assert code == 2 and err.count("\n") == 1 and f"results.parquet: {column}:" in err and words in err, err
    assert not (out / "sensitivity.csv").exists() and not (out / "sensitivity.png").exists()


# ----------------------------------------------------------------------------- scenes compared as scenes

MIRRORED = """
name = "{name}"
max_steps = 120
[[scenarios]]
file = "{file}"
[grid]
sigma = [0.5, 1.0]
"""


@pytest.mark.slow  # two sweeps
def test_compare_of_two_sweeps_pairs_only_the_same_scenes(tmp_path, capsys):
    # Mirror images about the line from start to goal: the same names, the same shortest
    # path length, other obstacles.
    folders = []
    for name, y in (("a", 1.0), ("b", -1.0)):
        scenes = {"scenarios": [{"name": "s", "start": [0, 0], "goal": [10, 0], "robot_radius": 0.5,
                                 "obstacles": [[5, y, 1.0]]}]}
        (tmp_path / f"{name}.json").write_text(json.dumps(scenes))
        (tmp_path / f"{name}.toml").write_text(MIRRORED.format(name=name, file=f"{name}.json"))
        run_sweep(load_sweep(tmp_path / f"{name}.toml"), tmp_path / name, progress=False, report=False)
        folders.append(tmp_path / name)
    ref = [pq.read_table(f / "reference.parquet").column("shortest_length").to_pylist() for f in folders]
    assert np.isclose(ref[0], ref[1], rtol=1e-9, atol=0).all()  # the old check, by shortest path, could not tell them apart
    code, err = _main(capsys, "compare", str(folders[0]), str(folders[1]), "--out", str(tmp_path / "c"))
    assert code == 2 and "not the same scene" in err and "scenarios" in err, err
    assert not (tmp_path / "c").exists()
    code, err = _main(capsys, "compare", str(folders[0]), str(folders[0] / "."), "--out", str(tmp_path / "c"))
    assert code == 2  # the same folder twice is refused as before


# ----------------------------------------------------------------------------- writing only where apfjax owns and holds


def test_export_never_writes_into_another_run_folder(tiny, tmp_path, capsys):
    path, ref, table = tiny
    a, b = _copy(ref, tmp_path / "a"), _copy(ref, tmp_path / "b")
    names = sorted(p.name for p in b.iterdir())
    code, err = _main(capsys, "export", str(a), "--ompl", str(b / "x.db"))
    assert code == 2 and "inside the apfjax run folder" in err and err.count("\n") == 1, err
    assert sorted(p.name for p in b.iterdir()) == names


def test_plan_never_writes_into_a_sweep_folder(tiny, tmp_path, capsys):
    path, ref, table = tiny
    out = _copy(ref, tmp_path / "t")
    (out / "trajectories.rrd").write_bytes(b"the sweep's recording")
    code, err = _main(capsys, "plan", "--paper", "--out", str(out), "--force")
    assert code == 2 and "apfjax sweep folder" in err and err.count("\n") == 1, err
    assert (out / "trajectories.rrd").read_bytes() == b"the sweep's recording"


# ----------------------------------------------------------------------------- resumed chunks


def _chunk(out, i):
    return out / "chunks" / f"chunk-{i:06d}.parquet"


CHUNK_FORGERIES = {
    "NaN": ("path_length", float("nan")),
    "negative": ("path_length", -5.0),
    "too many steps": ("steps", 10**6),
}


@pytest.mark.slow  # a resumed sweep
@pytest.mark.parametrize("forgery", list(CHUNK_FORGERIES))
def test_resume_computes_again_a_chunk_whose_values_no_run_can_take(tiny, tmp_path, forgery):
    column, value = CHUNK_FORGERIES[forgery]
    path, ref, table = tiny
    out = _copy(ref, tmp_path / "t")
    chunk = pq.read_table(_chunk(out, 2))
    pq.write_table(_set(chunk, column, [value] + chunk.column(column).to_pylist()[1:]), _chunk(out, 2))
    m = _manifest(out)
    m["complete"] = False
    for rec in m["chunks"]["done"]:
        if rec["index"] == 2:
            rec["sha256"] = hashlib.sha256(_chunk(out, 2).read_bytes()).hexdigest()  # its checksum agrees
    _save_manifest(out, m)
    messages = []
    run_sweep(load_sweep(path), out, resume=True, progress=False, log=messages.append, report=False)
    assert any(msg.startswith("chunk 2:") and "computing it again" in msg and column in msg for msg in messages), messages
    assert tables_equal(pq.read_table(out / "results.parquet"), table)


# ----------------------------------------------------------------------------- degenerate pooled rows


def test_a_pooled_row_of_one_scene_or_none_says_so():
    from apfjax.compare import text
    from apfjax.stats import pooled_by_scene

    one = pooled_by_scene([1.0, 0.0], [1, 0], [1.0, 0.0], [0.0, 0.0])
    assert one["n"] == 1 and np.isnan(one["diff_ci_low"]) and np.isnan(one["diff_ci_high"])
    assert text._pooled_interval(one, True) == "+1.000 (one scene: no interval)"
    none = pooled_by_scene([0.0], [0], [0.0], [0.0])
    assert none["n"] == 0 and np.isnan(none["p"]) and text.p_value(none["p"]) == "-"
    assert text._pooled_interval(none, True) == "no scene has runs of both"
    two = pooled_by_scene([1.0, 0.0], [1, 1], [1.0, 0.0], [0.0, 0.0])
    assert two["diff_ci_low"] <= two["difference"] <= two["diff_ci_high"] and two["p"] == 1.0


def test_a_manifest_whose_scene_count_disagrees_with_the_table_is_said_truly(tiny, tmp_path, capsys):
    path, ref, table = tiny
    out = _copy(ref, tmp_path / "t")
    m = _manifest(out)
    m["scenarios"], m["runs"] = 48, 48 * m["grid_points"]  # the table holds 48 rows of 8 scenarios
    m["chunks"]["shape"] = [1, 48]
    _save_manifest(out, m)
    code, err = _main(capsys, "report", str(out))
    assert code == 2 and err.count("\n") == 1, err
    assert "holds 48 runs, not the sweep's 6 grid points x 48 scenarios" in err and "holds 48 scenarios" not in err, err
