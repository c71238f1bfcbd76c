"""The Python API checks its arguments as the scenario file reader and the command line
do: ``apfjax.rollout`` and ``apfjax.shortest_paths`` refuse bad scenarios, parameters and
options with one :class:`InputError` naming the call and the argument, and ``rollout``
sizes its work before compiling or allocating anything. Valid input runs as before."""

import dataclasses
import json
import math
import time
import tracemalloc

import numpy as np
import pytest

import apfjax
from apfjax import rollouts
from apfjax.errors import InputError
from apfjax.limits import Limits
from apfjax.scenarios import validate_scenarios

PAPER = apfjax.paper_cases()  # case1: one obstacle, case2: two, case3: one (influence 4/3); capacity 2


def _with(field, index, value, base=PAPER):
    """``base`` with ``getattr(base, field)[index] = value`` (a copy)."""
    arr = np.array(getattr(base, field))
    arr[index] = value
    return dataclasses.replace(base, **{field: arr})


BAD_SCENARIOS = [  # (scenarios, what the message holds after "CALL: scenarios: ")
    (_with("start", (0, 0), np.nan), "scenario 'case1' (#0): start[0]: coordinate must be finite, got nan"),
    (_with("goal", (2, 1), np.inf), "scenario 'case3' (#2): goal[1]: coordinate must be finite, got inf"),
    (_with("obstacle_xy", (1, 1, 0), np.nan), "scenario 'case2' (#1): obstacles[1][0]: x must be finite, got nan"),
    (_with("obstacle_radius", (1, 1), np.nan), "scenario 'case2' (#1): obstacles[1][2]: radius must be finite, got nan"),
    (_with("obstacle_radius", (1, 1), -1.0), "scenario 'case2' (#1): obstacles[1][2]: radius must be >= 0, got -1"),
    (_with("robot_radius", 0, -0.5), "scenario 'case1' (#0): robot_radius: must be >= 0, got -0.5"),
    (_with("robot_radius", 0, np.nan), "scenario 'case1' (#0): robot_radius: radius must be finite"),
    (_with("obstacle_influence", (2, 0), 0.0), "scenario 'case3' (#2): obstacles[0][3]: influence must be > 0, got 0"),
    (_with("obstacle_influence", (2, 0), -2.0), "obstacles[0][3]: influence must be > 0, got -2"),
    (_with("obstacle_influence", (2, 0), np.inf), "obstacles[0][3]: influence must be finite, got inf"),
    (_with("start", 0, [9.0, 6.2]), "scenario 'case1' (#0): obstacles[0]: start [9.0, 6.2] touches this obstacle"),
    (_with("goal", 1, [9.0, 4.0]), "scenario 'case2' (#1): obstacles[0]: goal [9.0, 4.0] touches this obstacle"),
    (_with("goal", 0, [2.0, 6.0]), "scenario 'case1' (#0): goal: start and goal coincide"),
    (_with("obstacle_xy", (0, 1, 1), np.nan), "obstacles[1][1]: y must be finite, got nan (a padded slot"),
    (dataclasses.replace(PAPER, start=np.zeros((3, 3))), "start must have shape (3, 2)"),
    (dataclasses.replace(PAPER, obstacle_radius=np.zeros((3, 5))), "obstacle_radius must have shape (3, 2)"),
    (dataclasses.replace(PAPER, names=("a", "b")), "obstacle_mask must have shape (S, M) with S = 2"),
    (dataclasses.replace(PAPER, obstacle_mask=PAPER.obstacle_mask.astype(int)), "obstacle_mask must be a bool array"),
    (dataclasses.replace(PAPER, start=[["2", 6], [2, 6], [2, 6]]), "start must be an array of real numbers"),
    (dataclasses.replace(PAPER, names=(), start=np.zeros((0, 2))), "holds no scenarios"),
    (dataclasses.replace(PAPER, names=(1, 2, 3)), "names must be a tuple of strings"),
    (PAPER.to_records(), "got a list of scenario dicts: pass apfjax.Scenarios.from_records(...)"),
    (PAPER.to_records()[0], "got a scenario dict: pass apfjax.Scenarios.from_records([...])"),
    ("scenarios.json", "got a file name: pass apfjax.load_scenarios(path)"),
    (np.zeros((3, 2)), "got ndarray; build one with Scenarios.from_records(records)"),
]


