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


def views(path):
    """{view name: (class, origin, query expressions)} of the recording's blueprint."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    parts = defaultdict(dict)
    for chunk in reader.store(store=reader.blueprints()[0]).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.startswith(("ViewBlueprint:", "ViewContents:")):
                view = chunk.entity_path.split("/")[2]
                parts[view][name.split(":", 1)[1]] = batch.column(name).to_pylist()[-1]
    return {p["display_name"][0]: (p["class_identifier"][0], p.get("space_origin", ["/"])[0], p.get("query", []))
            for p in parts.values() if "display_name" in p}


def shown(queries, origin, entity):
    """Whether a view with these query expressions shows ``entity``, by Rerun's documented
    rule: a path, or a path ending in "/**" for its subtree (no other wildcard); the most
    specific matching rule wins, the last of equal specificity; no match, not shown."""
    best = None
    for q in queries:
        q = q.strip().replace("$origin", origin.rstrip("/") or "")
        sign, rule = (q[0], q[1:].strip()) if q[:1] in "+-" else ("+", q)
        assert "*" not in rule.removesuffix("/**"), f"unsupported wildcard in {q!r}"
        subtree = rule.endswith("/**")
        base = rule.removesuffix("/**") or "/"
        hit = entity == base or (subtree and (base == "/" or entity.startswith(base + "/")))
        if hit:
            rank = (len(base.strip("/").split("/")) if base != "/" else 0, not subtree)
            if best is None or rank >= best[0]:
                best = (rank, sign)
    return best is not None and best[1] == "+"


def check_views(path, entities):
    """The scene view shows every scene, path and robot; the w2 view every w2 series."""
    layout = views(path)
    scene = next(v for name, v in layout.items() if "every logged scene" in name)
    w2 = layout["w2cur over steps"]
    assert scene[0] == "2D" and w2[0] == "TimeSeries"
    drawn = [e for e in entities if e.startswith("/scenes/") or e.endswith(("/paths", "/robot"))]
    series = [e for e in entities if e.startswith("/grid/") and e.endswith("/w2")]
    assert drawn and series
    for e in drawn:
        assert shown(scene[2], scene[1], e), (e, scene)
    for e in series:
        assert shown(w2[2], w2[1], e), (e, w2)


def test_shown_follows_the_documented_rule():
    assert shown(["+ /world/**", "- /world", "- /world/car/**", "+ /world/car/driver"], "/", "/world/car/driver")
    assert not shown(["+ /world/**", "- /world", "- /world/car/**", "+ /world/car/driver"], "/", "/world/car/hood")
    assert not shown(["+ /world/**", "- /world"], "/", "/world")
    assert shown(["+ /world/**", "- /world"], "/", "/world/house")
    assert shown(["$origin/**"], "/grid", "/grid/g000001/w2") and not shown(["$origin/**"], "/grid", "/scenes/s000000")
    with pytest.raises(AssertionError, match="unsupported wildcard"):
        shown(["+ /grid/**/w2"], "/", "/grid/g000000/w2")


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


def _shifts(entities, scenarios, indices) -> dict:
    """{scene: (2,) its shift on the contact sheet}: where its start is drawn, less where it
    is (the shifts are whole units, so this recovers them exactly)."""
    out = {}
    for i in indices:
        drawn = np.array(column(entities[f"/scenes/s{int(i):06d}"], "Points2D:positions")[0][0].as_py()[0], float)
        shift = np.round(drawn - scenarios.start[int(i)])
        assert np.allclose(drawn - scenarios.start[int(i)], shift, atol=1e-3)
        out[int(i)] = shift
    return out


def _inside(points, frame):
    points = np.asarray(points, float).reshape(-1, 2)
    return bool(np.all(points >= frame[0] - 1e-4) and np.all(points <= frame[1] + 1e-4))


def check_tiles(entities, indices):
    """{scene index: frame (2, 2)}, read back; the frames are pairwise disjoint and each
    scene's obstacles (circles), start, goal and shortest path lie inside its own."""
    frames = {}
    for i in indices:
        key = f"/scenes/s{int(i):06d}"
        centre = np.array(column(entities[f"{key}/frame"], "Boxes2D:centers")[0][0].as_py()[0], float)
        half = np.array(column(entities[f"{key}/frame"], "Boxes2D:half_sizes")[0][0].as_py()[0], float)
        frame = np.stack([centre - half, centre + half])
        frames[int(i)] = frame
        ring = np.array(column(entities[key], "LineStrips2D:strips")[0][0].as_py()[0], float)  # the goal's tolerance circle
        assert _inside(ring, frame), (i, frame)
        c = np.array(column(entities[f"{key}/obstacles"], "Points2D:positions")[0][0].as_py(), float).reshape(-1, 2)
        r = np.array(column(entities[f"{key}/obstacles"], "Points2D:radii")[0][0].as_py(), float).reshape(-1, 1)
        assert _inside(c - r, frame) and _inside(c + r, frame), (i, frame)
        assert _inside(column(entities[key], "Points2D:positions")[0][0].as_py(), frame)
        if f"{key}/shortest_path" in entities:
            assert _inside(column(entities[f"{key}/shortest_path"], "LineStrips2D:strips")[0][0].as_py()[0], frame)
    boxes = list(frames.values())
    for a in range(len(boxes)):
        for b in range(a + 1, len(boxes)):
            apart = np.any(boxes[a][1] < boxes[b][0]) or np.any(boxes[b][1] < boxes[a][0])
            assert apart, (boxes[a], boxes[b])
    return frames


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
    frames = check_tiles(entities, range(3))  # each scene on its own tile of the contact sheet
    shift = np.stack(list(_shifts(entities, apfjax.paper_cases(), range(3)).values()))
    robot = robot_positions(entities["/grid/g000000/robot"])  # (T, 3, 2)
    T = robot.shape[0]
    assert T == result.steps.max() + 1
    np.testing.assert_array_equal(robot.transpose(1, 0, 2), (result.positions[:, :T] + shift[:, None].astype(np.float32)))
    strips = column(entities["/grid/g000000/paths"], "LineStrips2D:strips")[0][0].as_py()
    for i, strip in enumerate(strips):
        np.testing.assert_array_equal(np.array(strip, np.float32), result.positions[i, : result.steps[i] + 1] + shift[i].astype(np.float32))
        assert _inside(np.array(strip), frames[i])
    frame_labels = {i: column(entities[f"/scenes/s{i:06d}/frame"], "Boxes2D:labels")[0][0].as_py()[0] for i in range(3)}
    assert frame_labels[2] == "case3 #2: 1 reached", frame_labels
    points = column(entities["/scenes/s000002"], "Points2D:labels")[0][0].as_py()
    start = apfjax.paper_cases().start[2]
    assert points[0] == f"case3 start ({start[0]:.4g}, {start[1]:.4g}), drawn shifted by ({shift[2][0]:+.4g}, {shift[2][1]:+.4g})"
    labels = column(entities["/grid/g000000/paths"], "LineStrips2D:labels")[0][0].as_py()
    assert labels[2].startswith("case3 #2: reached")
    # obstacles as discs of their true radii, drawn under the paths; the goal's tolerance circle is lam * goal_ratio
    obstacles = entities["/scenes/s000002/obstacles"]
    np.testing.assert_allclose(column(obstacles, "Points2D:radii")[0][0].as_py(), [0.5], rtol=1e-6)
    np.testing.assert_allclose(np.array(column(obstacles, "Points2D:positions")[0][0].as_py()) - shift[2],
                               apfjax.paper_cases().obstacle_xy[2][apfjax.paper_cases().obstacle_mask[2]], rtol=1e-6)
    assert column(obstacles, "Points2D:draw_order")[0][0].as_py() == [recording.OBSTACLE_DRAW_ORDER] and recording.OBSTACLE_DRAW_ORDER < 10
    ring = np.array(column(entities["/scenes/s000002"], "LineStrips2D:strips")[0][0].as_py()[0])
    goal = np.array(column(entities["/scenes/s000002"], "Points2D:positions")[0][0].as_py()[1])
    assert len(ring) == recording.RING_SEGMENTS + 1 and np.array_equal(ring[0], ring[-1])
    np.testing.assert_allclose(np.hypot(*(ring - goal).T), 0.2, rtol=1e-5)
    check_views(path, entities)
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
    check_views(out / "trajectories.rrd", entities)
    scenarios = load_sweep(path).load_scenarios()
    logged_scenes = sorted(int(e.split("/")[2][1:]) for e in entities if e.endswith("/frame"))
    frames = check_tiles(entities, logged_scenes)
    shift = _shifts(entities, scenarios, logged_scenes)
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
        # robots carry no outcome label (a trap's robots end in one place: labels would stack)
        assert column(entities[f"{key}/robot"], "Points2D:show_labels")[0][0].as_py() == [False]
        labels = column(entities[f"{key}/paths"], "LineStrips2D:labels")[0][0].as_py()
        strips = column(entities[f"{key}/paths"], "LineStrips2D:strips")[0][0].as_py()
        for label, strip, r in zip(labels, strips, rows):
            name = table["scenario"][r]
            assert label.startswith(f"{name} #{s[r]}: {table['status'][r]}"), label
            assert "differs" not in label  # float64: the replay takes the same decisions
            assert len(strip) == table["steps"][r] + 1
            assert _inside(strip, frames[int(s[r])])  # every path on its scene's tile
            goal = scenarios.goal[s[r]] + shift[int(s[r])]
            assert abs(np.hypot(*(np.array(strip[-1]) - goal)) - table["final_distance"][r]) < 1e-5
        for r in rows:
            assert f"/scenes/s{s[r]:06d}" in entities
    # each logged scene carries its shortest free path, as the reference file has it
    reference = apfjax.shortest_paths(scenarios)
    logged = {int(s[r]) for r in chosen}
    for i in logged:
        batches = entities[f"/scenes/s{i:06d}/shortest_path"]
        strip = np.array(column(batches, "LineStrips2D:strips")[0][0].as_py()[0])
        np.testing.assert_array_equal(strip, (reference.paths[i] + shift[i]).astype(np.float32))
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


