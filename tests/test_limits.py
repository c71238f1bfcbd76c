"""Inputs that would hang, exhaust memory or be computed wrong are refused at once, in
one line, with exit status 2, and nothing is written."""

import contextlib
import json
import os
import shutil
import subprocess
import time

import numpy as np
import pytest

import apfjax
from apfjax import limits
from apfjax.errors import InputError, OutputError
from apfjax.sweep.runner import run_sweep
from apfjax.sweep.spec import load_sweep
from tests.helpers import cli

BASE = 'name = "x"\nmax_steps = 50\n[[scenarios]]\ngenerator = "paper"\n'
HUGE = "1" + "0" * 400


def _scenario_file(tmp_path, start, goal, name="s", obstacles=()):
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps({"scenarios": [{"name": name, "start": start, "goal": goal, "robot_radius": 0.5,
                                               "obstacles": list(obstacles)}]}))
    return path


SWEEPS = [
    (BASE + "[grid]\nsigma = {start = 0.1, stop = 2, num = 1000}\nw2 = {start = 1, stop = 2, num = 1000}\n"
            "lam = {start = 0.1, stop = 1, num = 1000}\n", "grid", "1,000,000,000 points"),
    (BASE + "[grid]\nsigma = {start = 0.1, stop = 2, num = 1000000000}\n", "grid.sigma.num", "at most"),
    (BASE + "[params]\nK = 100000000\n", "params.K", "100,000"),
    (BASE + "[params]\nK = 5000\n", "params.K", "--allow-large"),
    (BASE + f"[params]\nK = {HUGE}\n", "params.K", "400 digits"),
    (BASE.replace("max_steps = 50", f"max_steps = {HUGE}"), "max_steps", "400 digits"),
    (BASE.replace('"paper"', '"random"\ncount = 1000000000'), "scenarios[0].count", "1,000,000"),
    (BASE.replace('"paper"', '"trap"\nobstacle_radius = 1e-7'), "obstacle_radius", "discs"),
    (BASE.replace('"paper"', '"trap"\nobstacle_radius = 0'), "obstacle_radius", "> 0"),
    (BASE.replace('"paper"', '"corridor"\nobstacle_radius = 0'), "obstacle_radius", "> 0"),
    (BASE.replace('"paper"', '"random"\nobstacles = [5, 1000000000]'), "obstacles", "4,096"),
    (BASE.replace("max_steps = 50", "max_steps = 1000000").replace('"paper"', '"random"\ncount = 100000')
     + "[grid]\nsigma = [1.0, 2.0]\n", "max_steps", "scenario-steps"),
    (BASE + "[params]\nw2 = 1e300\n", "params.w2", "float32"),
    (BASE + "[params]\nlam = 1e-6\n", "scenario 'case1' (#0)", "too coarse for steps of lam = 1e-06"),
    (BASE.replace('name = "x"', 'name = "../../x"'), "name", "letters"),
    (BASE.replace('name = "x"', 'name = "/abs/x"'), "name", "letters"),
    (BASE.replace('name = "x"', 'name = "a\\u202eb"'), "name", "letters"),
]


@pytest.mark.slow
@pytest.mark.parametrize("text,key,words", SWEEPS)
def test_oversized_or_unfaithful_sweeps_are_refused_at_once(tmp_path, text, key, words):
    path = tmp_path / "big.toml"
    path.write_text(text)
    out = tmp_path / "out"
    t = time.time()
    done = cli("sweep", str(path), "--out", str(out), "--quiet", "--trajectories", "none")
    assert time.time() - t < 30
    assert done.returncode == 2, done.stderr
    line = done.stderr.strip()
    assert len(line.splitlines()) == 1 and "big.toml" in line and key in line and words in line, line
    assert not out.exists()


def test_allow_large_lifts_the_soft_limits_only():
    spec_text = BASE + "[params]\nK = 5000\n"
    import tempfile
    from pathlib import Path

    path = Path(tempfile.mkdtemp()) / "k.toml"
    path.write_text(spec_text)
    from apfjax.sweep.sizing import check_sweep_shape

    with pytest.raises(InputError, match="K = 5,000"):
        check_sweep_shape(load_sweep(path), limits.DEFAULT)
    check_sweep_shape(load_sweep(path), limits.Limits.lifted())
    path.write_text(BASE + "[params]\nK = 100001\n")
    with pytest.raises(InputError, match="100,000"):
        load_sweep(path)  # a hard limit: K is unrolled into the compiled program


