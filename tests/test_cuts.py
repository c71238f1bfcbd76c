"""Cuts between steps: ``max_cut`` and ``cut_steps`` against a NumPy computation from the
trajectories, the swept collision check against the NumPy reference (tests/reference.py),
its invariants, culling, the sweep kernels and sweep files."""

import numpy as np
import pytest

import apfjax
from apfjax.generators import generate
from tests import reference
from tests.conftest import make_random_records

# A weak field and long steps: the robot steps across small discs without landing in one.
HOP = dict(lam=0.5, sigma=0.1, w2=3.0)
HOP_TRADITIONAL = dict(variant="traditional", lam=0.5, rho0=0.2, eta=0.01)
CHECKS = ("positions", "swept")


def _leaky(count, obstacles, seed, arena=8.0):
    """Small discs (radius 0.02 to 0.25) and a small robot (0.1) in an ``arena`` square."""
    return generate("random", {"count": count, "seed": seed, "obstacles": obstacles, "radius": [0.02, 0.25],
                               "robot_radius": 0.1, "arena": [0, 0, arena, arena], "min_distance": 0.6 * arena})


@pytest.fixture(scope="module")
def scenes(random_scenarios):
    """40 of the shared random scenes and 30 leaky ones, padded alike."""
    return apfjax.Scenarios.concatenate([random_scenarios.subset(range(40)), _leaky(30, [10, 30], seed=5)])


def step_cuts(positions, n, scenarios, i):
    """(n,) float64: each step's ``max_i (R + r_i - dist(o_i, segment))`` (-inf without
    obstacles), the segment's closest point with its projection clamped to [0, 1]."""
    m = scenarios.obstacle_mask[i]
    xy, r, R = scenarios.obstacle_xy[i][m], scenarios.obstacle_radius[i][m], scenarios.robot_radius[i]
    pos = np.asarray(positions[: n + 1], np.float64)
    p, d = pos[:-1], np.diff(pos, axis=0)  # (n, 2)
    if not m.any() or not n:
        return np.full(n, -np.inf)
    a = xy[None] - p[:, None]  # (n, M, 2)
    t = np.clip(np.einsum("nmk,nk->nm", a, d) / np.einsum("nk,nk->n", d, d)[:, None], 0.0, 1.0)
    gap = a - t[..., None] * d[:, None]
    return (R + r[None] - np.hypot(gap[..., 0], gap[..., 1])).max(axis=1)