@pytest.mark.parametrize("n, shown", [(3, True), (recording.SHOWN_LABELS, True), (recording.SHOWN_LABELS + 1, False)])
def test_frame_labels_show_on_a_small_sheet_and_on_hover_on_a_large_one(tmp_path, n, shown):
    """A tile's caption is drawn beside it while the sheet is small; past SHOWN_LABELS
    tiles the captions would overlap, and the viewer shows them on hover only."""
    scenarios = apfjax.Scenarios.from_records([{"name": f"s{k}", "start": [0.0, 0.0], "goal": [5.0, 0.0], "robot_radius": 0.2,
                                                "obstacles": [[2.5, 0.5, 0.3]]} for k in range(n)])
    path = tmp_path / "sheet.rrd"
    with recording.Recorder(path) as rec:
        rec.lay_out(scenarios, {k: [0] for k in range(n)})
        for k in range(n):
            rec.scene(scenarios, k, 0.1)
        rec.close("sheet")
    entities, _ = read(path)
    for k in range(n):
        frame = entities[f"/scenes/s{k:06d}/frame"]
        assert column(frame, "Boxes2D:show_labels")[0][0].as_py() == [shown]
        assert column(frame, "Boxes2D:labels")[0][0].as_py() == [f"s{k} #{k}: 1 reached"]
    check_tiles(entities, range(n))
