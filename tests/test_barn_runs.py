"""Runs on the BARN worlds (apfjax.worlds.barn) at the challenge's speed and time limit: float64
agrees with the NumPy reference (tests/reference.py), the culled programs give the unculled
ones' bits, the BARN score is the challenge's formula, and a small BARN sweep writes the
score's columns and refuses bad input in one line.

The BARN worlds have 181 to 365 obstacle slots, and near the start about 120 to 150 of them
are near (apfjax.culling.start_near_counts): ``cull="auto"`` measures that and does not cull
there (apfjax.culling.capacity_for gives 0), so the culled programs are reached here with an
explicit capacity only.
"""

import csv

import numpy as np
import pytest

import apfjax
from apfjax import culling
from apfjax.errors import InputError
from apfjax.sweep.outputs import barn_scores
from apfjax.worlds import barn
from tests import reference
from tests.helpers import assert_agrees_with_reference

# 0, 150, 299: the first, a middle and the last world (they time out or collide at these
# settings); 5 and 40: two that the robot crosses in about 100 steps (reached).
WORLDS = (0, 5, 40, 150, 299)
CHALLENGE = dict(lam=0.1, speed=0.5, time_limit=100.0)  # a step of 0.1 m takes 0.2 s; 100 s: 500 steps
POINTS = {
    "reset": dict(restore="reset", sigma=0.3, w2=300.0, **CHALLENGE),
    "gradual": dict(restore="gradual", sigma=0.3, w2=300.0, **CHALLENGE),
    "traditional": dict(variant="traditional", eta=1.0, rho0=0.5, **CHALLENGE),
}
# The quick tests cut the runs at 150 steps (the reference steps about 0.7 s a world there);
# the slow ones run the challenge's whole budget, 500 steps, which the time limit sets.
QUICK_STEPS = 150
FULL_STEPS = 500


@pytest.fixture(scope="module")
def scenes():
    return apfjax.Scenarios.from_records(barn.records(WORLDS), source="barn")


class _Cache(dict):
    def __init__(self, make):
        super().__init__()
        self.make = make

    def __missing__(self, key):
        self[key] = self.make(*key)
        return self[key]


@pytest.fixture(scope="module")
def reference_runs(scenes):
    """``reference_runs[name, max_steps]``: the reference's runs of every world at POINTS[name]."""
    dicts = reference.scenario_dicts(scenes)
    return _Cache(lambda name, steps: [reference.plan(sc, POINTS[name], steps) for sc in dicts])


@pytest.fixture(scope="module")
def float64_runs(scenes):
    """``float64_runs[name, max_steps]``: apfjax.rollout of every world at POINTS[name] (float64, default culling)."""
    return _Cache(lambda name, steps: apfjax.rollout(scenes, apfjax.Params(**POINTS[name]), max_steps=steps, dtype="float64"))


def _bits(a):
    a = np.asarray(a)
    return a.view({8: np.uint64, 4: np.uint32}[a.itemsize]) if a.dtype.kind == "f" else a


def _check_against_reference(result, refs):
    """The agreement tests' comparison (tests/helpers.assert_agrees_with_reference), over more
    than one outcome."""
    statuses = assert_agrees_with_reference(result, refs, [f"world {w}" for w in WORLDS])
    assert len(statuses) >= 2, statuses  # more than one outcome, or it proves little
    return statuses


# ----------------------------------------------------------------------------- float64 against the reference


@pytest.mark.parametrize("name", ["gradual", *(pytest.param(n, marks=pytest.mark.slow) for n in POINTS if n != "gradual")])
def test_float64_matches_the_reference_on_barn_worlds(name, float64_runs, reference_runs):
    """Cut at 150 steps (max_steps): every run that has not ended by then times out at 150."""
    result, refs = float64_runs[name, QUICK_STEPS], reference_runs[name, QUICK_STEPS]
    _check_against_reference(result, refs)
    assert all(r["steps"] == QUICK_STEPS for r in refs if r["status"] == "timeout")


@pytest.mark.slow  # the reference steps 500 steps on up to five worlds: about 15 s a point
@pytest.mark.parametrize("name", list(POINTS))
def test_float64_matches_the_reference_over_the_challenges_time_limit(name, float64_runs, reference_runs):
    """max_steps 500 and budget_ratio's 1000 steps: the 100 s time limit decides, a timed-out run
    stops after 500 steps of 0.2 s, at 100 s exactly."""
    result, refs = float64_runs[name, FULL_STEPS], reference_runs[name, FULL_STEPS]
    _check_against_reference(result, refs)
    timed_out = result.status_names == "timeout"
    assert (result.steps[timed_out] == 500).all() and (result.time[timed_out] == 100.0).all()


# ----------------------------------------------------------------------------- culled against unculled


FIELDS = ("positions", "w2cur", "heading", *apfjax.METRIC_NAMES)