@pytest.mark.slow
@pytest.mark.parametrize("check", CHECKS)
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_max_cut_and_cut_steps_from_the_trajectories(scenes, check, dtype):
    """Both metrics from the positions, in float64; a finished run's are frozen (a longer
    scan changes nothing)."""
    params = apfjax.Params(**HOP, collision_check=check)
    result = apfjax.rollout(scenes, params, max_steps=150, dtype=dtype)
    tol = 1e-9 if dtype == "float64" else 1e-4
    for i in range(len(scenes)):
        n = int(result.steps[i])
        cuts = step_cuts(result.positions[i], n, scenes, i)
        assert abs(result.max_cut[i] - max(cuts.max(initial=-np.inf), 0.0)) <= tol, i
        if dtype == "float64" or not (np.abs(cuts) < tol).any():  # (float32: unless a cut is within rounding of 0)
            assert result.cut_steps[i] == (cuts > 0).sum(), i
    cut = result.max_cut > 0
    assert cut.sum() >= 5 and (result.cut_steps[cut] >= 1).all() and (result.cut_steps[~cut] == 0).all()
    assert (result.max_cut >= 0).all() and np.isfinite(result.max_cut).all()
    reached = result.status_names == "reached"
    if check == "positions":  # reached runs that cut across an obstacle: what the swept rule is for
        assert (reached & cut).sum() >= 3
    else:
        assert not (reached & cut).any()
    longer = apfjax.rollout(scenes, params, max_steps=300, dtype=dtype, trajectories=False)
    done = result.status_names != "timeout"
    for name in ("max_cut", "cut_steps", "status", "steps"):
        np.testing.assert_array_equal(getattr(longer, name)[done], getattr(result, name)[done], err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("point", [HOP, HOP_TRADITIONAL, dict(sigma=0.4, w2=50.0)], ids=["hop", "hop-traditional", "weak"])
def test_swept_runs_stop_at_their_first_cut(scenes, point):
    """Under "swept" no reached or timed-out run has a cutting segment, and a collided run's
    only cutting step is its last. Each swept run is the positions run up to its end:
    where the positions run cuts, the swept one collides at its first cutting step; a
    positions run that never cuts ends exactly as the swept one does."""
    kw = dict(max_steps=150, dtype="float64")
    swept = apfjax.rollout(scenes, apfjax.Params(**point, collision_check="swept"), **kw)
    plain = apfjax.rollout(scenes, apfjax.Params(**point), **kw)
    changed = 0
    for i in range(len(scenes)):
        n = int(swept.steps[i])
        cuts = step_cuts(swept.positions[i], n, scenes, i)
        if swept.status_names[i] == "collided":
            assert cuts[-1] > 0 and not (cuts[:-1] > 0).any(), i
        else:
            assert not (cuts > 0).any(), i
        np.testing.assert_array_equal(swept.positions[i, : n + 1], plain.positions[i, : n + 1], err_msg=str(i))
        plain_cuts = step_cuts(plain.positions[i], int(plain.steps[i]), scenes, i)
        if (plain_cuts > 0).any():
            assert swept.status_names[i] == "collided" and n == np.argmax(plain_cuts > 0) + 1, i
            changed += plain.status_names[i] != "collided" or plain.steps[i] != n
        else:
            for name in ("status", "steps", "path_length", "min_clearance", "stall_events", "turning", "max_cut", "cut_steps"):
                assert getattr(swept, name)[i] == getattr(plain, name)[i], (name, i)
    if point is HOP:
        assert changed >= 5


SWEPT_POINTS = [
    dict(collision_check="swept"),
    dict(HOP, collision_check="swept"),
    dict(HOP, collision_check="swept", restore="gradual", kappa=0.7),
    dict(HOP_TRADITIONAL, collision_check="swept"),
    dict(variant="traditional", eta=100.0, rho0=1.0, lam=0.25, collision_check="swept"),
    dict(HOP),  # positions: max_cut and cut_steps too
]


@pytest.fixture(scope="module")
def held_out():
    """Scenes the other tests do not use: random ones of another seed and leaky ones."""
    return apfjax.Scenarios.concatenate([apfjax.Scenarios.from_records(make_random_records(40, seed=31), source="held-out"),
                                         _leaky(20, [8, 20], seed=17)])


@pytest.mark.parametrize("which", [w if w == 0 else pytest.param(w, marks=pytest.mark.slow) for w in range(len(SWEPT_POINTS))])
def test_float64_matches_numpy_reference_swept(held_out, which):
    point = SWEPT_POINTS[which]
    result = apfjax.rollout(held_out, apfjax.Params(**point), max_steps=160, dtype="float64")
    statuses, differs = set(), 0
    for i, sc in enumerate(reference.scenario_dicts(held_out)):
        ref = reference.plan(sc, point, 160)
        n = ref["steps"]
        statuses.add(ref["status"])
        assert result.status_names[i] == ref["status"] and result.steps[i] == n, i
        np.testing.assert_array_equal(result.heading[i, :n], ref["headings"], err_msg=f"scenario {i}")
        assert abs(result.max_cut[i] - ref["max_cut"]) <= 1e-9, (i, result.max_cut[i], ref["max_cut"])
        assert result.cut_steps[i] == ref["cut_steps"], i
        if ref["max_cut"] > 0 and point.get("collision_check") == "swept":
            other = reference.plan(sc, {**point, "collision_check": "positions"}, 160)
            differs += (other["status"], other["steps"]) != (ref["status"], ref["steps"])
    assert len(statuses) >= 2, statuses
    if point in (SWEPT_POINTS[1], SWEPT_POINTS[3]):  # the swept rule decides some of these runs
        assert differs >= 1, differs


def test_the_reference_sees_a_cut_between_two_clear_positions():
    """A hand-made step across a thin disc: both positions clear, the segment through it."""
    sc = {"robot_radius": 0.1, "obstacles": [(1.0, 0.0, 0.05, 1.0)]}
    assert reference.segment_cut(np.array([0.7, 0.0]), np.array([1.3, 0.0]), sc) == pytest.approx(0.15)
    assert reference.segment_cut(np.array([0.7, 0.3]), np.array([1.3, 0.3]), sc) == 0.0
    assert reference.segment_cut(np.array([0.0, 0.0]), np.array([0.8, 0.0]), sc) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.slow
def test_a_straight_line_through_a_thin_disc():
    """One scene whose straight path crosses a disc thinner than a step: positions reaches
    the goal, swept collides on the crossing step, both report its depth."""
    rec = {"name": "thin", "start": [0.0, 0.0], "goal": [4.0, 0.0], "robot_radius": 0.1, "obstacles": [[2.25, 0.02, 0.05]]}
    sc = apfjax.Scenarios.from_records([rec])
    common = dict(lam=0.5, w2=0.0)  # no field at all: straight to the goal
    plain = apfjax.rollout(sc, apfjax.Params(**common), dtype="float64")
    swept = apfjax.rollout(sc, apfjax.Params(**common, collision_check="swept"), dtype="float64")
    assert plain.status_names[0] == "reached" and plain.steps[0] == 7 and plain.cut_steps[0] == 1
    assert swept.status_names[0] == "collided" and swept.steps[0] == 5 and swept.cut_steps[0] == 1
    assert plain.max_cut[0] == swept.max_cut[0] == pytest.approx(0.15 - 0.02, abs=1e-12)
    assert plain.min_clearance[0] > 0  # every position is clear


@pytest.mark.slow
@pytest.mark.parametrize("check", CHECKS)
def test_culled_rollout_is_bit_identical_with_the_cuts(check):
    """simulate_batch culled (a capacity of 3: lanes spill and blocks fall back) and not, in
    float64 on leaky clutter of 33-71 slots: the same bits, the new metrics included."""
    scenarios = _leaky(16, [33, 71], seed=7, arena=12.0)
    for point in (HOP, HOP_TRADITIONAL):
        params = apfjax.Params(**point, collision_check=check)
        want = apfjax.rollout(scenarios, params, max_steps=60, dtype="float64", cull=0)
        got = apfjax.rollout(scenarios, params, max_steps=60, dtype="float64", cull=3)
        for field in ("positions", "heading", *apfjax.METRIC_NAMES):
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=f"{field} {point}")
        assert (want.max_cut > 0).sum() >= 2


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_sweep_kernels_culled_are_bit_identical_with_the_cuts(dtype, check="swept"):
    """The work queue and the block kernel with its trajectories, culled (a capacity of 2)
    and not, on leaky clutter under the swept rule: the same bits, the new metrics included
    (tests/test_culling.py checks the positions rule the same way)."""
    import jax

    from apfjax import kernels
    from tests.test_culling import _equal

    scenarios = _leaky(24, [40, 90], seed=9, arena=15.0)
    with jax.enable_x64(dtype == "float64"):
        batch = scenarios.batch(dtype)
        params, gradual = kernels.without_restore(
            apfjax.Params(**{**HOP, "sigma": np.array([0.1, 0.3]), "w2": np.array([3.0, 30.0])}, collision_check=check))
        params = params.as_arrays(dtype)
        runs = {}
        for cull in (0, 2):
            queue = kernels.simulate_queue_jit(batch, params, None, 0, gradual, max_steps=80, lanes=16, cull=cull)
            block = kernels.simulate_block_grid_jit(batch, params, 48, gradual, max_steps=80, trajectories=True, cull=cull)
            runs[cull] = (queue, block)
        assert _equal(runs[2], runs[0])
    queue, (block, _) = runs[0]
    for name in ("status", "steps", "cut_steps") if dtype == "float64" else ():  # the two programs take the same steps
        np.testing.assert_array_equal(np.asarray(getattr(queue, name)), np.asarray(getattr(block, name)), err_msg=name)
    assert (np.asarray(runs[0][0].max_cut) > 0).sum() >= 3


