"""The run folder's lock file and manifest reader against what a user (or another tool)
may leave there: a link, a hard link, a FIFO or a folder at ``.apfjax.lock``; a manifest
with duplicated keys, another dtype, an impossible chunk count, unknown nested fields; and
the messages said for them (one test a defect; each failed before its fix)."""

import json
import os
import shutil
import subprocess
import sys
import threading

import pytest

from apfjax import cli as apfjax_cli
from apfjax.errors import InputError, OutputError
from apfjax.manifest import Manifest
from apfjax.run_folder import LOCK, RunFolder
from apfjax.sweep.spec import load_sweep
from tests.helpers import TINY, cli

TARGET = b"important: a user's file that apfjax must never write\n"


def _copy(tiny, tmp_path, name="out"):
    return shutil.copytree(tiny[1], tmp_path / name, symlinks=True)


def _manifest(out) -> dict:
    return json.loads((out / "manifest.json").read_text())


def _write_manifest(out, m: dict) -> None:
    (out / "manifest.json").write_text(json.dumps(m, indent=2))


def _in_thread(call, timeout=10.0, unblock=None):
    """``call()`` in a thread: its result or the exception it raised; a failed test when it
    is still running after ``timeout`` seconds (``unblock()`` then releases it)."""
    box = {}

    def target():
        try:
            box["result"] = call()
        except BaseException as exc:  # noqa: BLE001 - handed back to the test
            box["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        if unblock is not None:
            unblock()
            thread.join(timeout)
        pytest.fail(f"{call} did not return within {timeout:g} s (it hangs)")
    return box.get("error", box.get("result"))


def _not_apfjax_lock_at(out, kind, outside):
    """Put at ``out/.apfjax.lock`` a lock file that is not apfjax's: a symbolic link or a
    hard link to ``outside``, or a regular file of foreign content. Returns the file whose
    bytes must stay unchanged."""
    lock = out / LOCK
    lock.unlink()
    if kind == "symlink":
        outside.write_bytes(TARGET)
        lock.symlink_to(outside)
        return outside
    if kind == "hardlink":
        outside.write_bytes(TARGET)
        os.link(outside, lock)
        return outside
    lock.write_bytes(b"my notes\n")
    return lock


# 1 ----------------------------------------------------------------------------------------


# export only reads the lock (check_unlocked, a shared lock): a regular file there is never written, so a
# hard link or foreign content is no danger to it; a symbolic link is refused by every command.
@pytest.mark.parametrize("kind,how", [(k, h) for k in ("symlink", "hardlink", "foreign") for h in ("lock", "report")]
                         + [("symlink", "export")])
def test_a_lock_file_that_is_not_apfjaxs_is_refused_and_left_unchanged(tiny, tmp_path, capsys, kind, how):
    out = _copy(tiny, tmp_path)
    guarded = _not_apfjax_lock_at(out, kind, tmp_path / "important.txt")
    expected = guarded.read_bytes()
    if how == "lock":
        folder = RunFolder(out)
        try:
            folder.lock()
            err = "lock() took it"
        except InputError as exc:
            err = str(exc)
        finally:
            folder.release()
        status = 2 if err != "lock() took it" else 0
    else:
        argv = ["report", str(out)] if how == "report" else ["export", str(out), "--ompl", str(tmp_path / "x.db")]
        status = apfjax_cli.main(argv)
        err = capsys.readouterr().err
    assert guarded.read_bytes() == expected  # first: the old code wrote its PID there
    assert status == 2, err
    assert len(err.strip().splitlines()) == 1 and ".apfjax.lock" in err, err
    if kind == "symlink":
        assert (out / LOCK).is_symlink()


@pytest.mark.parametrize("content", [b"", b"12345\n", b"12345"])
def test_apfjaxs_own_lock_file_is_taken(tiny, tmp_path, content):
    out = _copy(tiny, tmp_path)
    (out / LOCK).write_bytes(content)
    folder = RunFolder(out)
    folder.lock()
    try:
        assert (out / LOCK).read_bytes() == f"{os.getpid()}\n".encode()
    finally:
        folder.release()


# 2 ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["check_unlocked", "lock"])
def test_a_fifo_at_the_lock_is_refused_at_once(tiny, tmp_path, method):
    out = _copy(tiny, tmp_path)
    lock = out / LOCK
    lock.unlink()
    os.mkfifo(lock)
    folder = RunFolder(out)

    def unblock():  # a writer lets a reader blocked in open(O_RDONLY) go on
        fd = os.open(lock, os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)

    try:
        got = _in_thread(getattr(folder, method), unblock=unblock)
    finally:
        folder.release()
    assert isinstance(got, InputError), got
    assert ".apfjax.lock" in str(got)


# 3 ----------------------------------------------------------------------------------------


def test_a_folder_at_the_lock_is_an_input_error(tiny, tmp_path):
    out = _copy(tiny, tmp_path)
    (out / LOCK).unlink()
    (out / LOCK).mkdir()
    folder = RunFolder(out)
    try:
        with pytest.raises((InputError, OutputError)) as info:
            folder.lock()
    finally:
        folder.release()
    assert isinstance(info.value, InputError), f"{type(info.value).__name__}: {info.value}"
    assert ".apfjax.lock" in str(info.value)


@pytest.mark.slow  # a subprocess
def test_a_folder_at_the_lock_is_refused_without_resume_advice(tiny, tmp_path):
    path, _, _ = tiny
    out = _copy(tiny, tmp_path)
    (out / LOCK).unlink()
    (out / LOCK).mkdir()
    done = cli("sweep", str(path), "--out", str(out), "--resume", "--quiet", "--trajectories", "none")
    assert done.returncode == 2, done.stderr
    assert ".apfjax.lock" in done.stderr
    assert "Continue with" not in done.stderr and "--resume" not in done.stderr, done.stderr
    assert (out / LOCK).is_dir()


# 4 ----------------------------------------------------------------------------------------


def test_more_chunks_than_runs_is_damage(tiny):
    m = _manifest(tiny[1])
    m["chunks"]["total"] = 10**7
    with pytest.raises(InputError, match=r"is damaged \(chunks\.total: must be at most the sweep's 48 runs"):
        Manifest.from_json(m, "manifest.json")


_OWNED = """
import json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))  # the old code's list of 10**12 names: a MemoryError, not a swap
from apfjax.run_folder import RunFolder
folder = RunFolder(sys.argv[1])
manifest = folder.read()
owned = folder.owned_files(manifest) if hasattr(folder, "owned_files") else manifest.owned_files()
print(json.dumps(owned))
"""


@pytest.mark.slow  # a subprocess (the old code's enumeration could only be stopped by ending a process)
def test_a_huge_chunk_count_lists_only_the_chunk_files_present(tiny, tmp_path):
    out = _copy(tiny, tmp_path)
    m = _manifest(out)
    m.update(grid_points=10**6, scenarios=10**6, runs=10**12)
    m["chunks"].update(total=10**12, shape=[1, 1], chunk_size=1, runs_per_chunk=1)
    for rec in m["chunks"]["done"]:  # records of 1-run chunks (as the shape says); the files are the tiny sweep's
        rec["grid"], rec["scenarios"], rec["rows"] = [rec["index"], rec["index"] + 1], [0, 1], 1
    _write_manifest(out, m)
    (out / "chunks" / "bundle.js").write_text("not apfjax's")
    try:
        done = subprocess.run([sys.executable, "-c", _OWNED, str(out)], capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail("listing the files of a manifest with 10**12 chunks did not end within 30 s")
    assert done.returncode == 0, done.stderr[-2000:]
    owned = json.loads(done.stdout)
    present = sorted(f"chunks/{p.name}" for p in (out / "chunks").glob("chunk-*.parquet"))
    assert len(present) == 6
    assert [n for n in owned if n.startswith("chunks/")] == present
    assert [n for n in owned if not n.startswith("chunks/")] == m["files"]


# 5 ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("key,first", [("complete", False), ("dtype", "float64")])
def test_a_key_given_twice_is_damage(tiny, tmp_path, key, first):
    out = _copy(tiny, tmp_path)
    text = (out / "manifest.json").read_text()
    assert text.startswith("{")
    (out / "manifest.json").write_text("{" + json.dumps(key) + ": " + json.dumps(first) + ", " + text[1:])
    with pytest.raises(InputError, match="given twice") as info:
        RunFolder(out).read()
    assert key in str(info.value)


# 6 ----------------------------------------------------------------------------------------


def test_an_unknown_dtype_is_damage(tiny, tmp_path):
    out = _copy(tiny, tmp_path)
    m = _manifest(out)
    m["dtype"] = "float16"
    _write_manifest(out, m)
    with pytest.raises(InputError, match=r"is damaged \(dtype: must be one of float32, float64, got 'float16'\)"):
        RunFolder(out).read()


# 7 ----------------------------------------------------------------------------------------

NOTES = {"chunks": {"note": {"by": "me", "n": [1, 2.5]}}, "done": {"host": "node-7"}, "reference": {"origin": "lab"},
         "report": {"viewer": ["firefox", 128]}}


def _add_notes(m: dict, where=tuple(NOTES)) -> dict:
    if "chunks" in where:
        m["chunks"].update(NOTES["chunks"])
    if "done" in where:
        m["chunks"]["done"][0].update(NOTES["done"])
    if "reference" in where:
        m["reference"].update(NOTES["reference"])
    if "report" in where:
        m["report"].update(NOTES["report"])
    return m


def _notes_in(m: dict, where=tuple(NOTES)) -> dict:
    found = {"chunks": {k: m["chunks"].get(k) for k in NOTES["chunks"]},
             "done": {k: m["chunks"]["done"][0].get(k) for k in NOTES["done"]},
             "reference": {k: (m.get("reference") or {}).get(k) for k in NOTES["reference"]},
             "report": {k: (m.get("report") or {}).get(k) for k in NOTES["report"]}}
    return {k: found[k] for k in where}


def test_unknown_nested_fields_are_kept(tiny):
    m = _add_notes(_manifest(tiny[1]))
    written = Manifest.from_json(m, "manifest.json").to_json()
    assert _notes_in(written) == NOTES
    again = Manifest.from_json(json.loads(json.dumps(written)), "manifest.json").to_json()
    assert _notes_in(again) == NOTES


def test_unknown_nested_fields_survive_a_rewrite(tiny, tmp_path, capsys):
    out = _copy(tiny, tmp_path)
    where = ("chunks", "done", "reference")  # apfjax report writes its own report entry anew
    _write_manifest(out, _add_notes(_manifest(out), where))
    before = (out / "manifest.json").read_bytes()
    assert apfjax_cli.main(["report", str(out)]) == 0, capsys.readouterr().err
    assert (out / "manifest.json").read_bytes() != before  # rewritten (the report's entry)
    assert _notes_in(_manifest(out), where) == {k: NOTES[k] for k in where}


# 8 ----------------------------------------------------------------------------------------


def test_a_chunk_record_whose_rows_are_not_its_ranges_runs_is_damage(tiny, tmp_path):
    out = _copy(tiny, tmp_path)
    m = _manifest(out)
    m["chunks"]["done"][2]["rows"] = 7  # grid [2, 3) x scenarios [0, 8): 8 runs; the file's checksum still matches
    _write_manifest(out, m)
    with pytest.raises(InputError, match=r"is damaged \(chunks\.done\[2\]\.rows: must be the runs of its grid and scenario "
                                         r"ranges, got 7\)"):
        RunFolder(out).read()


# 9 ----------------------------------------------------------------------------------------


def test_a_scenario_file_that_is_a_device_is_not_called_missing(tmp_path):
    start, rest = TINY.split("[[scenarios]]", 1)
    rest = rest.split("[grid]", 1)[1]
    path = tmp_path / "dev.toml"
    path.write_text(start + '[[scenarios]]\nfile = "/dev/null"\n[grid]' + rest)
    with pytest.raises(InputError) as info:
        load_sweep(path)
    assert "not a regular file" in str(info.value) and "no such" not in str(info.value), info.value
    assert info.value.field == "scenarios[0].file", info.value


# 10 ---------------------------------------------------------------------------------------


@pytest.mark.slow  # a subprocess
@pytest.mark.parametrize("flags", [["--resume"], []])
def test_a_held_lock_is_refused_without_resume_advice(tiny, tmp_path, flags):
    # Another process at work on an unfinished sweep: said as such, not "use --resume to continue it".
    path, _, _ = tiny
    out = _copy(tiny, tmp_path)
    m = _manifest(out)
    m["complete"] = False
    _write_manifest(out, m)
    with RunFolder(out).lock():
        done = cli("sweep", str(path), "--out", str(out), *flags, "--quiet", "--trajectories", "none")
    assert done.returncode == 2, done.stderr
    assert f"in use by another apfjax process (PID {os.getpid()})" in done.stderr, done.stderr
    assert "Continue with" not in done.stderr and "--resume" not in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
