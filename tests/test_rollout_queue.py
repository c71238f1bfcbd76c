"""A metrics-only rollout runs as a work queue: the metrics of every run held in a lane of
its own, bit for bit in float64 (one device; two devices: tests/test_sharding.py)."""

import jax
import numpy as np
import pytest

import apfjax
from apfjax import kernels, rollouts
from apfjax.generators import generate


def test_lanes_are_a_sixteenth_of_the_runs_from_the_threshold():
    assert rollouts.queue_lanes(rollouts.QUEUE_RUNS - 1) is None
    assert rollouts.queue_lanes(rollouts.QUEUE_RUNS) == 64
    assert rollouts.queue_lanes(2048) == 128 and rollouts.queue_lanes(3000) == 128
    assert rollouts.queue_lanes(10**7) == 4096
    for runs in (256, 1000, 4096, 65536, 10**6):
        lanes = rollouts.queue_lanes(runs)
        assert lanes & (lanes - 1) == 0 and 64 <= lanes <= min(4096, runs)


@pytest.mark.slow
@pytest.mark.parametrize("obstacles, grid", [([0, 12], False), ([0, 12], True), ([40, 60], False)], ids=["plain", "grid", "culled"])
def test_queued_metrics_equal_every_lane_in_float64(obstacles, grid, monkeypatch):
    sc = generate("random", {"count": 150 if grid else 300, "seed": 11, "obstacles": obstacles})
    params = apfjax.Params(sigma=[0.5, 1.5], restore="gradual", budget_ratio=2.0) if grid else apfjax.Params(budget_ratio=2.0)
    calls = []
    queue = kernels.simulate_queue_jit
    monkeypatch.setattr(kernels, "simulate_queue_jit", lambda *a, **kw: calls.append(kw["lanes"]) or queue(*a, **kw))
    fast = apfjax.rollout(sc, params, max_steps=260, dtype="float64", trajectories=False)
    full = apfjax.rollout(sc, params, max_steps=260, dtype="float64", trajectories=True)
    assert calls == [rollouts.queue_lanes(300)] and len(jax.devices()) == 1  # the queue ran, on this process's one device
    assert full.positions is not None and fast.positions is None
    for name in apfjax.METRIC_NAMES:
        np.testing.assert_array_equal(getattr(fast, name), getattr(full, name), err_msg=name)
    steps = fast.steps.ravel()
    assert steps.min() < 100 and len(np.unique(fast.status)) > 1  # runs end at different times: lanes were refilled


@pytest.mark.slow
def test_runs_found_unreachable_never_reach_their_goal():
    sc = generate("random", {"count": 120, "seed": 5, "obstacles": [0, 6]})
    params = apfjax.Params(lam=[0.2, 0.35], budget_ratio=[1.3, 10.0])
    for max_steps in (30, 70):
        result = apfjax.rollout(sc, params, max_steps=max_steps, dtype="float64", trajectories=False)
        found = rollouts.unreachable(sc, params, max_steps)
        assert found.shape == result.status.shape and 0 < found.sum() < found.size
        assert not np.any(found & (result.status == 0))  # 0: reached
        assert rollouts.unreachable_share(sc, params, max_steps) == found.mean()
    assert rollouts.unreachable_share(sc, apfjax.Params(), 10**6) == 0.0  # the default budget always leaves room


@pytest.mark.slow
def test_a_rollout_whose_runs_cannot_reach_their_goal_runs_every_lane(monkeypatch):
    """Runs that all end at their budget (or in a collision) leave the queue nothing to
    refill: the rollout takes the every-lane program, with the same metrics."""
    sc = generate("random", {"count": 300, "seed": 12, "obstacles": [0, 12], "min_distance": 12.0})
    params = apfjax.Params(lam=0.2)
    assert rollouts.unreachable_share(sc, params, 40) >= rollouts.UNREACHABLE_SHARE  # 12 / 0.2 = 60 steps at least
    calls = []
    queue = kernels.simulate_queue_jit
    monkeypatch.setattr(kernels, "simulate_queue_jit", lambda *a, **kw: calls.append(kw["lanes"]) or queue(*a, **kw))
    fast = apfjax.rollout(sc, params, max_steps=40, dtype="float64", trajectories=False)
    full = apfjax.rollout(sc, params, max_steps=40, dtype="float64", trajectories=True)
    assert calls == [] and fast.positions is None and len(sc) >= rollouts.QUEUE_RUNS
    for name in apfjax.METRIC_NAMES:
        np.testing.assert_array_equal(getattr(fast, name), getattr(full, name), err_msg=name)