def test_recording_memory_is_sized_before_the_sweep(tmp_path):
    path = tmp_path / "rec.toml"
    path.write_text(BASE.replace("max_steps = 50", "max_steps = 1000000").replace('"paper"', '"random"\ncount = 3000'))
    from apfjax.recording import sweep_recorder

    with pytest.raises(InputError, match="trajectories"):
        run_sweep(load_sweep(path), tmp_path / "out", recorder=sweep_recorder("all"), progress=False)
    assert not (tmp_path / "out").exists()


PLANS = [
    (["--paper", "--lam", "1e-6"], "too coarse"),
    (["--paper", "--lam", "1e-6", "--x64"], "step budget"),
    (["--paper", "--max-steps", "1000000000"], "--max-steps"),
    (["--paper", "--max-steps", HUGE], "--max-steps"),
    (["--paper", "--w2", "1e300"], "--w2"),
    (["--paper", "--w2", "1e300", "--x64"], "--w2"),
    (["--paper", "--sigma", "1e-30"], "--sigma"),
    (["--paper", "--K", "100000000"], "--K"),
    (["--paper", "--K", "5000"], "--allow-large"),
    (["--paper", "--budget-ratio", "1e9", "--x64"], "step budget"),
    (["--paper", "--w2-floor-ratio", "1e-20"], "--w2-floor-ratio"),
    (["MANY"], "--trajectories none"),  # 200 trajectories of 900,000 steps: 2.7 GB
]


@pytest.mark.slow
@pytest.mark.parametrize("args,words", PLANS)
def test_oversized_or_unfaithful_plans_are_refused_at_once(tmp_path, args, words):
    if args == ["MANY"]:
        records = [{"start": [0, 0], "goal": [4, i * 0.01], "robot_radius": 0.5, "obstacles": []} for i in range(200)]
        (tmp_path / "many.json").write_text(json.dumps({"scenarios": records}))
        args = [str(tmp_path / "many.json"), "--max-steps", "900000"]
    done = cli("plan", *args, "--out", str(tmp_path / "p"))
    assert done.returncode == 2, done.stderr
    line = done.stderr.strip()
    assert len(line.splitlines()) == 1 and words in line, line
    assert not (tmp_path / "p").exists() and done.stdout == ""


@pytest.mark.slow
@pytest.mark.parametrize(
    "start,goal,x64,words",
    [
        ([1e6, 0], [1e6, 10], False, "too coarse"),  # a goal at 10^6: steps of 0.2 lost in float32 rounding
        ([1e39, 0], [0, 0], False, "too coarse"),  # inf in float32
        ([0, 0], [1e30, 0], False, "too coarse"),
        ([0, 0], [1e30, 0], True, "too coarse"),
        ([0, 0], [1e-30, 0], True, "1e-30 apart"),
        ([3, 3], [3 + 1e-9, 3], False, "apart"),
    ],
)
def test_scenes_the_dtype_cannot_resolve_are_refused(tmp_path, start, goal, x64, words):
    path = _scenario_file(tmp_path, start, goal)
    done = cli("plan", str(path), "--trajectories", "none", *(["--x64"] if x64 else []))
    assert done.returncode == 2, done.stderr
    line = done.stderr.strip()
    assert len(line.splitlines()) == 1 and words in line and "s.json" in line and "(#0)" in line, line


def test_rollout_refuses_the_same_from_python():
    far = apfjax.Scenarios.from_records([{"start": [1e6, 0], "goal": [1e6, 10], "robot_radius": 0.5, "obstacles": []}])
    with pytest.raises(InputError, match="rollout.*too coarse"):
        apfjax.rollout(far)
    apfjax.rollout(far, dtype="float64", max_steps=5)  # float64 resolves it
    with pytest.raises(InputError, match="rollout: params.w2"):
        apfjax.rollout(apfjax.paper_cases(), apfjax.Params(w2=np.array([300.0, 1e300])))


BAD_FILES = [
    (b"\xff\xfe{\x00}\x00", "not UTF-8"),
    ("{}".encode("utf-16"), "not UTF-8"),
    (bytes(range(256)), "not UTF-8"),
    (b"[" * 100_000, "nested too deeply"),
    (json.dumps({"scenarios": [{"start": [int(HUGE), 0], "goal": [1, 1], "robot_radius": 1, "obstacles": []}]}).encode(),
     "400 digits"),
    (b'{"scenarios": [{"start": [' + b"9" * 5000 + b", 0]}]}", "4300 digits"),
    (json.dumps({"scenarios": [{"name": "a\x00b", "start": [0, 0], "goal": [4, 0], "robot_radius": 0.5, "obstacles": []}]}).encode(),
     "control or format"),
    (json.dumps({"scenarios": [{"name": "a\nb", "start": [0, 0], "goal": [4, 0], "robot_radius": 0.5, "obstacles": []}]}).encode(),
     "U+000A"),
    (json.dumps({"scenarios": [{"name": "evil\u202etxt", "start": [0, 0], "goal": [4, 0], "robot_radius": 0.5,
                                "obstacles": []}]}).encode(), "U+202E"),
    (json.dumps({"scenarios": [{"name": "n" * 5_000_000, "start": [0, 0], "goal": [4, 0], "robot_radius": 0.5,
                                "obstacles": []}]}).encode(), "at most 200 characters"),
    (json.dumps({"scenarios": [{"start": [0, 0], "goal": [4, 0], "robot_radius": 0.5,
                                "obstacles": [[1, 2]] * 1_000_000}]}).encode(), "obstacles[0]"),
    (json.dumps({"scenarios": [{"start": [0, 0], "goal": [4, 0], "robot_radius": 0.5, "obstacles": "x" * 10_000_000}]}).encode(),
     "obstacles"),
]