@pytest.mark.slow
def test_replay_keeps_each_points_collision_check(scenes):
    """The replay of chosen runs groups them by program: a swept point and a positions point
    replayed together end as their own rollouts do."""
    from apfjax import kernels
    from apfjax.params import NUMERIC_FIELDS, STATIC_FIELDS

    points = [{f: getattr(apfjax.Params(**HOP, collision_check=c), f) for f in NUMERIC_FIELDS + STATIC_FIELDS} for c in CHECKS]
    S = len(scenes)
    scenario_index = np.tile(np.arange(S), 2)
    grid_index = np.repeat([0, 1], S)
    _, _, status, steps = kernels.replay(scenes, points, scenario_index, grid_index, max_steps=150, dtype="float64")
    for g, check in enumerate(CHECKS):
        want = apfjax.rollout(scenes, apfjax.Params(**HOP, collision_check=check), max_steps=150, dtype="float64",
                              trajectories=False)
        np.testing.assert_array_equal(status[grid_index == g], want.status, err_msg=check)
        np.testing.assert_array_equal(steps[grid_index == g], want.steps, err_msg=check)
    assert (status[grid_index == 0] != status[grid_index == 1]).any()


CUT_SWEEP = """
name = "cuts"
max_steps = 120
dtype = "float64"
[[scenarios]]
generator = "random"
count = 16
seed = 5
obstacles = [3, 12]
radius = [0.05, 0.3]
robot_radius = 0.1
arena = [0, 0, 15, 15]
min_distance = 8.0
[params]
lam = 0.5
w2 = 3.0
[grid]
collision_check = ["positions", "swept"]
sigma = [0.1, 0.3]
"""


