"""The BARN benchmark worlds: the packaged data agree with the source files kept in
tests/data/barn (parsed here on their own), every world is a valid scene, the loader and the
generator refuse bad input in one line, and ``apfjax scenarios barn`` writes a file that
reads back the same, reference path lengths included."""

import gzip
import hashlib
import json
import math
import xml.etree.ElementTree as ET
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

import apfjax
from apfjax import cli
from apfjax.errors import InputError
from apfjax.generators import check_args, generate
from apfjax.scenarios import Scenarios, load_scenarios, save_scenarios, validate_scenarios
from apfjax.worlds import barn, make_barn

DATA = Path(__file__).resolve().parent / "data" / "barn"
KEPT = (0, 150, 299)
# The git blob ids of the kept files at barn.SOURCE_COMMIT: the test data are those files, unchanged.
BLOBS = {
    "world_0.world": "5ad0cc29b73b30cd80d29cc78c602022177c48bc",
    "world_150.world": "a19d7f03868c2e5e9b8609e4f0d56e749fcaf49f",
    "world_299.world": "321cc9810e9482143602903451897369f0d5b03e",
    "path_0.npy": "504cb30c27f1d38fe0ad4d73968a278f53642d76",
    "path_150.npy": "115ab2405cb53e2ad5e7f6c839e5e9418cd2502a",
    "path_299.npy": "abac427bc61513b30442f91dfbfa4963fec83b5d",
}


def world_bytes(i: int) -> bytes:
    return gzip.decompress((DATA / f"world_{i}.world.gz").read_bytes())


def parse_world(data: bytes) -> np.ndarray:
    """(n, 3) [x, y, r] of a Gazebo world's cylinders, read with ElementTree: each model's
    pose and its collision cylinder's radius, in the file's order."""
    rows = []
    for model in ET.fromstring(data).find("world").findall("model"):
        cylinder = model.find("link/collision/geometry/cylinder")
        if cylinder is None:
            assert model.get("name") == "ground_plane"
            continue
        x, y, *rest = (float(v) for v in model.find("pose").text.split())
        assert rest == [0.0] * 4
        rows.append([x, y, float(cylinder.find("radius").text)])
    return np.array(rows)


def run_py_path(cells: np.ndarray) -> tuple[np.ndarray, float]:
    """The reference path and its length, computed as the challenge's run.py computes them."""
    def convert(x, y):
        RADIUS = 0.075
        r_shift = -RADIUS - (30 * RADIUS * 2)
        c_shift = RADIUS + 5
        return (x * (RADIUS * 2) + r_shift, y * (RADIUS * 2) + c_shift)

    path = [convert(*p) for p in cells]
    path = np.insert(path, 0, (-2.25, 3), axis=0)
    path = np.insert(path, len(path), (-2.25 + 0, 3 + 10), axis=0)
    length = 0
    for p1, p2 in zip(path[:-1], path[1:]):
        length += ((p1[0] - p2[0]) ** 2 + (p1[1] - p2[1]) ** 2) ** 0.5
    return path, float(length)


def test_the_test_data_are_the_source_files_unchanged():
    for name, blob in BLOBS.items():
        data = world_bytes(int(name[6:-6])) if name.endswith(".world") else (DATA / name).read_bytes()
        assert hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest() == blob, name


@pytest.mark.parametrize("i", KEPT)
def test_the_packaged_world_matches_its_file_cylinder_by_cylinder(i):
    expected = parse_world(world_bytes(i))
    got = barn.world(i)
    assert got["name"] == f"barn-{i}" and got["index"] == i
    assert got["obstacles"].dtype == np.float64 and got["obstacles"].shape == expected.shape
    assert np.array_equal(got["obstacles"], expected)  # exactly: the stored grid units give back the poses' doubles
    k = np.round(expected[:, :2] / 0.075).astype(np.int64)  # on the grid of pitch 0.15, half a cell off the origin
    assert (k % 2 == 1).all() and np.array_equal((75 * k) / 1000, expected[:, :2])
    assert (expected[:, 2] == 0.075).all()