# the million obstacles (about 2 s to read and refuse) in the slow tests only
@pytest.mark.parametrize("data,words", [pytest.param(*case, marks=pytest.mark.slow) if case[1] == "obstacles[0]" else case for case in BAD_FILES],
                         ids=range(len(BAD_FILES)))
def test_hostile_scenario_files_give_one_short_line(tmp_path, data, words):
    path = tmp_path / "bad.json"
    path.write_bytes(data)
    with pytest.raises(InputError) as info:
        apfjax.load_scenarios(path)
    msg = str(info.value)
    assert "\n" not in msg and len(msg) <= 700 and words in msg and str(path) in msg, msg[:300]


@pytest.mark.slow
def test_hostile_file_on_the_command_line(tmp_path):
    path = tmp_path / "bin.json"
    path.write_bytes(bytes(range(256)) * 10)
    done = cli("plan", str(path))
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and "not UTF-8" in done.stderr


@pytest.mark.slow
def test_scenarios_out_must_be_a_file(tmp_path):
    done = cli("scenarios", "random", "--count", "2", "--out", str(tmp_path))
    assert done.returncode == 2 and "is a folder" in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_quoted_values_are_cut():
    from apfjax.errors import short

    assert len(short(list(range(10**6)))) <= 80 and "1,000,000 items" in short(list(range(10**6)))
    assert "characters" in short("x" * 10**6) and len(short("x" * 10**6)) < 100
    assert short(int(HUGE)) == "an integer of about 400 digits"
    with pytest.raises(InputError) as info:
        apfjax.Params(sigma="w" * 10**7).validate()
    assert len(str(info.value)) < 200


@pytest.mark.slow
def test_devices_fifos_and_folders_are_not_read(tmp_path):
    import os

    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    for path in (fifo, "/dev/zero", tmp_path):
        with pytest.raises(InputError, match="not a regular file|is a folder"):
            apfjax.load_scenarios(path)
    done = cli("plan", str(fifo), "--trajectories", "none")
    assert done.returncode == 2 and "not a regular file" in done.stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    "args,words,status",
    [
        (["scenarios", "random", "--seed", "-1", "--out", "OUT/s.json"], "--seed", 2),
        (["scenarios", "random", "--count", "5", "--out", "OUT/" + "A" * 5000 + ".json"], "File name too long", 2),
        (["sweep", "--out", "OUT/" + "B" * 300, "--quiet", "--trajectories", "none"], "File name too long", 2),
    ],
)
def test_odd_arguments_give_one_short_line(tmp_path, args, words, status):
    done = cli(*[a.replace("OUT", str(tmp_path)) for a in args])
    assert done.returncode == status, done.stderr
    line = done.stderr.strip()
    assert len(line.splitlines()) == 1 and words in line and len(line) < 400, line


@pytest.mark.parametrize(
    "extra,words",
    [
        ('generator = "trap"\ncount = 3\nobstacle_radius = 1e-300\n', "discs"),
        ('generator = "trap"\ncount = 3\nobstacle_radius = 1e-320\n', "discs"),
        ('generator = "random"\nseed = -1\n', ">= 0"),
        ("file = '" + "A" * 100_000 + "'\n", "file"),
    ],
)
def test_odd_sources_give_one_short_line(tmp_path, extra, words):
    path = tmp_path / "odd.toml"
    path.write_text('name = "x"\nmax_steps = 50\n[[scenarios]]\n' + extra)
    with pytest.raises(InputError) as info:
        load_sweep(path).load_scenarios()  # generators are checked when parsed and refuse to spin when run
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 400 and words in msg, msg


