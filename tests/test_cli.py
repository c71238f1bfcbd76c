"""The command line as a user runs it: a subprocess."""

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # subprocesses, sweeps or many compiles: left out of the quick loop (-m "not slow")

REPO = str(Path(__file__).resolve().parent.parent)


def apfjax_cli(*args, cwd=None):
    # plan writes runs/plan/trajectories.rrd under the working directory: keep it out of the repo
    cwd = cwd or tempfile.mkdtemp(prefix="apfjax-cli-")
    return subprocess.run([sys.executable, "-m", "apfjax", *args], capture_output=True, text=True, cwd=cwd, timeout=300,
                          env={**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [REPO, os.environ.get("PYTHONPATH")]))})


def test_plan_paper_prints_the_table():
    out = apfjax_cli("plan", "--paper")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].split()[:3] == ["scenario", "status", "steps"]
    rows = {line.split()[0]: line.split() for line in lines[2:]}
    assert [rows[c][1:3] for c in ("case1", "case2", "case3")] == [["reached", "67"], ["reached", "66"], ["reached", "76"]]


def test_plan_file_with_params_x64_json(tmp_path):
    path = tmp_path / "one.json"
    path.write_text(json.dumps({"scenarios": [{"name": "c3", "start": [2, 6], "goal": [10.8, 6], "robot_radius": 0.5, "obstacles": [[12, 6, 0.5, 1.3333333333]]}]}))
    out = apfjax_cli("plan", str(path), "--x64", "--w2", "100", "--sigma", "2", "--lam", "0.1", "--restore", "gradual", "--json")
    assert out.returncode == 0, out.stderr
    row = json.loads(out.stdout.splitlines()[0])
    assert row["scenario"] == "c3" and row["status"] == "reached" and row["steps"] == 127
    out = apfjax_cli("plan", str(path), "--restore", "reset", "--w2", "100", "--sigma", "2", "--lam", "0.1", "--max-steps", "50", "--json")
    row = json.loads(out.stdout.splitlines()[0])
    assert row["status"] == "timeout" and row["steps"] == 50


@pytest.mark.parametrize(
    "args,words",
    [
        (["plan", "--paper", "--sigma", "-1"], "--sigma"),
        (["plan", "--paper", "--kappa", "3"], "--kappa"),
        (["plan", "--paper", "--max-steps", "0"], "--max-steps"),
        (["plan"], "SCENARIOS.json or --paper"),
    ],
)
def test_bad_command_lines_exit_2(args, words):
    out = apfjax_cli(*args)
    assert out.returncode == 2
    assert words in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_bad_file_exits_2_with_one_line(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"scenarios": [{"name": "x", "start": [0, 0], "goal": [4, 0], "robot_radius": 0.5, "obstacles": [[0.2, 0, 0.5]]}]}))
    out = apfjax_cli("plan", str(path))
    assert out.returncode == 2
    line = out.stderr.strip()
    assert len(line.splitlines()) == 1 and "bad.json" in line and "obstacles[0]" in line and "start" in line
    assert out.stdout == ""
