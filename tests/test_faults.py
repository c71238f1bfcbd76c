"""Fault injection: kills and interrupts at random moments, a full disk, a read-only
folder. Whatever happens, the folder's own files are consistent, nothing foreign is
removed, no temporary file is left by a handled failure, and ``--resume`` ends with
exactly the table of an uninterrupted run."""

import contextlib
import errno
import json
import os
import random
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from apfjax.errors import OutputError
from apfjax.sweep.runner import run_sweep
from apfjax.sweep.spec import load_sweep
from tests.helpers import cli, tables_equal

pytestmark = pytest.mark.slow  # subprocesses, sweeps or many compiles: left out of the quick loop (-m "not slow")

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
ARGS = ("--chunk-size", "16", "--quiet")


@pytest.fixture(scope="module")
def reference(small_run):
    """The uninterrupted run every interrupted one must end equal to: (sweep file, table, summary)."""
    path, out, _ = small_run
    return path, pq.read_table(out / "results.parquet"), (out / "summary.csv").read_text()


def temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*") if ".tmp-" in p.name]


def assert_completes(path, out, table, summary, *extra):
    resumed = cli("sweep", str(path), "--out", str(out), "--resume", "--trajectories", "2", *extra)
    assert resumed.returncode == 0, resumed.stderr
    assert tables_equal(pq.read_table(out / "results.parquet"), table)
    assert (out / "summary.csv").read_text() == summary
    from rerun.chunk import RrdReader

    assert RrdReader(str(out / "trajectories.rrd")) is not None
    assert not temporaries(out)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_killed_or_interrupted_at_a_random_moment_resumes_exactly(reference, tmp_path, seed):
    path, table, summary = reference
    rng = random.Random(seed)
    sig = (signal.SIGKILL, signal.SIGINT, signal.SIGTERM)[seed % 3]
    out = tmp_path / "out"
    t0 = time.time()
    proc = subprocess.Popen([sys.executable, "-m", "apfjax", "sweep", str(path), "--out", str(out), "--trajectories", "2", *ARGS],
                            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while not (out / "manifest.json").exists() and proc.poll() is None:
        time.sleep(0.01)
    (out / "notes.txt").write_text("mine")  # a user's files put into the folder during the run
    (out / "chunks").mkdir(exist_ok=True)
    (out / "chunks" / "keep.js").write_text("mine too")
    time.sleep(max(0.0, t0 + rng.uniform(1.0, 12.0) - time.time()))
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    finished = json.loads((out / "manifest.json").read_text())["complete"]
    if proc.returncode != 0 and not (finished and proc.returncode == -sig):  # else it had finished before the signal
        # (a signal during the interpreter's own exit, after all work, meets Python's restored default handler)
        assert proc.returncode in (-signal.SIGKILL, 130, 143), (proc.returncode, err)
        assert "Traceback" not in err and "Segmentation" not in err, err
        if sig != signal.SIGKILL:
            assert err.strip().splitlines()[-1].startswith("apfjax: interrupted"), err
            assert "--resume" in err and "--chunk-size 16" in err
            assert not temporaries(out)
    assert_completes(path, out, table, summary)
    assert (out / "notes.txt").read_text() == "mine" and (out / "chunks" / "keep.js").read_text() == "mine too"


def test_ctrl_c_during_compilation_exits_130_cleanly(reference, tmp_path):
    path, table, summary = reference
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "apfjax", "sweep", str(path), "--out", str(out), "--trajectories", "2",
                             "--x64", *ARGS], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (out / "manifest.json").exists() and time.time() < deadline:  # written just before the first compile
        time.sleep(0.01)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "--resume" in err and "--x64" in err and "--chunk-size 16" in err
    manifest = json.loads((out / "manifest.json").read_text())
    assert not manifest["complete"] and manifest["chunks"]["done"] == []
    resumed = cli("sweep", str(path), "--out", str(out), "--resume", "--trajectories", "none", *ARGS)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((out / "manifest.json").read_text())["dtype"] == "float64"  # resumed as started


# ----------------------------------------------------------------------------- a real small file system


@contextlib.contextmanager
def small_filesystem(tmp_path, size: str):
    """A tmpfs of ``size`` mounted at tmp_path/fs (needs root); skips where it cannot be."""
    mnt = tmp_path / f"fs-{uuid.uuid4().hex[:6]}"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small file system needs root (the injected-error tests below cover the same paths)")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def remount(mnt, options: str):
    subprocess.run(["mount", "-o", f"remount,{options}", str(mnt)], check=True)


@pytest.mark.parametrize("size", ["64k", "360k", "900k"])  # full while writing chunks / results and heatmaps / the recording
def test_a_full_disk_fails_with_one_line_and_resume_completes(reference, tmp_path, size):
    path, table, summary = reference
    with small_filesystem(tmp_path, size) as mnt:
        out = mnt / "out"
        t = time.time()
        done = cli("sweep", str(path), "--out", str(out), "--trajectories", "20", *ARGS)
        assert time.time() - t < 120  # never hangs
        assert done.returncode == 1, done.stderr
        lines = done.stderr.strip().splitlines()
        assert lines[0].startswith("apfjax: error: ") and "No space left on device" in lines[0], done.stderr
        assert str(out) in lines[0] and "Traceback" not in done.stderr
        assert "--resume" in lines[-1]
        assert not temporaries(out)
        remount(mnt, "size=64m")
        assert_completes(path, out, table, summary)


def test_a_read_only_folder_gives_one_line_for_every_command(tmp_path):
    with small_filesystem(tmp_path, "1m") as mnt:
        remount(mnt, "ro")
        runs = [
            cli("sweep", "--out", str(mnt / "sweep"), "--quiet"),
            cli("plan", "--paper", "--out", str(mnt / "plan")),
            cli("scenarios", "random", "--count", "3", "--out", str(mnt / "s.json")),
        ]
        for done in runs:
            assert done.returncode == 1, done.stderr
            line = done.stderr.strip()
            assert len(line.splitlines()) == 1 and "Read-only file system" in line and str(mnt) in line, line
        assert list(mnt.iterdir()) == []


# ----------------------------------------------------------------------------- injected errors (no root needed)


@pytest.mark.parametrize("nth", [1, 4, 9, 15, 17])  # manifest, a chunk, a later chunk, results / heatmaps, the last files
def test_an_injected_write_error_leaves_a_resumable_folder(tiny, tmp_path, monkeypatch, nth):
    from apfjax import files

    path, _, table = tiny
    out = tmp_path / "out"
    real = files._fsync
    calls = {"n": 0}

    def failing(p):
        calls["n"] += 1
        if calls["n"] == nth:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(p)

    monkeypatch.setattr(files, "_fsync", failing)
    with pytest.raises(OutputError, match="No space left on device") as info:
        run_sweep(load_sweep(path), out, chunk_runs=8, progress=False)
    assert "\n" not in str(info.value) and str(out) in str(info.value)
    assert not temporaries(out)
    monkeypatch.setattr(files, "_fsync", real)
    resume = bool(list(out.glob("manifest.json")))
    run_sweep(load_sweep(path), out, chunk_runs=8, progress=False, resume=resume)
    assert tables_equal(pq.read_table(out / "results.parquet"), table)
    assert not temporaries(out)
