"""--executor ray against a local Ray instance (started by the command, one worker per
core): the same tables and heatmaps as the local executor, through worker deaths and
driver interrupts."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

pytest.importorskip("ray")

from tests.helpers import SMALL as SWEEP  # noqa: E402  (the same small sweep as the local tests)
from tests.helpers import tables_equal  # noqa: E402

pytestmark = pytest.mark.slow  # subprocesses, sweeps or many compiles: left out of the quick loop (-m "not slow")

CHUNK = "16"


def sweep_args(path, out, *extra):
    return [sys.executable, "-m", "apfjax", "sweep", str(path), "--out", str(out), "--chunk-size", CHUNK,
            "--trajectories", "none", *extra]


def start_ray_sweep(path, out):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RAY_USAGE_STATS_ENABLED": "0"}
    return subprocess.Popen(sweep_args(path, out, "--executor", "ray", "--quiet"), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run(*args):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RAY_USAGE_STATS_ENABLED": "0"}
    return subprocess.run(list(args), capture_output=True, text=True, timeout=600, env=env)


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ray")
    path = folder / "ray.toml"
    path.write_text(SWEEP)
    local = folder / "local"
    done = run(*sweep_args(path, local, "--quiet"))
    assert done.returncode == 0, done.stderr
    return path, local


def same_outputs(a, b):
    assert tables_equal(pq.read_table(a / "results.parquet"), pq.read_table(b / "results.parquet"))
    assert (a / "summary.csv").read_text() == (b / "summary.csv").read_text()
    from matplotlib.image import imread

    names = sorted(p.name for p in (a / "heatmaps").glob("*.png"))
    assert names == sorted(p.name for p in (b / "heatmaps").glob("*.png")) and names
    for n in names:
        assert np.array_equal(imread(a / "heatmaps" / n), imread(b / "heatmaps" / n)), n


def wait_for_chunks(manifest, count, proc, limit=300):
    deadline = time.time() + limit
    while time.time() < deadline and proc.poll() is None:
        try:
            if len(json.loads(manifest.read_text())["chunks"]["done"]) >= count:
                return True
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.1)
    return False


def test_ray_equals_local(sweep_file, tmp_path):
    path, local = sweep_file
    out = tmp_path / "ray"
    done = run(*sweep_args(path, out, "--executor", "ray"))
    assert done.returncode == 0, done.stderr[-3000:]
    same_outputs(local, out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["execution"]["executor"] == "ray" and manifest["execution"]["nodes"]
    assert "ray node" in done.stdout


def _worker_pids():
    found = subprocess.run(["pgrep", "-f", "ray::_ray_chunk"], capture_output=True, text=True).stdout.split()
    return [int(p) for p in found]


def test_killed_worker_loses_and_duplicates_nothing(sweep_file, tmp_path):
    path, local = sweep_file
    out = tmp_path / "ray"
    proc = start_ray_sweep(path, out)
    assert wait_for_chunks(out / "manifest.json", 2, proc)
    killed = 0
    deadline = time.time() + 120
    while not killed and time.time() < deadline and proc.poll() is None:
        for pid in _worker_pids():
            try:
                os.kill(pid, signal.SIGKILL)
                killed += 1
                break
            except ProcessLookupError:
                pass
        time.sleep(0.05)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    assert killed == 1
    same_outputs(local, out)


def test_interrupted_driver_resumes(sweep_file, tmp_path):
    path, local = sweep_file
    out = tmp_path / "ray"
    proc = start_ray_sweep(path, out)
    assert wait_for_chunks(out / "manifest.json", 2, proc)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=300)
    state = json.loads((out / "manifest.json").read_text())
    if state["complete"]:
        pytest.skip("the sweep finished before the interrupt landed")
    assert proc.returncode == 130 and "--resume" in stderr
    done = run(*sweep_args(path, out, "--executor", "ray", "--resume"))
    assert done.returncode == 0, done.stderr[-3000:]
    same_outputs(local, out)


def test_address_without_ray_executor_is_refused(sweep_file, tmp_path):
    path, _ = sweep_file
    done = run(*sweep_args(path, tmp_path / "x", "--address", "auto"))
    assert done.returncode == 2 and "--address" in done.stderr and not (tmp_path / "x").exists()


# 23 scenarios in chunks of 23 runs: 7 of a chunk's 23 lanes lie past the last multiple of
# 8, where XLA's vectorised loops run their scalar remainder. The local executor (one CPU
# device per core) runs the sharded program, whose devices never put a run there; a
# one-device program does, and rounds those runs differently in float32. Ray workers that
# kept JAX's default single device differed here in 34 path_ratio and 12 final_distance
# values of 414 (by 1 or 2 ulp) on a 2-core machine.
TAILS = """
name = "tails"
max_steps = 200
[[scenarios]]
generator = "random"
count = 23
seed = 1
obstacles = [3, 10]
arena = [0, 0, 14, 14]
min_distance = 7.0
[grid]
sigma = [0.5, 1.0, 2.0]
w2 = {start = 50, stop = 800, num = 3, scale = "log"}
lam = [0.2, 0.3]
"""


def test_ray_equals_local_bit_for_bit_in_float32(tmp_path):
    path = tmp_path / "tails.toml"
    path.write_text(TAILS)

    def args(out, *extra):
        return [sys.executable, "-m", "apfjax", "sweep", str(path), "--out", str(out), "--chunk-size", "23",
                "--trajectories", "none", "--quiet", *extra]

    done = run(*args(tmp_path / "local"))
    assert done.returncode == 0, done.stderr[-3000:]
    done = run(*args(tmp_path / "ray", "--executor", "ray"))
    assert done.returncode == 0, done.stderr[-3000:]
    same_outputs(tmp_path / "local", tmp_path / "ray")
    local_devices = len(json.loads((tmp_path / "local" / "manifest.json").read_text())["devices"])
    execution = json.loads((tmp_path / "ray" / "manifest.json").read_text())["execution"]
    assert execution["worker_cpu_devices"] == local_devices
    assert all(node["devices"] == [f"{local_devices} cpu"] for node in execution["nodes"].values())
