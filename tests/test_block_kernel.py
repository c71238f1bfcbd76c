"""The small-chunk kernel (every run in a lane of its own, trajectories kept) and the
restore rule as a traced value, against the plain scan of apfjax.planner."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import apfjax
from apfjax import kernels, planner
from apfjax.generators import generate

GRID = apfjax.Params(sigma=np.array([0.4, 0.8, 1.6]), w2=np.array([80.0, 300.0, 900.0]), lam=np.array([0.2, 0.2, 0.3]))
EXACT = ("status", "steps", "stall_events")


def _assert_metrics_equal(a, b, close=True):
    for name in apfjax.METRIC_NAMES:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if name in EXACT or not close:
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:  # the same decisions; a sum may round differently in its last bit
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12, err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("restore", ["reset", "gradual"])
@pytest.mark.parametrize("variant", ["adaptive", "traditional"])
def test_block_equals_scan_with_trajectories_in_float64(random_scenarios, variant, restore):
    sc = random_scenarios.subset(range(40))
    params = GRID.replace(variant=variant, restore=restore)
    with jax.enable_x64(True):
        plain, traces = planner.simulate_batch_jit(sc.batch("float64"), params.as_arrays("float64"), max_steps=150, grid=True)
        canon, gradual = kernels.without_restore(params)
        n = 3 * 40 - 5  # the last five runs are padding: never run
        metrics, traj = kernels.simulate_block_grid_jit(sc.batch("float64"), canon.as_arrays("float64"), jnp.int32(n), gradual,
                                                        max_steps=150, trajectories=True)
    flat = lambda t: jax.tree.map(lambda a: np.asarray(a).reshape((-1,) + np.shape(a)[2:])[:n], t)  # noqa: E731
    _assert_metrics_equal(flat(plain), flat(metrics))
    positions, w2 = flat(traces.position), flat(traces.w2cur)
    np.testing.assert_allclose(flat(traj.position), positions, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(flat(traj.w2cur), w2)
    assert (np.asarray(metrics.steps).reshape(-1)[n:] == 0).all()


@pytest.mark.slow  # several programs compiled: left out of the quick loop
def test_block_equals_queue_in_float32():
    """Small chunks and large ones go through different programs; they take the same steps."""
    sc = generate("random", {"count": 30, "seed": 8, "obstacles": [2, 9]})
    params, gradual = kernels.without_restore(GRID.replace(restore="gradual"))
    args = (sc.batch("float32"), params.as_arrays("float32"), jnp.int32(90))
    queue = kernels.simulate_queue_jit(*args, 0, gradual, max_steps=120, lanes=4096)
    block, _ = kernels.simulate_block_grid_jit(*args, gradual, max_steps=120, trajectories=False)
    same = (np.asarray(queue.status) == np.asarray(block.status)) & (np.asarray(queue.steps) == np.asarray(block.steps))
    assert same.mean() >= 0.97  # float32 near-ties may go either way between programs (docs/method.md, numerics)


@pytest.mark.slow  # several programs compiled: left out of the quick loop
def test_traced_restore_equals_the_static_rule(random_scenarios):
    """One program for both restore rules takes exactly the steps of each rule's own program."""
    sc = random_scenarios.subset(range(50))
    for restore in ("reset", "gradual"):
        params = GRID.replace(restore=restore, kappa=0.5)
        with jax.enable_x64(True):
            args = (sc.batch("float64"), params.as_arrays("float64"))
            static = kernels.simulate_queue_jit(*args, max_steps=150, lanes=64)
            canon, gradual = kernels.without_restore(params)
            traced = kernels.simulate_queue_jit(sc.batch("float64"), canon.as_arrays("float64"), None, 0, gradual,
                                                max_steps=150, lanes=64)
        _assert_metrics_equal(static, traced, close=False)


@pytest.mark.slow  # several programs compiled: left out of the quick loop
def test_replay_uses_one_program_for_both_rules(random_scenarios):
    sc = random_scenarios.subset(range(12))
    points = [{**dict(zip(apfjax.NUMERIC_FIELDS, [getattr(apfjax.Params(), f) for f in apfjax.NUMERIC_FIELDS])), "K": 120,
               "restore": r, "variant": "adaptive", "collision_check": "positions", "w2": w}
              for r in ("reset", "gradual") for w in (100.0, 600.0)]
    g = np.repeat(np.arange(4), 12)
    s = np.tile(np.arange(12), 4)
    kernels.run_lanes_jit.clear_cache()
    positions, w2cur, status, steps = kernels.replay(sc, points, s, g, max_steps=120, dtype="float64")
    assert kernels.run_lanes_jit._cache_size() == 1
    for i, p in enumerate(points):
        with jax.enable_x64(True):
            params = apfjax.Params(**{k: v for k, v in p.items()})
            _, traces = planner.simulate_batch_jit(sc.batch("float64"), params.as_arrays("float64"), max_steps=120)
        np.testing.assert_allclose(positions[g == i], np.asarray(traces.position), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(w2cur[g == i], np.asarray(traces.w2cur))