def test_a_repeated_key_is_refused(tmp_path):
    path = tmp_path / "dup.json"
    path.write_text('{"scenarios": [{"start": [0, 0], "goal": [5, 0], "robot_radius": 0.5, "obstacles": [], "start": [1, 1]}]}')
    with pytest.raises(InputError, match="'start' appears twice"):
        apfjax.load_scenarios(path)


# ----------------------------------------------------------------------------- the dry run meets the folder as the run does


@contextlib.contextmanager
def read_only(folder):
    """``folder`` (and all in it) read-only to this process, as a user meets one: its
    permissions taken away (chmod a-w), or, for root, whom permissions do not stop (its
    writes succeed whatever the mode, and os.access says so), a read-only bind mount of
    it. Skips where neither stops a write here."""
    if os.geteuid() != 0:
        modes = {p: p.stat().st_mode for p in [folder, *folder.rglob("*")]}
        for p, mode in modes.items():
            p.chmod(mode & ~0o222)
        try:
            _probe(folder)
            yield folder
        finally:
            for p, mode in modes.items():
                p.chmod(mode)
        return
    bound = subprocess.run(["mount", "--bind", str(folder), str(folder)], capture_output=True, text=True)
    if bound.returncode != 0:
        pytest.skip(f"running as root, whom chmod does not stop, and no read-only bind mount here: {bound.stderr.strip()}")
    try:
        done = subprocess.run(["mount", "-o", "remount,bind,ro", str(folder)], capture_output=True, text=True)
        if done.returncode != 0:
            pytest.skip(f"running as root, whom chmod does not stop, and no read-only bind mount here: {done.stderr.strip()}")
        _probe(folder)
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], capture_output=True)


def _probe(folder):
    try:
        (folder / ".probe").write_text("")
    except OSError:
        return
    (folder / ".probe").unlink()
    pytest.skip(f"{folder} is still writable to this process")


def _files(folder):
    return {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in folder.rglob("*")}


@pytest.mark.slow  # a finished sweep first (the tiny fixture)
def test_dry_run_on_a_read_only_folder_fails_as_the_run_does(tiny, tmp_path):
    """--dry-run --force (or --resume) on a read-only run folder: the run cannot take the
    lock, so it stops with an OutputError (exit status 1); the dry run says the same in
    one line instead of "nothing was written" with status 0."""
    from apfjax.sweep.dry_run import dry_run

    path, ref, _ = tiny
    out = shutil.copytree(ref, tmp_path / "out")
    spec = load_sweep(path)
    with read_only(out):
        before = _files(out)
        for how in (dict(force=True), dict(resume=True)):
            with pytest.raises(OutputError) as dry:
                dry_run(spec, out, chunk_runs=8, calibrate=False, **how)
            message = str(dry.value)
            assert "\n" not in message and message.startswith(f"{out / '.apfjax.lock'}: cannot create the lock file ("), message
            assert "the run would stop here, and this dry run wrote nothing" in message
            with pytest.raises(OutputError, match="cannot create the lock file"):
                run_sweep(spec, out, chunk_runs=8, progress=False, **how)  # the run: the same error, the same exit status
        with pytest.raises(OutputError, match="new: cannot create folder"):
            dry_run(spec, out / "new", calibrate=False)
        assert _files(out) == before


@pytest.mark.slow  # a finished sweep first (the tiny fixture)
def test_dry_run_on_a_writable_folder_is_not_refused(tiny, tmp_path):
    from apfjax.run_folder import RunFolder
    from apfjax.sweep.dry_run import check_writable

    _, ref, _ = tiny
    out = RunFolder(shutil.copytree(ref, tmp_path / "out"))
    previous = out.read()
    for force, writes in ((True, True), (False, True), (False, False)):
        check_writable(out, previous, force=force, writes=writes)
    check_writable(RunFolder(tmp_path / "a" / "b"), None, force=False, writes=True)  # made with its parents
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputError, match="cannot create folder .Not a directory"):
        check_writable(RunFolder(tmp_path / "file" / "b"), None, force=False, writes=True)


@pytest.mark.slow
def test_dry_run_on_a_read_only_folder_from_the_command_line(small_run, tmp_path):
    path, ref, _ = small_run
    out = shutil.copytree(ref, tmp_path / "out")
    with read_only(out):
        for flag in ("--force", "--resume"):
            dry = cli("sweep", str(path), "--out", str(out), "--chunk-size", "16", "--dry-run", flag)
            run = cli("sweep", str(path), "--out", str(out), "--chunk-size", "16", "--quiet", flag)
            assert dry.returncode == run.returncode == 1, (dry.stderr, run.stderr)
            line = dry.stderr.strip()
            assert len(line.splitlines()) == 1 and line.startswith("apfjax: error: ") and str(out) in line, line
            assert "the run would stop here" in line and dry.stdout == "", dry.stdout
