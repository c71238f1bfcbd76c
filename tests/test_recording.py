"""Rerun recordings read back with rerun.chunk.RrdReader under strict mode."""

import os
import subprocess
import sys
from collections import defaultdict

import numpy as np
import pyarrow.parquet as pq
import pytest

import apfjax
from apfjax import recording
from apfjax.metrics import STATUS_NAMES
from apfjax.sweep.spec import load_sweep

pytestmark = pytest.mark.slow  # subprocesses, sweeps or many compiles: left out of the quick loop (-m "not slow")

rr = pytest.importorskip("rerun")


@pytest.fixture(autouse=True)
def strict():
    rr.set_strict_mode(True)
    yield


def cli(*args, env=None):
    full = {k: v for k, v in os.environ.items() if k != "RERUN"}
    full.update(env or {})
    return subprocess.run([sys.executable, "-m", "apfjax", *args], capture_output=True, text=True, timeout=600, env=full)


def read(path):
    """{entity: [record batches]} of the recording, and its blueprint entries."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    out = defaultdict(list)
    for chunk in reader.store().stream():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return out, reader.blueprints()


def column(batches, name):
    return [b.column(name) for b in batches if name in b.schema.names]


def robot_positions(batches):
    """(T, R, 2) positions of a robot entity, by step."""
    rows = []
    for b in batches:
        if "Points2D:positions" in b.schema.names:
            steps = b.column("step").to_numpy()
            for s, cell in zip(steps, b.column("Points2D:positions")):
                rows.append((int(s), np.array(cell.as_py(), dtype=np.float32)))
    rows.sort(key=lambda x: x[0])
    return np.stack([r for _, r in rows])


def verify(path):
    done = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]


def test_plan_recording(tmp_path):
    out = tmp_path / "plan"
    done = cli("plan", "--paper", "--out", str(out))
    assert done.returncode == 0, done.stderr
    path = out / "trajectories.rrd"
    entities, blueprints = read(path)
    assert blueprints, "no blueprint"
    for name in ("/scenes/s000000", "/scenes/s000002", "/grid/g000000/paths", "/grid/g000000/robot", "/grid/g000000/w2",
                 "/potential/s000000/image", "/potential/s000002/surface", "/legend", "/", "/scenes/s000001/shortest_path"):
        assert name in entities, name
    result = apfjax.rollout(apfjax.paper_cases(), apfjax.Params())
    robot = robot_positions(entities["/grid/g000000/robot"])  # (T, 3, 2)
    T = robot.shape[0]
    assert T == result.steps.max() + 1
    np.testing.assert_array_equal(robot.transpose(1, 0, 2), result.positions[:, :T].astype(np.float32))
    strips = column(entities["/grid/g000000/paths"], "LineStrips2D:strips")[0][0].as_py()
    for i, strip in enumerate(strips):
        np.testing.assert_array_equal(np.array(strip, np.float32), result.positions[i, : result.steps[i] + 1])
    labels = column(entities["/grid/g000000/paths"], "LineStrips2D:labels")[0][0].as_py()
    assert labels[2].startswith("case3 #2: reached")
    # obstacles with their true radii; the goal's tolerance circle is lam * goal_ratio
    half = np.array(column(entities["/scenes/s000002"], "Ellipses2D:half_sizes")[0][0].as_py())
    np.testing.assert_allclose(half, [[0.5, 0.5], [0.2, 0.2]], rtol=1e-6)
    verify(path)


SWEEP = """
name = "rec"
max_steps = 200
dtype = "float64"
[[scenarios]]
generator = "paper"
[[scenarios]]
generator = "trap"
count = 3
seed = 1
[grid]
restore = ["reset", "gradual"]
sigma = [0.5, 2.0]
w2 = [100.0, 300.0]
"""


def test_sweep_recording_matches_results_and_sampling(tmp_path):
    path = tmp_path / "rec.toml"
    path.write_text(SWEEP)
    out = tmp_path / "out"
    done = cli("sweep", str(path), "--out", str(out), "--trajectories", "2", "--quiet")
    assert done.returncode == 0, done.stderr
    entities, blueprints = read(out / "trajectories.rrd")
    assert blueprints
    scenarios = load_sweep(path).load_scenarios()
    table = pq.read_table(out / "results.parquet").to_pydict()
    g = np.array(table["grid_index"])
    s = np.array(table["scenario_index"])
    codes = {n: i for i, n in enumerate(STATUS_NAMES)}
    status = np.array([codes[x] for x in table["status"]])
    chosen = recording.select_runs(g, s, status, 2)
    by_point = defaultdict(list)
    for r in chosen:
        by_point[int(g[r])].append(r)
    assert len(by_point) == 8 and all(len(v) == 2 for v in by_point.values())
    for gp, rows in by_point.items():
        # the sampling rule: failures first
        rest = [r for r in np.flatnonzero(g == gp) if r not in rows]
        worst_left = min((recording.FAILURE_FIRST[status[r]] for r in rest), default=9)
        assert max(recording.FAILURE_FIRST[status[r]] for r in rows) <= worst_left
        key = f"/grid/g{gp:06d}"
        for part in ("paths", "robot", "w2"):
            assert f"{key}/{part}" in entities
        labels = column(entities[f"{key}/paths"], "LineStrips2D:labels")[0][0].as_py()
        strips = column(entities[f"{key}/paths"], "LineStrips2D:strips")[0][0].as_py()
        for label, strip, r in zip(labels, strips, rows):
            name = table["scenario"][r]
            assert label.startswith(f"{name} #{s[r]}: {table['status'][r]}"), label
            assert "differs" not in label  # float64: the replay takes the same decisions
            assert len(strip) == table["steps"][r] + 1
            goal = scenarios.goal[s[r]]
            assert abs(np.hypot(*(np.array(strip[-1]) - goal)) - table["final_distance"][r]) < 1e-5
        for r in rows:
            assert f"/scenes/s{s[r]:06d}" in entities
    # each logged scene carries its shortest free path, as the reference file has it
    reference = apfjax.shortest_paths(scenarios)
    logged = {int(s[r]) for r in chosen}
    for i in logged:
        batches = entities[f"/scenes/s{i:06d}/shortest_path"]
        strip = np.array(column(batches, "LineStrips2D:strips")[0][0].as_py()[0])
        np.testing.assert_array_equal(strip, reference.paths[i].astype(np.float32))
        label = column(batches, "LineStrips2D:labels")[0][0].as_py()[0]
        assert label == f"{scenarios.names[i]} shortest free path: {reference.length[i]:.4g}"
    assert not any(e.endswith("/shortest_path") and int(e.split("/")[2][1:]) not in logged for e in entities)
    heatmaps = [e for e in entities if e.startswith("/heatmaps/")]
    assert len(heatmaps) == 4 * 3 * 2  # 4 metrics x (pooled + 2 sources) x one per restore rule
    verify(out / "trajectories.rrd")


def test_rerun_off_is_reported(tmp_path):
    out = tmp_path / "plan"
    done = cli("plan", "--paper", "--out", str(out), env={"RERUN": "off"})
    assert done.returncode == 0
    assert "RERUN=off" in done.stderr and not (out / "trajectories.rrd").exists()


def test_select_runs_rule():
    g = np.array([0, 0, 0, 0, 1, 1, 1])
    s = np.array([0, 1, 2, 3, 0, 1, 2])
    st = np.array([0, 2, 1, 0, 0, 0, 2])  # reached, timeout, collided, reached | ...
    rows = recording.select_runs(g, s, st, 2)
    assert list(rows) == [1, 2, 4, 6]  # collided + timeout at point 0; timeout + first reached at point 1
    assert list(recording.select_runs(g, s, st, "all")) == list(range(7))
    assert len(recording.select_runs(g, s, st, "none")) == 0