def _refused(call, *args, **kw) -> str:
    with pytest.raises(InputError) as info:
        call(*args, **kw)
    assert isinstance(info.value, ValueError)
    message = str(info.value)
    assert "\n" not in message and len(message) < 600, message
    return message


@pytest.mark.parametrize("scenarios,words", BAD_SCENARIOS, ids=range(len(BAD_SCENARIOS)))
def test_bad_scenarios_are_refused_by_rollout_and_the_reference(scenarios, words):
    for call, name in ((apfjax.rollout, "rollout"), (apfjax.shortest_paths, "shortest_paths")):
        message = _refused(call, scenarios)
        assert message.startswith(f"{name}: scenarios: ") and words in message, message


def test_the_api_words_a_bad_scenario_as_the_file_reader_does(tmp_path):
    """One copy of the checks: the same bad value gives the same ``scenario: field: what``."""
    records = PAPER.to_records()
    records[1]["obstacles"][1][2] = -1.0
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"scenarios": records}))
    from_file = _refused(apfjax.load_scenarios, path)
    from_api = _refused(apfjax.rollout, _with("obstacle_radius", (1, 1), -1.0))
    assert from_file == f"{path}: scenario 'case2' (#1): obstacles[1][2]: radius must be >= 0, got -1"
    assert from_api.removeprefix("rollout: scenarios: ") == from_file.removeprefix(f"{path}: ")


def test_touching_is_decided_as_the_file_reader_always_did():
    """np.hypot and math.hypot differ in the last bit now and then; on the boundary the
    vectorised check must decide as the per-obstacle math.hypot rule of the file reader."""
    rng = np.random.default_rng(3)
    d = rng.uniform(0.3, 3.0, size=(20_000, 2))
    differ = [(float(x), float(y)) for x, y in d if float(np.hypot(x, y)) != math.hypot(x, y)][:20]
    assert len(differ) == 20  # about 0.6% of pairs
    for dx, dy in differ:
        r = min(float(np.hypot(dx, dy)), math.hypot(dx, dy))  # clearance 0 by one rule, one ulp by the other
        record = {"start": [0.0, 0.0], "goal": [50.0, 50.0], "robot_radius": 0.0, "obstacles": [[-dx, -dy, r]]}
        touches = math.hypot(0.0 - (-dx), 0.0 - (-dy)) - r - 0.0 <= 0
        if touches:
            with pytest.raises(InputError, match="start .* touches this obstacle"):
                apfjax.Scenarios.from_records([record])
        else:
            scenes = apfjax.Scenarios.from_records([record])
            assert validate_scenarios(scenes, "rollout") is scenes


def test_padding_may_hold_any_finite_value():
    padded = PAPER.padded(4)
    xy = padded.obstacle_xy.copy()
    xy[:, 2:] = padded.start[:, None]  # a padded obstacle right on the start: masked, so allowed
    radius = padded.obstacle_radius.copy()
    radius[:, 2:] = -3.0
    garbage = dataclasses.replace(padded, obstacle_xy=xy, obstacle_radius=radius)
    assert validate_scenarios(garbage, "rollout") is garbage


BAD_ARGUMENTS = [  # (keyword arguments of rollout, "rollout: FIELD: " and what follows)
    (dict(max_steps=2.7), "max_steps: must be an integer >= 1", "got 2.7"),
    (dict(max_steps=True), "max_steps: must be an integer >= 1", "got True"),
    (dict(max_steps=0), "max_steps: must be an integer >= 1", "got 0"),
    (dict(max_steps=-5), "max_steps: must be an integer >= 1", "got -5"),
    (dict(max_steps="100"), "max_steps: must be an integer >= 1", "got '100'"),
    (dict(max_steps=np.float64(3.0)), "max_steps: must be an integer >= 1", "3.0"),
    (dict(max_steps=10**9), "max_steps: 1,000,000,000 steps is outside [1, 1,000,000]", ""),
    (dict(params=apfjax.Params(lam=1e-7), dtype="float64"), "max_steps: ", "the largest step budget"),
    (dict(params={"sigma": 1.0}), "params: must be apfjax.Params, got dict", "Params(**values)"),
    (dict(params=apfjax.Params(sigma=float("nan"))), "params.sigma: must be finite", ""),
    (dict(params=apfjax.Params(kappa=1.5)), "params.kappa: must be in (0, 1]", "got 1.5"),
    (dict(params=apfjax.Params(K=2)), "params.K: must be an integer", ""),
    (dict(params=apfjax.Params(sigma=np.ones(2), w2=np.ones(3))), "params: grid-shaped fields have different lengths", ""),
    (dict(params=apfjax.Params(w2=np.array([300.0, 1e300]))), "params.w2: 1e+300 is beyond what float32", "float64"),
    (dict(dtype="float16"), "dtype: must be 'float32' or 'float64'", "'float16'"),
    (dict(trajectories="all"), "trajectories: must be True or False", "'all'"),
    (dict(trajectories=None), "trajectories: must be True or False", "None"),
    (dict(cull=-1), "cull: must be 'auto', 0 (never) or a positive", "-1"),
    (dict(cull="never"), "cull: must be 'auto'", "'never'"),
    (dict(cull=True), "cull: must be 'auto'", "True"),
    (dict(limits={"runs": 10}), "limits: must be apfjax.limits.Limits", "dict"),
]


