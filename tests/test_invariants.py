"""Invariants of the core: padding, batching, grids, freezing, collisions, finiteness,
no recompilation."""

import numpy as np
import pytest

import apfjax
from apfjax import planner

STEPS = 120


@pytest.fixture(scope="module")
def scenarios(random_scenarios):
    return random_scenarios.subset(range(40))


def _same(a, b):
    for name in ("positions", "w2cur", "heading", *apfjax.METRIC_NAMES):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("variant", ["adaptive", "traditional"])
def test_masked_obstacles_change_nothing(scenarios, dtype, variant):
    params = apfjax.Params(variant=variant, restore="gradual")
    plain = apfjax.rollout(scenarios, params, max_steps=STEPS, dtype=dtype)
    padded = scenarios.padded(scenarios.capacity + 5)
    # Fill the padding with garbage, including an obstacle right on the start.
    rng = np.random.default_rng(0)
    xy = padded.obstacle_xy.copy()
    xy[:, scenarios.capacity :] = rng.uniform(-5, 15, size=xy[:, scenarios.capacity :].shape)
    xy[:, -1] = padded.start
    radius = padded.obstacle_radius.copy()
    radius[:, scenarios.capacity :] = 3.0
    import dataclasses

    garbage = dataclasses.replace(padded, obstacle_xy=xy, obstacle_radius=radius)
    _same(plain, apfjax.rollout(garbage, params, max_steps=STEPS, dtype=dtype))


@pytest.mark.slow  # compiles the batch's program and a single run's
def test_batch_equals_single_runs(scenarios):
    params = apfjax.Params(restore="gradual")
    batch = apfjax.rollout(scenarios, params, max_steps=STEPS)
    for i in range(0, len(scenarios), 7):
        one = apfjax.rollout(scenarios.subset([i]), params, max_steps=STEPS)
        for name in ("positions", "w2cur", "heading", *apfjax.METRIC_NAMES):
            np.testing.assert_array_equal(getattr(one, name)[0], getattr(batch, name)[i], err_msg=name)


@pytest.mark.slow
def test_grid_equals_loop_over_points(scenarios):
    grid = apfjax.Params(sigma=np.array([0.5, 0.75, 1.5]), w2=np.array([100.0, 300.0, 600.0]), lam=0.15, restore="gradual")
    together = apfjax.rollout(scenarios, grid, max_steps=STEPS)
    assert together.positions.shape == (3, len(scenarios), STEPS + 1, 2)
    for g in range(3):
        alone = apfjax.rollout(scenarios, grid.point(g), max_steps=STEPS)
        for name in ("positions", "w2cur", "heading", *apfjax.METRIC_NAMES):
            np.testing.assert_array_equal(getattr(alone, name), getattr(together, name)[g], err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["adaptive", "traditional"])
def test_finished_runs_are_frozen_and_collisions_never_missed(scenarios, variant):
    result = apfjax.rollout(scenarios, apfjax.Params(variant=variant, sigma=0.4, w2=50.0), max_steps=STEPS)
    assert set(result.status_names) >= {"reached", "collided"} or variant == "traditional"
    for i in range(len(scenarios)):
        n = result.steps[i]
        frozen = result.positions[i, n:]
        assert (frozen == frozen[0]).all()
        assert (result.heading[i, n:] == -1).all() and (result.heading[i, :n] >= 0).all()
        assert (result.w2cur[i, n:] == result.w2cur[i, n - 1]).all() if n else True
        m = scenarios.obstacle_mask[i]
        xy = scenarios.obstacle_xy[i][m]
        gap = np.hypot(*(result.positions[i, 1 : n + 1, None, :] - xy[None]).transpose(2, 0, 1)) - scenarios.obstacle_radius[i][m] - scenarios.robot_radius[i]
        overlaps = (gap < 0).any(axis=1) if m.any() else np.zeros(n, bool)
        if overlaps.any():
            assert result.status_names[i] == "collided"
            assert overlaps.argmax() == n - 1  # the run stopped at its first contact
        if result.status_names[i] == "collided":
            assert overlaps[-1]


def test_outputs_are_finite(scenarios):
    result = apfjax.rollout(scenarios, apfjax.Params(sigma=0.2, w2=1e4), max_steps=STEPS)
    for name in ("positions", "w2cur", "path_length", "path_ratio", "final_distance", "turning"):
        assert np.isfinite(getattr(result, name)).all(), name
    has = scenarios.obstacle_counts > 0
    assert np.isfinite(result.min_clearance[has]).all()
    assert np.isposinf(result.min_clearance[~has]).all()


@pytest.mark.slow
def test_zero_obstacles_go_straight():
    records = [{"name": "free", "start": [0, 0], "goal": [3, 4], "robot_radius": 0.3, "obstacles": []}]
    for variant in ("adaptive", "traditional"):
        sc = apfjax.Scenarios.from_records(records)
        assert sc.capacity == 0
        result = apfjax.rollout(sc, apfjax.Params(variant=variant, lam=0.1), dtype="float64")
        assert result.status_names[0] == "reached"
        assert result.stall_events[0] == 0
        assert abs(result.path_ratio[0] - 1.0) < 0.02
        assert np.isposinf(result.min_clearance[0])


