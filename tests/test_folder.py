"""The run folder: ownership, --force, chunk verification, the lock, resume messages."""

import hashlib
import json
import os
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest

from apfjax import run_folder
from apfjax.errors import InputError
from apfjax.sweep.runner import run_sweep
from apfjax.sweep.spec import load_sweep
from tests.helpers import SMALL, cli, tables_equal

pytestmark = pytest.mark.slow  # subprocesses, sweeps or many compiles: left out of the quick loop (-m "not slow")


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def _unfinish(out):
    m = json.loads((out / "manifest.json").read_text())
    m["complete"] = False
    (out / "manifest.json").write_text(json.dumps(m))


def test_force_refuses_a_folder_that_is_not_ours(tiny, tmp_path):
    path, _, _ = tiny
    out = tmp_path / "pwa"
    (out / "heatmaps").mkdir(parents=True)
    (out / "chunks").mkdir()
    (out / "manifest.json").write_text('{"name": "My PWA"}')
    (out / "heatmaps" / "user_figure.png").write_bytes(b"mine")
    (out / "chunks" / "bundle.js").write_text("console.log(1)")
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    for flags in ((), ("--force",), ("--resume",)):
        done = cli("sweep", str(path), "--out", str(out), "--quiet", "--trajectories", "none", *flags)
        assert done.returncode == 2, done.stderr
        assert "not an apfjax sweep manifest" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert (out / "chunks" / "bundle.js").read_text() == "console.log(1)"


def test_force_removes_only_what_apfjax_wrote(tiny, tmp_path):
    path, ref, table = tiny
    out = _copy(ref, tmp_path / "mine")
    (out / "notes.txt").write_text("keep me")
    (out / "heatmaps" / "user_figure.png").write_bytes(b"keep me too")
    (out / "chunks" / "bundle.js").write_text("and me")
    messages = []
    run_sweep(load_sweep(path), out, force=True, chunk_runs=8, progress=False, log=messages.append)
    assert any("removed the" in m and "nothing else" in m for m in messages)
    assert (out / "notes.txt").read_text() == "keep me"
    assert (out / "heatmaps" / "user_figure.png").read_bytes() == b"keep me too"
    assert (out / "chunks" / "bundle.js").read_text() == "and me"
    assert tables_equal(pq.read_table(out / "results.parquet"), table)


def test_a_non_empty_folder_without_manifest_is_refused(tiny, tmp_path):
    path, _, _ = tiny
    out = tmp_path / "other"
    out.mkdir()
    (out / "data.csv").write_text("1,2\n")
    with pytest.raises(InputError, match="holds no apfjax sweep"):
        run_sweep(load_sweep(path), out, force=True, progress=False)
    assert [p.name for p in out.iterdir()] == ["data.csv"]  # not even a lock file


@pytest.mark.parametrize(
    "manifest,words",
    [
        ("[1, 2, 3]", "not an apfjax sweep manifest"),
        ('{"format": "apfjax-sweep", "format_version": 1}', "damaged"),
        ("{not json", "not an apfjax sweep manifest"),
        ("GOOD:done-a", "chunks.done[0]"),
        ("GOOD:no-chunks", "chunks: missing"),
        ("GOOD:future", "newer apfjax"),
        ("GOOD:escape", "files[0]"),
    ],
)
def test_malformed_manifests_are_one_line_errors(tiny, tmp_path, manifest, words):
    path, ref, _ = tiny
    out = _copy(ref, tmp_path / "m")
    if manifest.startswith("GOOD:"):
        m = json.loads((ref / "manifest.json").read_text())
        kind = manifest[5:]
        if kind == "done-a":
            m["chunks"]["done"] = ["a"]
        elif kind == "no-chunks":
            del m["chunks"]
        elif kind == "future":
            m["format_version"] = 99
        elif kind == "escape":
            m["files"] = ["../outside.txt"]
        manifest = json.dumps(m)
    (out / "manifest.json").write_text(manifest)
    listing = sorted(p.relative_to(out) for p in out.rglob("*"))
    for flags in (("--resume",), ("--force",)):
        done = cli("sweep", str(path), "--out", str(out), "--quiet", "--trajectories", "none", *flags)
        assert done.returncode == 2, done.stderr
        line = done.stderr.strip()
        assert len(line.splitlines()) == 1 and words in line and "manifest.json" in line, line
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == listing  # nothing removed


def _chunk(out, i):
    return out / run_folder.chunk_file(i)