@pytest.mark.parametrize("kw,head,words", BAD_ARGUMENTS, ids=range(len(BAD_ARGUMENTS)))
def test_bad_arguments_name_the_argument(kw, head, words):
    message = _refused(apfjax.rollout, PAPER, **kw)
    assert message.startswith(f"rollout: {head}") and words in message, message


class Started(Exception):
    """Raised by the stand-in planner: the checks let the call through to the work."""


def _planner_calls(monkeypatch) -> list:
    """Stand in for the compiled planner: each call is recorded (the batch, the keyword
    arguments) and stopped with :class:`Started`, so that no test here compiles for it."""
    calls = []

    def planner(batch, params, *args, **kw):
        calls.append((batch, params, kw))
        raise Started

    from apfjax import kernels

    monkeypatch.setattr(rollouts, "simulate_batch_jit", planner)
    monkeypatch.setattr(kernels, "simulate_queue_jit", planner)  # metrics only, from rollouts.QUEUE_RUNS runs
    monkeypatch.setattr(kernels, "simulate_queue_sharded_jit", planner)
    return calls


def test_checks_come_before_the_work_and_accept_numpy_scalars(monkeypatch):
    calls = _planner_calls(monkeypatch)
    for kw, _, _ in BAD_ARGUMENTS:
        with pytest.raises(InputError):
            apfjax.rollout(PAPER, **kw)
    for bad, _ in BAD_SCENARIOS:
        with pytest.raises(InputError):
            apfjax.rollout(bad)
    assert calls == []
    with pytest.raises(Started):
        apfjax.rollout(PAPER, max_steps=np.int64(5), dtype=np.float64, trajectories=np.bool_(False), cull=np.int32(0))
    (batch, params, kw), = calls
    assert kw["max_steps"] == 5 and type(kw["max_steps"]) is int and kw["trajectories"] is False and kw["cull"] == 0
    assert batch.start.dtype == np.float64 and params.sigma.dtype == np.float64


def _no_work(monkeypatch):
    """Fail the test if rollout compiles, runs or casts anything (the work's allocations)."""
    def forbidden(*args, **kwargs):
        raise AssertionError("rollout started the work of an input it should have refused")

    monkeypatch.setattr(rollouts, "simulate_batch_jit", forbidden)
    monkeypatch.setattr(apfjax.Params, "as_arrays", forbidden)
    monkeypatch.setattr(apfjax.Scenarios, "batch", forbidden)


@pytest.mark.parametrize(
    "limits,trajectories,words",
    [
        (Limits(), True, "rollout: params: the grid has 10,000,000 points, above the limit 100,000"),
        (Limits(grid_points=None), True, "rollout: trajectories: keeping 30,000,000 trajectories of 600 steps needs 275,116 MB, "
                                         "above the limit 2,048 MB; pass trajectories=False"),
        (Limits(grid_points=None), False, "rollout: params: rolling out 10,000,000 grid points x 3 scenarios at once needs "
                                          "about 63,"),
        (Limits(grid_points=None, runs=1_000_000), False, "rollout: params: the rollout has 30,000,000 runs, above the limit"),
    ],
)
def test_a_ten_million_point_grid_is_refused_at_once(monkeypatch, limits, trajectories, words):
    """The attack that grew past 5.5 GB: refused in well under a second, allocating next
    to nothing beside the grid itself (80 MB)."""
    params = apfjax.Params(sigma=np.linspace(0.5, 2.0, 10_000_000))
    _no_work(monkeypatch)
    tracemalloc.start()
    t = time.perf_counter()
    try:
        message = _refused(apfjax.rollout, PAPER, params, trajectories=trajectories, limits=limits)
        seconds = time.perf_counter() - t
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert message.startswith(words) and "(limits=Limits.lifted() lifts this limit)" in message, message
    assert seconds < 1.0 and peak < 300 * 2**20, (seconds, peak / 2**20)