def _culled_vs_unculled(scenes, name, dtype, cull, steps=QUICK_STEPS):
    params = apfjax.Params(**POINTS[name])
    layout = culling.choose_layout(scenes.capacity, len(scenes), cull)
    assert layout is not None  # the culled program is the one that runs
    want = apfjax.rollout(scenes, params, max_steps=steps, dtype=dtype, cull=0)
    got = apfjax.rollout(scenes, params, max_steps=steps, dtype=dtype, cull=cull)
    differ = [f for f in FIELDS if not np.array_equal(_bits(getattr(got, f)), _bits(getattr(want, f)))]
    assert not differ, (name, dtype, cull, differ)
    assert len(set(want.status_names)) >= 2
    return want


def test_auto_does_not_cull_the_barn_worlds(scenes):
    import jax

    with jax.enable_x64(True):
        for point in POINTS.values():
            params = apfjax.Params(**point).as_arrays("float64")
            counts = culling.start_near_counts(scenes.batch("float64"), params, grid=False)
            assert counts.min() > 100, counts
            assert culling.measured_cull(scenes.batch("float64"), params, grid=False) == 0


@pytest.mark.slow  # two compiled programs
def test_culled_equals_unculled_on_barn_worlds(scenes, float64_runs):
    """float64, gradual, a capacity of 64 near slots (spilling to every slot): the same bits; and
    the default (unculled) rollout of the agreement tests is that same run."""
    want = _culled_vs_unculled(scenes, "gradual", "float64", 64)
    same = float64_runs["gradual", QUICK_STEPS]
    assert all(np.array_equal(_bits(getattr(same, f)), _bits(getattr(want, f))) for f in FIELDS)


@pytest.mark.slow  # two compiled programs a case
# The other settings, the working dtype and a capacity that overflows (8 of 120-150 near slots):
# three of the twelve combinations, each a pair of compiles (the quick test above holds a fourth).
@pytest.mark.parametrize("name, dtype, cull", [("reset", "float32", 8), ("traditional", "float32", 64),
                                               ("traditional", "float64", 8)])
def test_culled_equals_unculled_on_barn_worlds_everywhere(scenes, name, dtype, cull):
    """Every point, both dtypes, a capacity that mostly spills past its 32 slots to every
    slot (8) and one that holds most blocks (64)."""
    _culled_vs_unculled(scenes, name, dtype, cull)


# ----------------------------------------------------------------------------- the BARN score


def test_barn_score_by_hand():
    # T_opt = 10 / 2 = 5: the clip is [10, 40].
    reached = np.array([True, True, True, True, True, False, True, False])
    time = np.array([4.0, 10.0, 20.0, 40.0, 100.0, 20.0, 20.0, 20.0])
    length = np.array([10.0, 10.0, 10.0, 10.0, 10.0, 10.0, np.nan, np.nan])
    got = barn_scores(reached, time, length)
    assert got.dtype == np.float64 and got.shape == (8,)
    np.testing.assert_array_equal(got, [0.5, 0.5, 0.25, 0.125, 0.125, 0.0, np.nan, np.nan])
    # Per scene T_opt: 13.5 -> 6.75, clip [13.5, 54].
    np.testing.assert_array_equal(barn_scores(np.array([True, True]), np.array([27.0, 1.0]), np.array([13.5, 13.5])), [0.25, 0.5])
    assert barn_scores(np.zeros(0, bool), np.zeros(0), np.zeros(0)).shape == (0,)


def test_barn_score_of_a_real_run(scenes, float64_runs):
    result = float64_runs["reset", QUICK_STEPS]
    i = WORLDS.index(5)
    assert result.status_names[i] == "reached"
    time = float(result.time[i])
    assert time == result.steps[i] * 0.2  # steps * lam / speed
    length = barn.world(5)["path_length"]
    assert scenes.reference_path_length[i] == length
    t_opt = length / 2
    assert 2 * t_opt < time < 8 * t_opt  # the clip's middle: the score is T_opt / time
    want = t_opt / time
    got = barn_scores(result.status_names == "reached", result.time, scenes.reference_path_length)
    assert got[i] == want and 0.125 < want < 0.5
    assert (got[result.status_names != "reached"] == 0).all() and len(set(result.status_names)) >= 2


# ----------------------------------------------------------------------------- a BARN sweep


SWEEP = """
name = "barn-small"
[[scenarios]]
generator = "barn"
worlds = [0, 1, 2]
[params]
speed = 0.5
time_limit = 100.0
lam = 0.1
sigma = 0.3
w2 = 300.0
[grid]
restore = ["reset", "gradual"]
"""


