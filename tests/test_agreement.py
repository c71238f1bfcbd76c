"""The JAX planner against the independent NumPy float64 implementation (tests/reference.py)."""

import numpy as np
import pytest

import apfjax
from tests import reference
from tests.helpers import assert_agrees_with_reference

MAX_STEPS = 160

# Both variants, both restore rules, adaptation on and off, several widths and steps.
POINTS = [
    dict(),
    dict(restore="gradual", sigma=1.2, w2=150.0),
    dict(kappa=1.0, lam=0.3),
    dict(restore="gradual", kappa=0.7, sigma=0.5, w2=500.0, lam=0.15, stall_ratio=1.2, w2_floor_ratio=0.05),
    dict(variant="traditional"),
    dict(variant="traditional", eta=100.0, rho0=1.0, lam=0.25),
    dict(restore="gradual", sigma=1.2, w2=150.0, speed=0.5, time_limit=12.0),  # the time limit cuts the budget to 30 steps
]

QUICK_POINTS = (0, 4)  # the quick loop's points (adaptive defaults, traditional); the others are slow


def _params(point):
    return apfjax.Params(**point)


class _ReferenceRuns(dict):
    """``runs[which]``: the NumPy reference's runs of every scenario at ``POINTS[which]``,
    computed when first asked for (the quick loop asks for two of the points)."""

    def __init__(self, scenarios):
        super().__init__()
        self.dicts = reference.scenario_dicts(scenarios)

    def __missing__(self, which):
        self[which] = [reference.plan(sc, POINTS[which], MAX_STEPS) for sc in self.dicts]
        return self[which]


@pytest.fixture(scope="module")
def reference_runs(random_scenarios):
    return _ReferenceRuns(random_scenarios)


def test_heading_table_matches_reference_and_is_mirror_symmetric():
    for K in (120, 8, 36, 7, 30):
        table = apfjax.heading_table(K)
        np.testing.assert_array_equal(table, reference.headings(K))
        np.testing.assert_allclose(np.hypot(table[:, 0], table[:, 1]), 1.0, rtol=0, atol=1e-15)
    u = apfjax.heading_table(120)
    for k in range(31):
        assert u[60 - k, 0] == -u[k, 0] and u[60 - k, 1] == u[k, 1]
    for k in range(1, 120):
        assert u[120 - k, 0] == u[k, 0] and u[120 - k, 1] == -u[k, 1]
    assert tuple(u[0]) == (1.0, 0.0) and tuple(u[30]) == (0.0, 1.0)


@pytest.mark.parametrize("which", [w if w in QUICK_POINTS else pytest.param(w, marks=pytest.mark.slow) for w in range(len(POINTS))])
def test_float64_matches_numpy_reference(random_scenarios, reference_runs, which):
    result = apfjax.rollout(random_scenarios, _params(POINTS[which]), max_steps=MAX_STEPS, dtype="float64")
    statuses = assert_agrees_with_reference(result, reference_runs[which], [f"scenario {i}" for i in range(len(random_scenarios))])
    # The sample must exercise more than one outcome, or it proves little.
    assert len(statuses) >= 2, statuses


def _replay_check(result, scenarios, point, i):
    """docs/method.md, numerics: every step is a heading step within 1e-5 (relative) of the best
    potential at its position, w2cur and status follow the rules. Evaluated in float64
    on the float32 trajectory."""
    prm = {**reference.DEFAULTS, **point}
    sc = reference.scenario_dicts(scenarios)[i]
    sc = {**sc, "start": np.asarray(sc["start"]), "goal": np.asarray(sc["goal"])}
    table = reference.headings(prm["K"])
    pos = result.positions[i].astype(np.float64)
    n = int(result.steps[i])
    lam = prm["lam"]
    stalls = 0
    for t in range(n):
        k = int(result.heading[i, t])
        w2cur = float(result.w2cur[i, t])
        u = reference.potential(pos[t], w2cur, sc, prm, table)
        assert u[k] - u.min() <= 1e-5 * abs(u.min()) + 1e-6, (i, t, k, int(np.argmin(u)))
        np.testing.assert_allclose(pos[t + 1], pos[t] + lam * table[k], rtol=0, atol=1e-4)
        stall = t > 0 and np.hypot(*(pos[t + 1] - pos[t - 1])) < prm["stall_ratio"] * lam
        stalls += int(stall)
        if t + 1 < n:
            np.testing.assert_allclose(result.w2cur[i, t + 1], reference.next_w2(w2cur, stall, prm), rtol=1e-6)
            # Not finished yet: neither collided nor reached at this position.
            assert not reference.collided_at(pos[t + 1], sc) or reference.clearance_at(pos[t + 1], sc) > -1e-5
            assert np.hypot(*(pos[t + 1] - sc["goal"])) > prm["goal_ratio"] * lam - 1e-5
    assert result.stall_events[i] == stalls
    status = result.status_names[i]
    last = pos[n]
    if status == "collided":
        assert reference.clearance_at(last, sc) < 1e-5
    elif status == "reached":
        assert np.hypot(*(last - sc["goal"])) <= prm["goal_ratio"] * lam + 1e-5
    else:
        budget = int(np.ceil(np.float32(prm["budget_ratio"]) * np.float32(np.hypot(*(sc["goal"] - sc["start"]))) / np.float32(lam)))
        if np.isfinite(prm["time_limit"]):
            dt = np.float32(lam) / np.float32(prm["speed"])
            budget = min(budget, max(int(np.floor(np.float32(prm["time_limit"]) / dt)), 1))
        assert n == min(MAX_STEPS, budget) or abs(n - min(MAX_STEPS, budget)) <= 1


@pytest.mark.slow
@pytest.mark.parametrize("which", range(len(POINTS)))
def test_float32_replay(random_scenarios, which):
    point = POINTS[which]
    result = apfjax.rollout(random_scenarios, _params(point), max_steps=MAX_STEPS, dtype="float32")
    assert result.positions.dtype == np.float32
    for i in range(len(random_scenarios)):
        _replay_check(result, random_scenarios, point, i)


@pytest.mark.slow
def test_float32_mostly_agrees_with_float64(random_scenarios, reference_runs):
    """Near-ties aside, float32 takes the same path: most outcomes must match exactly."""
    result = apfjax.rollout(random_scenarios, _params(POINTS[0]), max_steps=MAX_STEPS, dtype="float32")
    same = [result.status_names[i] == ref["status"] and result.steps[i] == ref["steps"] for i, ref in enumerate(reference_runs[0])]
    assert np.mean(same) >= 0.9


@pytest.mark.slow
@pytest.mark.parametrize("point", [POINTS[1], POINTS[5]], ids=["adaptive", "traditional"])
def test_float64_matches_reference_above_one_obstacle_group(point):
    """Capacities above ``potentials.GROUP`` fold the obstacles in groups (the last one
    padded); the headings must still be exactly the reference's."""
    from apfjax import potentials
    from apfjax.generators import generate

    scenarios = generate("random", {"count": 10, "seed": 11, "obstacles": [potentials.GROUP + 1, 2 * potentials.GROUP + 7]})
    assert scenarios.capacity > potentials.GROUP
    result = apfjax.rollout(scenarios, _params(point), max_steps=100, dtype="float64")
    for i, sc in enumerate(reference.scenario_dicts(scenarios)):
        ref = reference.plan(sc, point, 100)
        n = ref["steps"]
        assert result.status_names[i] == ref["status"] and result.steps[i] == n, i
        np.testing.assert_array_equal(result.heading[i, :n], ref["headings"], err_msg=f"scenario {i}")