@pytest.mark.slow
def test_sweep_with_collision_check_axis(tmp_path):
    """collision_check as a grid axis: results.parquet has the column and the new metrics,
    every row is apfjax.rollout's run at its point, and summary.csv counts the cut runs and
    the clean successes."""
    import csv

    import pyarrow as pa
    import pyarrow.parquet as pq

    from apfjax.sweep.runner import run_sweep
    from apfjax.sweep.spec import load_sweep

    path = tmp_path / "cuts.toml"
    path.write_text(CUT_SWEEP)
    spec = load_sweep(path)
    assert [a.name for a in spec.grid] == ["collision_check", "sigma"]
    out = tmp_path / "out"
    run_sweep(spec, out, chunk_runs=16, progress=False)
    table = pq.read_table(out / "results.parquet")
    assert table.schema.field("collision_check").type == pa.string()
    assert table.schema.field("max_cut").type == pa.float64() and table.schema.field("cut_steps").type == pa.int32()
    rows = table.to_pydict()
    scenarios = spec.load_scenarios()
    for check in CHECKS:
        for sigma in (0.1, 0.3):
            mine = [j for j, (c, s) in enumerate(zip(rows["collision_check"], rows["sigma"])) if c == check and s == sigma]
            want = apfjax.rollout(scenarios, apfjax.Params(lam=0.5, w2=3.0, sigma=sigma, collision_check=check), max_steps=120,
                                  dtype="float64", trajectories=False)
            assert [rows["scenario_index"][j] for j in mine] == list(range(len(scenarios)))
            assert [rows["status"][j] for j in mine] == list(want.status_names)
            for name in ("steps", "max_cut", "cut_steps"):
                assert [rows[name][j] for j in mine] == getattr(want, name).tolist(), (check, sigma, name)
    status, cut = np.array(rows["status"]), np.array(rows["max_cut"]) > 0
    check = np.array(rows["collision_check"])
    assert (cut & (status == "reached") & (check == "positions")).any()
    assert not (cut & (status == "reached") & (check == "swept")).any()
    summary = list(csv.DictReader(open(out / "summary.csv")))
    assert len(summary) == 4
    g = np.array(rows["grid_index"])
    for r in summary:
        mine = g == int(r["grid_index"])
        assert r["collision_check"] == check[mine][0]
        assert int(r["cut_runs"]) == int(cut[mine].sum())
        assert float(r["success_rate_clean"]) == pytest.approx(((status == "reached") & ~cut)[mine].mean(), abs=1e-9)
        if r["collision_check"] == "swept":
            assert r["success_rate_clean"] == r["success_rate"]
    assert any(float(r["success_rate_clean"]) < float(r["success_rate"]) for r in summary)


def test_a_bad_collision_check_is_an_input_error():
    with pytest.raises(apfjax.InputError, match="collision_check"):
        apfjax.Params(collision_check="swep").validate()
    with pytest.raises(apfjax.InputError, match="collision_check"):
        apfjax.rollout(apfjax.paper_cases(), apfjax.Params(collision_check="sweep"))