@pytest.mark.slow  # a sweep
def test_a_small_barn_sweep_writes_the_score(tmp_path, capsys):
    import pyarrow.parquet as pq

    from apfjax.cli import main
    from apfjax.sweep.runner import run_sweep
    from apfjax.sweep.spec import load_sweep

    path = tmp_path / "barn.toml"
    path.write_text(SWEEP)
    out = tmp_path / "out"
    run_sweep(load_sweep(path), out, progress=False)
    table = pq.read_table(out / "results.parquet")
    assert table.num_rows == 6
    c = {name: table.column(name).to_numpy(zero_copy_only=False) for name in
         ("scenario", "scenario_index", "grid_index", "restore", "status", "steps", "time", "lam", "speed",
          "reference_path_length", "barn_score")}
    assert table.column("reference_path_length").null_count == 0 and table.column("barn_score").null_count == 0
    lengths = np.array([barn.world(i)["path_length"] for i in (0, 1, 2)])
    assert np.array_equal(c["reference_path_length"], lengths[c["scenario_index"]])
    assert list(c["scenario"]) == [f"barn-{i}" for i in c["scenario_index"]]
    assert np.array_equal(c["time"], c["steps"] * (c["lam"] / c["speed"]))
    assert (c["steps"] <= 500).all()
    want = barn_scores(c["status"] == "reached", c["time"], c["reference_path_length"])
    assert np.array_equal(c["barn_score"], want)
    assert (c["status"] == "reached").any() and (c["barn_score"] > 0).any()
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 and {r["restore"] for r in rows} == {"reset", "gradual"}
    for row in rows:
        mine = c["restore"] == row["restore"]
        assert mine.sum() == 3 and int(row["barn_runs"]) == 3
        assert row["mean_barn_score"] == f"{float(c['barn_score'][mine].mean()):.10g}"  # (summary.csv writes 10 digits)
        lo, hi = float(row["barn_score_ci_low"]), float(row["barn_score_ci_high"])
        assert lo <= float(row["mean_barn_score"]) <= hi or lo == hi == float(row["mean_barn_score"])
    capsys.readouterr()
    assert main(["compare", str(out), "--axis", "restore", "--metric", "barn_score"]) == 0
    assert "barn_score" in capsys.readouterr().out


# ----------------------------------------------------------------------------- bad input


# (the sweep file's body, what the one line names). World 300 is refused by load_sweep; the
# robot too large for barn-3's start (2.10 from a wall) when the sweep loads its scenes, as
# "FILE: scenarios[0]: robot_radius: ... barn-3 ...".
BAD = [
    ("worlds = [0, 300]", "scenarios[0].worlds", ("scenarios[0].worlds", "300")),
    ("worlds = [3, 4]\nrobot_radius = 2.5", "robot_radius", ("scenarios[0]", "robot_radius", "barn-3", "below 2.101")),
]


@pytest.mark.parametrize("body, field, names", BAD, ids=["world 300", "robot in a wall"])
def test_a_bad_barn_sweep_is_refused_in_one_line(tmp_path, capsys, body, field, names):
    from apfjax.cli import main
    from apfjax.sweep.runner import run_sweep
    from apfjax.sweep.spec import load_sweep

    path = tmp_path / "bad.toml"
    path.write_text(f'name = "bad"\n[[scenarios]]\ngenerator = "barn"\n{body}\n[params]\nlam = 0.1\n[grid]\nsigma = [0.3, 0.5]\n')
    out = tmp_path / "out"
    with pytest.raises(InputError) as info:
        run_sweep(load_sweep(path), out, progress=False)
    message = str(info.value)
    assert all(n in message for n in names) and "\n" not in message, message
    assert info.value.field == field, info.value.field
    assert not out.exists()
    capsys.readouterr()
    assert main(["sweep", str(path), "--out", str(out), "--dry-run", "--no-calibrate"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("apfjax: error: ") and all(n in err for n in names), err
    assert not out.exists()


def test_the_dry_runs_reference_estimate_follows_the_obstacle_counts(scenes):
    """``--dry-run`` sizes the shortest-path reference by the obstacles (a BARN world costs
    far more than a scene of 10 discs), and calibrated it times a sample of the scenes."""
    from apfjax.sweep.dry_run import reference_estimate

    small = apfjax.Scenarios.from_records([{"name": f"s{k}", "start": [0.0, 0.0], "goal": [10.0, 0.0], "robot_radius": 0.2,
                                            "obstacles": [[1.0 + k * 0.8, 2.0, 0.3]] * 1 + [[x, -3.0, 0.2] for x in range(9)]}
                                           for k in range(len(scenes))])
    assert (small.obstacle_counts == 10).all() and (scenes.obstacle_counts > 180).all()
    typical_barn, typical_small = reference_estimate(scenes, False), reference_estimate(small, False)
    assert typical_barn > 50 * typical_small > 0
    calibrated = reference_estimate(scenes, True)
    assert 0 < calibrated < np.inf