@pytest.mark.parametrize("i", KEPT)
def test_the_packaged_path_matches_its_file_point_by_point(i):
    cells = np.load(DATA / f"path_{i}.npy", allow_pickle=False)
    path, length = run_py_path(cells)
    got = barn.world(i)
    assert got["path"].shape == (len(cells) + 2, 2)
    assert np.array_equal(got["path"], path)
    assert got["path"][0].tolist() == list(barn.START) and got["path"][-1].tolist() == list(barn.GOAL)
    assert got["path_length"] == length
    assert math.isclose(length, float(np.hypot(*np.diff(path, axis=0).T).sum()), rel_tol=1e-12)


@pytest.mark.parametrize("i", KEPT)
def test_make_barn_converts_the_kept_files_as_the_package_holds_them(i):
    centres, radii = make_barn.cylinders(world_bytes(i), f"world_{i}.world")
    units = np.array(centres, dtype=np.int64)
    assert (units % 2 == 1).all()
    xy = (75 * units) / 1000
    assert np.array_equal(np.column_stack([xy, radii]), barn.world(i)["obstacles"])
    path, length = make_barn.reference_path(np.load(DATA / f"path_{i}.npy", allow_pickle=False))
    assert np.array_equal(path, barn.world(i)["path"]) and length == barn.world(i)["path_length"]


def test_the_data_file_is_a_package_resource_with_its_source_and_licence():
    folder = resources.files("apfjax.worlds")
    assert folder.joinpath(barn.DATA_FILE).is_file()
    assert len(folder.joinpath(barn.DATA_FILE).read_bytes()) < 500_000
    licence = folder.joinpath("LICENSE-BARN.txt").read_text(encoding="utf-8")
    assert "MIT License" in licence and "Copyright (c) 2022 Zifan Xu" in licence and barn.SOURCE_COMMIT in licence
    assert barn.source() == {"repository": "Daffan/the-barn-challenge", "commit": barn.SOURCE_COMMIT,
                             "files": "jackal_helper/worlds/BARN/world_N.world and jackal_helper/worlds/BARN/path_files/path_N.npy, "
                                      "N = 0 to 299"}
    d = barn._data()
    assert d["start"].tolist() == list(barn.START) == [-2.25, 3.0] and d["goal"].tolist() == list(barn.GOAL) == [-2.25, 13.0]


def test_every_world_is_a_valid_scene():
    records = barn.records()
    assert [r["name"] for r in records] == [f"barn-{i}" for i in range(barn.WORLDS)] and barn.WORLDS == 300
    sc = Scenarios.from_records(records, source="barn")  # refuses a start or goal touching an obstacle
    counts = sc.obstacle_counts
    assert counts.min() == 181 and counts.max() == 365  # cylinders, walls included (each has a collision and a visual shape)
    present = sc.obstacle_mask
    assert (sc.obstacle_radius[present] == barn.OBSTACLE_RADIUS).all() and barn.OBSTACLE_RADIUS == 0.075
    assert (sc.robot_radius == barn.ROBOT_RADIUS).all() and barn.ROBOT_RADIUS == 0.267
    assert math.isclose(math.hypot(0.21, 0.165), barn.ROBOT_RADIUS, abs_tol=1e-3)  # the footprint's circumscribed disc
    assert (sc.start == barn.START).all() and (sc.goal == barn.GOAL).all()
    for i in (0, 150, 299):
        m = present[i]
        for p in (sc.start[i], sc.goal[i]):
            assert (np.hypot(*(sc.obstacle_xy[i][m] - p).T) - sc.obstacle_radius[i][m] - sc.robot_radius[i] > 0).all()
    lengths = np.array([barn.world(i)["path_length"] for i in range(barn.WORLDS)])
    assert np.array_equal(sc.reference_path_length, lengths)
    assert 10.0 <= lengths.min() and lengths.max() < 14.0  # the straight line is 10 long
    k = np.round(sc.obstacle_xy[present] / 0.075).astype(np.int64)
    assert (k % 2 == 1).all() and np.array_equal((75 * k) / 1000, sc.obstacle_xy[present])


def test_the_generator_gives_the_records_and_takes_a_list_of_worlds():
    sc = generate("barn", {"worlds": [299, 0, 150]})
    assert sc.names == ("barn-299", "barn-0", "barn-150")
    assert np.array_equal(sc.reference_path_length, [barn.world(i)["path_length"] for i in (299, 0, 150)])
    assert check_args("barn", {}) == {"worlds": list(range(300)), "robot_radius": 0.267}
    assert check_args("barn", {"worlds": 7, "robot_radius": 0.3}) == {"worlds": [7], "robot_radius": 0.3}
    assert check_args("barn", {"worlds": "all"})["worlds"] == list(range(300))
    assert len(generate("barn", {"worlds": [5], "robot_radius": 2.1})) == 1  # the start's clearance is 2.10