def test_lifted_limits_let_a_large_rollout_through_to_the_work(monkeypatch):
    _no_work(monkeypatch)
    params = apfjax.Params(sigma=np.linspace(0.5, 2.0, 1_000_000))
    with pytest.raises(AssertionError, match="started the work"):
        apfjax.rollout(PAPER, params, trajectories=False, limits=Limits.lifted())


def test_scenario_sizes_are_refused_as_the_command_line_does():
    many = apfjax.Scenarios.concatenate([PAPER] * 4)
    message = _refused(apfjax.rollout, many, limits=Limits(scenarios=10))
    assert message == "rollout: scenarios: 12 scenarios is above the limit 10 (limits=Limits.lifted() lifts this limit)"
    message = _refused(apfjax.rollout, PAPER.padded(40), limits=Limits(obstacles=32))
    assert message.startswith("rollout: scenarios: a scenario has 40 obstacles, above the limit 32")
    message = _refused(apfjax.rollout, many, max_steps=1000, trajectories=False, limits=Limits(scenario_steps=10_000))
    assert message.startswith("rollout: max_steps: the rollout may take 12 runs x 1,000 steps")


# ----------------------------------------------------------------------------- valid input: as before


def _direct(scenarios, params, max_steps, dtype):
    """The planner called directly, with none of rollout's checks (one device, as here)."""
    import jax

    with jax.enable_x64(dtype == "float64"):
        metrics, traces = rollouts.simulate_batch_jit(scenarios.batch(dtype), params.as_arrays(dtype), max_steps=max_steps,
                                                    trajectories=True, grid=params.grid_size is not None, devices=None,
                                                    cull="auto")
        return {**{k: np.asarray(v) for k, v in metrics._asdict().items()}, "positions": np.asarray(traces.position),
                "w2cur": np.asarray(traces.w2cur), "heading": np.asarray(traces.heading)}


@pytest.mark.slow  # a grid rollout of 200 steps (about 4 s)
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_valid_input_gives_the_results_of_the_unchecked_planner(random_scenarios, dtype):
    import jax

    assert len(jax.devices()) == 1  # rollout splits nothing here, so the two calls run one program
    scenarios = random_scenarios.subset(range(40))
    assert validate_scenarios(scenarios, "rollout") is scenarios  # checked, not copied
    params = apfjax.Params(sigma=np.array([0.5, 1.0, 2.0]), w2=np.array([100.0, 300.0, 900.0]), restore="gradual", K=36)
    result = apfjax.rollout(scenarios, params, max_steps=200, dtype=dtype)
    want = _direct(scenarios, params, 200, dtype)
    for name, value in want.items():
        np.testing.assert_array_equal(getattr(result, name), value, err_msg=name)


def test_the_default_scan_length_is_the_largest_budget(monkeypatch):
    """largest_budget no longer builds a (G, S) table: the same value as that table's maximum."""
    from apfjax import generators
    from apfjax.limits import largest_budget

    scenarios = apfjax.Scenarios.concatenate([PAPER, generators.generate("random", {"count": 40, "seed": 5})])
    params = apfjax.Params(lam=np.geomspace(0.05, 0.7, 37), budget_ratio=np.linspace(2.0, 13.0, 37)).validate()
    dist = np.hypot(*(scenarios.goal - scenarios.start).T)
    table = np.ceil(params.budget_ratio[:, None] * dist[None, :] / params.lam[:, None])
    assert largest_budget(scenarios, params) == int(table.max())
    calls = _planner_calls(monkeypatch)
    with pytest.raises(Started):
        apfjax.rollout(scenarios, params, trajectories=False)
    assert calls[0][2]["max_steps"] == int(table.max())
