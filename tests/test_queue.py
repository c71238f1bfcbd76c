"""The sweep kernel (a work queue with early stopping) against the plain scan."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import apfjax
from apfjax import kernels, planner
from apfjax.generators import generate

pytestmark = pytest.mark.slow  # subprocesses, sweeps or many compiles: left out of the quick loop (-m "not slow")

GRID = apfjax.Params(sigma=np.array([0.4, 0.8, 1.6, 0.8]), w2=np.array([80.0, 300.0, 900.0, 300.0]),
                     lam=np.array([0.2, 0.2, 0.3, 0.25]), restore="gradual")


def _both(scenarios, params, dtype, lanes, max_steps=150, n_runs=None):
    with jax.enable_x64(dtype == "float64"):
        args = (scenarios.batch(dtype), params.as_arrays(dtype))
        plain, _ = planner.simulate_batch_jit(*args, max_steps=max_steps, trajectories=False, grid=True)
        queued = kernels.simulate_queue_jit(*args, n_runs, max_steps=max_steps, lanes=lanes, refill_every=5)
        return jax.tree.map(np.asarray, plain), jax.tree.map(np.asarray, queued)


@pytest.mark.parametrize("lanes", [7, 64, 1000])
@pytest.mark.parametrize("variant", ["adaptive", "traditional"])
def test_queue_equals_scan_in_float64(random_scenarios, lanes, variant):
    params = GRID.replace(variant=variant)
    plain, queued = _both(random_scenarios.subset(range(60)), params, "float64", lanes)
    for name in apfjax.METRIC_NAMES:
        a, b = getattr(plain, name), getattr(queued, name)
        if name in ("status", "steps", "stall_events"):
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:  # identical decisions; sums may round differently by the last ulp
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=name)


def test_queue_agrees_in_float32(random_scenarios):
    plain, queued = _both(random_scenarios.subset(range(60)), GRID, "float32", 64)
    same = (plain.status == queued.status) & (plain.steps == queued.steps)
    assert same.mean() >= 0.97  # near-ties may legitimately go the other way (docs/method.md, numerics)


def test_queue_skips_padding_and_stops_early():
    sc = generate("random", {"count": 40, "seed": 3})
    plain, queued = _both(sc, GRID, "float64", 16, n_runs=jnp.asarray(3 * 40 + 7, jnp.int32))
    flat_p = jax.tree.map(lambda a: a.reshape(-1), plain)
    flat_q = jax.tree.map(lambda a: a.reshape(-1), queued)
    np.testing.assert_array_equal(flat_q.steps[: 127], flat_p.steps[: 127])
    assert (flat_q.steps[127:] == 0).all()  # never run


@pytest.mark.parametrize("cull", [0, 4])
def test_queue_with_few_refills_a_block(random_scenarios, monkeypatch, cull):
    """At most REFILL_LANES lanes are refilled a block, the others waiting: with 3, most
    free lanes wait a block or more, and every run still gives the scan's result (culled
    or not)."""
    monkeypatch.setattr(kernels, "REFILL_LANES", 3)
    scenarios = random_scenarios.subset(range(30))
    with jax.enable_x64(True):
        args = (scenarios.batch("float64"), GRID.as_arrays("float64"))
        plain, _ = planner.simulate_batch_jit(*args, max_steps=120, trajectories=False, grid=True)
        queued = kernels.simulate_queue(*args, max_steps=120, lanes=32, refill_every=5, cull=cull)
    for name in ("status", "steps", "stall_events", "path_length", "min_clearance"):
        np.testing.assert_array_equal(np.asarray(getattr(plain, name)), np.asarray(getattr(queued, name)), err_msg=name)


def test_the_tail_narrows_to_a_quarter_once():
    assert kernels.tail_widths(128) == (128, 32)
    assert kernels.tail_widths(4096) == (4096, 1024)
    assert kernels.tail_widths(63) == (63,)  # a quarter would be under 16 lanes
    assert kernels.tail_widths(128, 0) == (128,)
    assert kernels.tail_widths(64, 100) == (64, 63)  # never as wide as the queue


@pytest.mark.parametrize("obstacles, cull", [(12, "auto"), (40, 4)], ids=["per-step", "blocks"])
def test_the_narrow_tail_gives_the_same_runs(obstacles, cull):
    """Every run that the queue hands to its narrower tail (at most 8 of 48 lanes, many runs
    still going, some idle lanes; culled per step, so the tail steps every slot, or in
    blocks) gives the scan's float64 metrics."""
    sc = generate("random", {"count": 40, "seed": 11, "obstacles": obstacles, "radius": [0.3, 0.8]})
    with jax.enable_x64(True):
        args = (sc.batch("float64"), GRID.as_arrays("float64"))
        plain, _ = planner.simulate_batch_jit(*args, max_steps=160, trajectories=False, grid=True)
        narrow = kernels.simulate_queue_jit(*args, max_steps=160, lanes=48, refill_every=5, cull=cull, tail=8)
    assert (np.asarray(plain.steps) > 100).sum() > 8  # runs long enough to be in the tail
    for name in apfjax.METRIC_NAMES:
        a, b = (np.asarray(getattr(m, name)) for m in (plain, narrow))
        if name in ("status", "steps", "stall_events"):
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=name)