BAD_WORLDS = [[300], [-1], [True], [2.5], [np.float64(3.0)], [0, 0], [], "some", {"a": 1}, [[1]], 3.0]


@pytest.mark.parametrize("worlds", BAD_WORLDS, ids=repr)
def test_bad_worlds_are_refused_in_one_line(worlds):
    for call in (lambda: barn.records(worlds), lambda: check_args("barn", {"worlds": worlds})):
        with pytest.raises(InputError) as info:
            call()
        assert info.value.field == "worlds" and "\n" not in str(info.value), str(info.value)


@pytest.mark.parametrize("i", [300, -1, True, 2.5, "0", None])
def test_a_bad_world_index_is_refused(i):
    with pytest.raises(InputError, match="^world: world indices must be "):
        barn.world(i)


@pytest.mark.parametrize("radius", [0, 0.0, -0.1, math.nan, math.inf, True, "0.3", None])
def test_bad_robot_radii_are_refused_in_one_line(radius):
    for call in (lambda: barn.records([0], radius), lambda: check_args("barn", {"robot_radius": radius})):
        with pytest.raises(InputError) as info:
            call()
        assert info.value.field == "robot_radius" and "\n" not in str(info.value), str(info.value)


def test_a_robot_too_large_for_the_start_is_refused_naming_the_world():
    records = barn.records([3, 4], robot_radius=2.5)  # the records are made; the scenario checks refuse them
    with pytest.raises(InputError) as info:
        Scenarios.from_records(records, source="barn")
    message = str(info.value)
    assert "\n" not in message and "'barn-3'" in message and "start [-2.25, 3.0] touches this obstacle" in message, message
    with pytest.raises(InputError) as info:  # the generator says which argument to change
        generate("barn", {"worlds": [3, 4], "robot_radius": 2.5})
    message = str(info.value)
    assert info.value.field == "robot_radius" and "barn-3" in message and "it must be below 2.101" in message, message


def test_apfjax_scenarios_barn_writes_a_file_that_reads_back_the_same(tmp_path, capsys):
    out = tmp_path / "barn.json"
    assert cli.main(["scenarios", "barn", "--out", str(out)]) == 0
    assert "wrote 300 barn scenarios" in capsys.readouterr().out
    back = load_scenarios(out)
    made = generate("barn")
    assert back.names == made.names
    for f in ("start", "goal", "robot_radius", "obstacle_xy", "obstacle_radius", "obstacle_influence", "obstacle_mask",
              "reference_path_length"):
        assert np.array_equal(getattr(back, f), getattr(made, f)), f
    assert back.to_records() == barn.records()
    first = json.loads(out.read_text())["scenarios"][0]
    assert first["reference_path_length"] == barn.world(0)["path_length"] and first["name"] == "barn-0"
    assert len(first["obstacles"]) == 209 and first["obstacles"][0] == [-0.075, 0.075, 0.075]

    one = tmp_path / "one.json"
    assert cli.main(["scenarios", "barn", "--out", str(one), "--worlds", "150", "--robot-radius", "0.3"]) == 0
    capsys.readouterr()
    assert load_scenarios(one).names == ("barn-150",) and load_scenarios(one).robot_radius.tolist() == [0.3]
    assert cli.main(["scenarios", "barn", "--out", str(one), "--worlds", "300"]) == 2
    assert "--worlds" in capsys.readouterr().err
    assert cli.main(["scenarios", "barn", "--out", str(one), "--robot-radius", "3"]) == 2
    err = capsys.readouterr().err
    assert "--robot-radius" in err and "barn-0" in err and len(err.strip().splitlines()) == 1, err


def test_a_sweep_file_takes_the_barn_generator(tmp_path):
    from apfjax.sweep.spec import load_sweep

    path = tmp_path / "barn.toml"
    path.write_text('name = "barn"\n[[scenarios]]\ngenerator = "barn"\nworlds = [0, 150, 299]\n[grid]\nsigma = [0.5, 1.0]\n')
    spec = load_sweep(path)
    assert spec.sources[0].args == {"worlds": [0, 150, 299], "robot_radius": 0.267} and spec.sources[0].label == "barn"
    sc = spec.sources[0].load(str(path))
    assert sc.names == ("barn-0", "barn-150", "barn-299") and np.isfinite(sc.reference_path_length).all()
    path.write_text('name = "barn"\n[[scenarios]]\ngenerator = "barn"\nseed = 1\n[grid]\nsigma = [0.5, 1.0]\n')
    with pytest.raises(InputError, match=r"scenarios\[0\]\.seed: unknown argument of generator 'barn'"):
        load_sweep(path)