def test_tampered_chunks_are_recomputed_never_used(tiny, tmp_path):
    path, ref, table = tiny
    out = _copy(ref, tmp_path / "t")
    _unfinish(out)
    (out / "results.parquet").unlink()
    one, two = _chunk(out, 1).read_bytes(), _chunk(out, 2).read_bytes()
    _chunk(out, 1).write_bytes(two)  # swapped: a valid chunk file, of another chunk
    _chunk(out, 2).write_bytes(one)
    data = bytearray(_chunk(out, 3).read_bytes())
    data[len(data) // 2] ^= 0x01  # one flipped bit
    _chunk(out, 3).write_bytes(bytes(data))
    _chunk(out, 4).write_bytes(_chunk(out, 4).read_bytes()[:100])  # truncated
    _chunk(out, 5).unlink()  # missing
    messages = []
    run_sweep(load_sweep(path), out, resume=True, progress=False, log=messages.append)
    redone = sorted(int(m.split()[1].rstrip(":")) for m in messages if "computing it again" in m)
    assert redone == [1, 2, 3, 4, 5], messages
    assert any("resuming: 1 of 6" in m for m in messages)
    assert tables_equal(pq.read_table(out / "results.parquet"), table)
    m = json.loads((out / "manifest.json").read_text())
    for rec in m["chunks"]["done"]:
        assert hashlib.sha256(_chunk(out, rec["index"]).read_bytes()).hexdigest() == rec["sha256"]


def test_a_chunk_changed_during_the_run_is_refused_at_assembly(tiny, tmp_path, monkeypatch):
    path, ref, table = tiny
    out = _copy(ref, tmp_path / "race")
    _unfinish(out)
    (out / "results.parquet").unlink()
    from apfjax.errors import SweepError
    from apfjax.sweep import runner

    real = runner.run_chunks

    def then_tamper(run, executor, progress, record=None, **kw):
        timings = real(run, executor, progress, record, **kw)
        _chunk(out, 2).write_bytes(_chunk(out, 0).read_bytes())  # after verification, before assembly
        return timings

    monkeypatch.setattr(runner, "run_chunks", then_tamper)
    with pytest.raises(SweepError, match="chunk 2: .*changed on disk"):
        run_sweep(load_sweep(path), out, resume=True, progress=False)
    assert not (out / "results.parquet").exists()
    assert 2 not in [r["index"] for r in json.loads((out / "manifest.json").read_text())["chunks"]["done"]]
    monkeypatch.setattr(runner, "run_chunks", real)
    run_sweep(load_sweep(path), out, resume=True, progress=False)
    assert tables_equal(pq.read_table(out / "results.parquet"), table)


def test_resume_takes_the_folders_chunk_size_and_names_a_changed_one(tiny, tmp_path):
    path, ref, table = tiny
    out = _copy(ref, tmp_path / "cs")
    _unfinish(out)
    done = cli("sweep", str(path), "--out", str(out), "--resume", "--chunk-size", "5", "--quiet", "--trajectories", "none")
    assert done.returncode == 2
    assert "8 runs per chunk" in done.stderr and "--chunk-size 8" in done.stderr and "--force" not in done.stderr
    messages = []
    run_sweep(load_sweep(path), out, resume=True, progress=False, log=messages.append)  # no chunk size given: the folder's
    assert any("resuming: 6 of 6" in m for m in messages)
    assert tables_equal(pq.read_table(out / "results.parquet"), table)


def test_a_second_process_is_refused_with_the_holders_pid(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    out = tmp_path / "busy"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    first = subprocess.Popen([sys.executable, "-m", "apfjax", "sweep", str(path), "--out", str(out), "--chunk-size", "8",
                              "--quiet", "--trajectories", "none"], env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not (out / "manifest.json").exists() and time.time() < deadline:
            time.sleep(0.05)
        for flags in (("--resume",), ("--force",)):
            second = cli("sweep", str(path), "--out", str(out), "--chunk-size", "8", "--quiet", "--trajectories", "none", *flags)
            assert second.returncode == 2, second.stderr
            assert f"in use by another apfjax process (PID {first.pid})" in second.stderr
            assert len(second.stderr.strip().splitlines()) == 1
        assert first.poll() is None, "the first run must not be disturbed"
        assert first.wait(timeout=300) == 0, first.stderr.read()
    finally:
        if first.poll() is None:
            first.kill()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and len(manifest["chunks"]["done"]) == manifest["chunks"]["total"]


@pytest.mark.parametrize("name", ["chunks", "heatmaps"])
def test_force_never_writes_or_removes_through_a_linked_folder(tiny, tmp_path, name):
    path, ref, _ = tiny
    out = _copy(ref, tmp_path / "linked")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "chunk-000000.parquet").write_text("keep")
    (mine / "success.png").write_text("keep")
    import shutil

    shutil.rmtree(out / name)
    (out / name).symlink_to(mine, target_is_directory=True)
    with pytest.raises(InputError, match=f"{name} is a symbolic link"):
        run_sweep(load_sweep(path), out, force=True, chunk_runs=8, progress=False)
    assert sorted(p.name for p in mine.iterdir()) == ["chunk-000000.parquet", "success.png"]
    assert (mine / "chunk-000000.parquet").read_text() == "keep"


def test_resume_removes_what_a_killed_process_left_half_written(tiny, tmp_path):
    """A SIGKILL while a file is written leaves its temporary (``.NAME.tmp-PID.SUFFIX``);
    the next run on the folder (holding its lock) removes those of the files the manifest
    lists, and nothing else."""
    path, ref, table = tiny
    out = _copy(ref, tmp_path / "killed")
    _unfinish(out)
    left = [out / ".results.tmp-999999.parquet", out / "chunks" / ".chunk-000002.tmp-999999.parquet",
            out / ".manifest.tmp-999999.json", out / "heatmaps" / ".success_rate.tmp-999999.png"]
    listed = json.loads((out / "manifest.json").read_text())["files"]
    left[-1] = out / "heatmaps" / ("." + next(n for n in listed if n.startswith("heatmaps/"))[len("heatmaps/"):-4] + ".tmp-999999.png")
    for p in left:
        p.write_bytes(b"half")
    mine = [out / ".notes.tmp-1.txt", out / "chunks" / ".bundle.tmp-5.js"]  # named like temporaries, of no listed file
    for p in mine:
        p.write_text("mine")
    run_sweep(load_sweep(path), out, resume=True, chunk_runs=8, progress=False, log=lambda _: None)
    assert [p.name for p in left if p.exists()] == []
    assert all(p.read_text() == "mine" for p in mine)
    assert tables_equal(pq.read_table(out / "results.parquet"), table)