@pytest.mark.slow
def test_w2_adaptation_rules():
    """On the trap of case 3, reset returns to w2 after every non-stall, gradual divides by kappa."""
    sc = apfjax.paper_cases().subset([2])
    for restore in ("reset", "gradual"):
        r = apfjax.rollout(sc, apfjax.Params(restore=restore), dtype="float64")
        w = r.w2cur[0, : r.steps[0]]
        assert w[0] == 300.0 and w.min() < 300.0 and (w >= 0.3 - 1e-12).all()
        ratios = set(np.round(w[1:] / w[:-1], 9)) - {1.0}
        if restore == "gradual":
            assert ratios <= {0.5, 2.0}
        else:
            assert all(x == 0.5 or np.isclose(b, 300.0) for x, b in zip(w[1:] / w[:-1], w[1:]))


@pytest.mark.slow
def test_no_recompile_for_new_values_or_contents(scenarios, random_scenarios):
    """New numeric values and new scenario contents of the same shapes reuse the one
    compiled program; a categorical change compiles once more (chex counts the traces)."""
    import chex
    import jax

    statics = ("max_steps", "trajectories", "grid")
    chex.clear_trace_counter()
    once = jax.jit(chex.assert_max_traces(planner.simulate_batch, n=1), static_argnames=statics)
    other = random_scenarios.subset(range(40, 80))
    assert other.capacity <= scenarios.capacity
    other = other.padded(scenarios.capacity)  # same shapes, other contents
    runs = [
        (scenarios, apfjax.Params(sigma=np.array([0.5, 1.0]), w2=np.array([100.0, 200.0]))),
        (scenarios, apfjax.Params(sigma=np.array([0.3, 2.0]), w2=np.array([50.0, 900.0]), lam=0.3, kappa=0.9, eta=5.0)),
        (other, apfjax.Params(sigma=np.array([0.5, 1.0]), w2=np.array([100.0, 200.0]), budget_ratio=3.0, goal_ratio=0.5)),
    ]
    for sc, params in runs:  # a second trace would raise
        jax.block_until_ready(once(sc.batch("float32"), params.as_arrays("float32"), max_steps=50, trajectories=False, grid=True))
    chex.clear_trace_counter()
    twice = jax.jit(chex.assert_max_traces(planner.simulate_batch, n=2), static_argnames=statics)
    for restore, sigma in (("reset", [0.5, 1.0]), ("gradual", [0.5, 1.0]), ("gradual", [0.9, 0.1])):
        params = apfjax.Params(sigma=np.array(sigma), w2=np.array([100.0, 200.0]), restore=restore)
        twice(scenarios.batch("float32"), params.as_arrays("float32"), max_steps=50, trajectories=False, grid=True)
    with pytest.raises(AssertionError):  # the counter does count: a third program is refused
        twice(scenarios.batch("float32"), params.replace(variant="traditional").as_arrays("float32"), max_steps=50,
              trajectories=False, grid=True)


@pytest.mark.slow
def test_jit_and_vmap_of_simulate_directly(scenarios):
    """The core composes: simulate under jax.jit and jax.vmap by hand matches rollout."""
    import jax

    params = apfjax.Params()
    batch = scenarios.batch("float32")
    run = jax.jit(jax.vmap(lambda s: apfjax.simulate(s, params.as_arrays("float32"), max_steps=STEPS)[0]))
    metrics = run(batch)
    ref = apfjax.rollout(scenarios, params, max_steps=STEPS)
    np.testing.assert_array_equal(np.asarray(metrics.status), ref.status)
    np.testing.assert_array_equal(np.asarray(metrics.steps), ref.steps)


def test_first_argmin_is_numpys_argmin_with_ties_and_infinities():
    """The unrolled heading scan, batched, picks NumPy's first minimum (ties to the lowest
    index), on values with many exact ties, +inf entries and all-equal rows."""
    import jax
    import jax.numpy as jnp

    from apfjax import planner

    rng = np.random.default_rng(3)
    u = rng.integers(0, 6, size=(300, 120)).astype(np.float32)
    u[rng.random(u.shape) < 0.2] = np.inf
    u[0] = 2.0
    u[1] = np.inf
    u[2, 119] = -1.0
    got = np.asarray(jax.jit(jax.vmap(planner.first_argmin))(jnp.asarray(u)))
    np.testing.assert_array_equal(got, np.argmin(u, axis=1))


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["adaptive", "traditional"])
def test_metrics_only_rollout_ends_early_with_the_same_results(scenarios, variant):
    """Without trajectories the rollout stops once every run has ended (a while loop of
    blocks of steps, not a scan of max_steps): the same metrics, bit for bit in float64,
    for a grid, for a max_steps that is not a whole number of blocks, and for budgets
    that end runs before max_steps."""
    import jax

    params = apfjax.Params(variant=variant, restore="gradual", sigma=[0.5, 1.0], lam=[0.2, 0.35], budget_ratio=3.0)
    with jax.enable_x64(True):
        batch, arrays = scenarios.batch("float64"), params.as_arrays("float64")
        for steps in (planner.STAGE_BLOCK * 5 + 3, 400):  # runs still stepping at the end; all ended long before
            fast, none = planner.simulate_batch_jit(batch, arrays, max_steps=steps, trajectories=False, grid=True, cull=0)
            scan, _ = planner.simulate_batch_jit(batch, arrays, max_steps=steps, trajectories=True, grid=True, cull=0)
            assert none is None
            for name in apfjax.METRIC_NAMES:
                if name == "final_distance":  # |p - g| of equal positions, in a program fused otherwise: its last bit may differ
                    np.testing.assert_allclose(fast.final_distance, scan.final_distance, rtol=4e-16, atol=1e-300)
                else:
                    np.testing.assert_array_equal(getattr(fast, name), getattr(scan, name), err_msg=f"{name}, {steps} steps")
        statuses = np.asarray(fast.status)
        assert len(np.unique(statuses)) > 1 and int(np.asarray(fast.steps).max()) < 400  # every run ended by its budget
