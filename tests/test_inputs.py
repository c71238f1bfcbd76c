"""Bad scenario files and bad parameters: one clear error naming the file and the field."""

import json

import pytest

import apfjax

GOOD = {"name": "ok", "start": [0, 0], "goal": [5, 0], "robot_radius": 0.5, "obstacles": [[2.5, 2, 0.5]]}


def _write(tmp_path, payload, raw=None):
    path = tmp_path / "bad.json"
    path.write_text(raw if raw is not None else json.dumps(payload))
    return path


BAD_SCENARIOS = [
    ({**GOOD, "start": [2.2, 2.0]}, "obstacles[0]", "start"),  # start touches the obstacle
    ({**GOOD, "goal": [2.5, 1.2]}, "obstacles[0]", "goal"),
    ({**GOOD, "robot_radius": -1}, "robot_radius", ">= 0"),
    ({**GOOD, "obstacles": [[2.5, 2, -0.5]]}, "obstacles[0][2]", ">= 0"),
    ({**GOOD, "obstacles": [[2.5, 2, 0.5, 0]]}, "obstacles[0][3]", "> 0"),
    ({**GOOD, "obstacles": [[2.5, 2]]}, "obstacles[0]", "[x, y, r]"),
    ({k: v for k, v in GOOD.items() if k != "goal"}, "goal", "missing"),
    ({**GOOD, "colour": "red"}, "colour", "unknown"),
    ({**GOOD, "start": [0, "a"]}, "start[1]", "number"),
    ({**GOOD, "start": [0, 0, 0]}, "start", "[x, y]"),
    ({**GOOD, "goal": [0, 0]}, "goal", "coincide"),
    ({**GOOD, "start": [0, True]}, "start[1]", "number"),
]


@pytest.mark.parametrize("record,field,words", BAD_SCENARIOS)
def test_bad_scenario_names_file_scenario_and_field(tmp_path, record, field, words):
    path = _write(tmp_path, {"scenarios": [GOOD, record]})
    with pytest.raises(apfjax.InputError) as info:
        apfjax.load_scenarios(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg and "#1" in msg and field in msg and words in msg, msg


@pytest.mark.parametrize(
    "raw,words",
    [
        ('{"scenarios": [{"start": [NaN, 0], "goal": [1, 1], "robot_radius": 1, "obstacles": []}]}', "non-finite"),
        ('{"scenarios": [{"start": [1e999, 0], "goal": [1, 1], "robot_radius": 1, "obstacles": []}]}', "finite"),
        ('{"scenarios": [', "not valid JSON"),
        ('[]', "JSON object"),
        ('{"scenarios": []}', "no scenarios"),
        ('{}', "missing key"),
        ('{"scenarios": [], "extra": 1}', "unknown key"),
    ],
)
def test_malformed_files(tmp_path, raw, words):
    path = _write(tmp_path, None, raw=raw)
    with pytest.raises(apfjax.InputError, match=words) as info:
        apfjax.load_scenarios(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(apfjax.InputError, match="no such scenario file"):
        apfjax.load_scenarios(tmp_path / "nope.json")


def test_round_trip(tmp_path, random_scenarios):
    path = tmp_path / "s.json"
    apfjax.save_scenarios(random_scenarios, path)
    back = apfjax.load_scenarios(path)
    assert back.names == random_scenarios.names
    for f in ("start", "goal", "robot_radius", "obstacle_xy", "obstacle_radius", "obstacle_influence", "obstacle_mask"):
        assert (getattr(back, f) == getattr(random_scenarios, f)).all(), f


@pytest.mark.parametrize(
    "change,field",
    [
        (dict(sigma=0.0), "sigma"),
        (dict(lam=-0.1), "lam"),
        (dict(kappa=1.5), "kappa"),
        (dict(kappa=0.0), "kappa"),
        (dict(w2=float("nan")), "w2"),
        (dict(w2_floor_ratio=2.0), "w2_floor_ratio"),
        (dict(restore="sometimes"), "restore"),
        (dict(variant="magnetic"), "variant"),
        (dict(K=2), "K"),
        (dict(sigma=[0.5, 1.0], w2=[1.0, 2.0, 3.0]), "different lengths"),
        (dict(sigma=[]), "sigma"),
        (dict(sigma="wide"), "sigma"),
    ],
)
def test_bad_params(change, field):
    import numpy as np

    change = {k: (np.asarray(v) if isinstance(v, list) else v) for k, v in change.items()}
    with pytest.raises(apfjax.InputError, match=field):
        apfjax.Params(**change).validate()