# ----------------------------------------------------------------------------- the reference path length of any scene


def test_the_reference_path_length_is_optional_and_kept_by_every_helper(tmp_path):
    paper = apfjax.paper_cases()
    assert np.isnan(paper.reference_path_length).all() and paper.reference_path_length.shape == (3,)
    assert all("reference_path_length" not in r for r in paper.to_records())  # files without it are written as before
    worlds = generate("barn", {"worlds": [1, 2]})
    both = Scenarios.concatenate([paper, worlds])
    assert np.array_equal(both.reference_path_length[3:], worlds.reference_path_length) and np.isnan(both.reference_path_length[:3]).all()
    assert np.array_equal(both.subset([4, 0]).reference_path_length, [worlds.reference_path_length[1], np.nan], equal_nan=True)
    assert np.array_equal(both.subset(slice(3, 5)).reference_path_length, worlds.reference_path_length)
    assert both.padded(both.capacity + 3).reference_path_length is both.reference_path_length
    assert validate_scenarios(both, "rollout") is both
    save_scenarios(both, tmp_path / "s.json")
    back = load_scenarios(tmp_path / "s.json")
    assert np.array_equal(back.reference_path_length, both.reference_path_length, equal_nan=True)
    assert back.to_records() == both.to_records()
    made = Scenarios(**{f: getattr(paper, f) for f in ("names", "start", "goal", "robot_radius", "obstacle_xy", "obstacle_radius",
                                                        "obstacle_influence", "obstacle_mask")})
    assert np.isnan(made.reference_path_length).all() and validate_scenarios(made, "rollout") is made


@pytest.mark.parametrize("value, why", [(0, "length must be > 0"), (-3.5, "length must be > 0"), ("12", "length must be a number"),
                                        (True, "length must be a number"), (None, "length must be a number"),
                                        (1e400, "length must be finite")])
def test_a_bad_reference_path_length_in_a_file_is_refused(tmp_path, value, why):
    record = {"name": "one", "start": [0, 0], "goal": [5, 0], "robot_radius": 0.5, "obstacles": [], "reference_path_length": value}
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"scenarios": [record]}).replace("Infinity", "1e400"))
    with pytest.raises(InputError) as info:
        load_scenarios(path)
    assert f"scenario 'one' (#0): reference_path_length: {why}" in str(info.value), str(info.value)


@pytest.mark.parametrize("value", [0.0, -1.0, math.inf])
def test_a_bad_reference_path_length_in_python_is_refused(value):
    paper = apfjax.paper_cases()
    bad = Scenarios(**{**{f: getattr(paper, f) for f in ("names", "start", "goal", "robot_radius", "obstacle_xy", "obstacle_radius",
                                                           "obstacle_influence", "obstacle_mask")},
                       "reference_path_length": np.array([np.nan, value, 10.0])})
    with pytest.raises(InputError, match=r"rollout: scenarios: scenario 'case2' \(#1\): reference_path_length: must be finite and > 0"):
        validate_scenarios(bad, "rollout")
    with pytest.raises(InputError, match=r"reference_path_length must have shape \(3,\)"):
        validate_scenarios(Scenarios(**{**bad.__dict__, "reference_path_length": np.ones(2)}), "rollout")


def test_the_bundled_barn_sweep_is_the_one_its_page_describes():
    from apfjax.sweep.bundled import bundled_sweep
    from apfjax.sweep.spec import load_sweep

    spec = load_sweep(bundled_sweep("barn"))
    assert spec.grid_size == 24 and [b.size for b in spec.blocks] == [9, 9, 6]
    assert [s.generator for s in spec.sources] == ["barn"] and spec.sources[0].args["worlds"] == list(range(300))
    assert spec.params["speed"] == 0.5 and spec.params["time_limit"] == 100.0 and spec.params["lam"] == 0.1
    assert "mean_barn_score" in spec.heatmap_metrics
