"""Splitting a chunk over several host CPU devices gives the results of one device.

The devices must be set before JAX starts, so the check runs in a fresh process."""

import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.slow  # subprocesses, sweeps or many compiles: left out of the quick loop (-m "not slow")

SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np, jax.numpy as jnp
    jax.config.update("jax_num_cpu_devices", 2)
    jax.config.update("jax_enable_x64", True)
    import apfjax
    from apfjax import kernels
    from apfjax.generators import generate
    assert len(jax.devices()) == 2
    sc = generate("random", {"count": 37, "seed": 5, "obstacles": [0, 12]})
    for dtype in ("float64", "float32"):
        p = apfjax.Params(sigma=np.array([0.5, 1.0, 2.0]), w2=np.array([100.0, 300.0, 50.0]), restore="gradual").as_arrays(dtype)
        args = (sc.batch(dtype), p)
        for n in (111, 100, 1):
            one = kernels.simulate_queue_jit(*args, jnp.int32(n), max_steps=120, lanes=64)
            two = kernels.simulate_queue_sharded_jit(*args, jnp.int32(n), max_steps=120, lanes=64, devices=tuple(jax.devices()))
            for name in apfjax.METRIC_NAMES:
                a, b = np.asarray(getattr(one, name)), np.asarray(getattr(two, name))
                assert a.shape == b.shape == (3, 37), name
                assert np.array_equal(a, b), (dtype, n, name)
    print("ok")
    """
)


def test_two_devices_equal_one():
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-3000:]


ROLLOUT = textwrap.dedent(
    """
    import jax, numpy as np
    jax.config.update("jax_num_cpu_devices", 2)
    import apfjax
    from apfjax import planner
    from apfjax.generators import generate
    assert len(jax.devices()) == 2
    # an odd count (padded), with and without a grid, in both dtypes; one scenario (not split)
    for count, grid, dtype in ((37, False, "float64"), (37, True, "float64"), (37, False, "float32"), (1, False, "float64")):
        sc = generate("random", {"count": count, "seed": 6, "obstacles": [0, 12]})
        p = apfjax.Params(sigma=np.array([0.5, 2.0]), w2=np.array([100.0, 50.0])) if grid else apfjax.Params(restore="gradual")
        r = apfjax.rollout(sc, p, dtype=dtype, max_steps=150)
        with jax.enable_x64(dtype == "float64"):  # the same program on one device, unsplit
            m, trace = planner.simulate_batch_jit(sc.batch(dtype), p.validate().as_arrays(dtype), max_steps=150, grid=grid)
        assert r.steps.shape == ((2, count) if grid else (count,))
        rtol = 1e-14 if dtype == "float64" else 1e-5
        for name in apfjax.METRIC_NAMES:
            a, b = getattr(r, name), np.asarray(getattr(m, name))
            assert a.shape == b.shape, name
            if name in ("status", "steps", "stall_events"):  # the decisions: the same
                assert np.array_equal(a, b), (count, grid, dtype, name)
            else:  # a distance may differ in its last unit (a differently vectorised program)
                assert np.allclose(a, b, rtol=rtol, atol=0, equal_nan=True), (count, grid, dtype, name)
        assert np.allclose(r.positions, np.asarray(trace.position), rtol=rtol, atol=1e-12), (count, grid, dtype)
    # metrics only, 300 runs a device: the work queue, each device with its share of the runs
    sc = generate("random", {"count": 600, "seed": 7, "obstacles": [0, 12]})
    for dtype in ("float64", "float32"):
        p = apfjax.Params(restore="gradual", budget_ratio=2.0)
        r = apfjax.rollout(sc, p, dtype=dtype, max_steps=200, trajectories=False)
        with jax.enable_x64(dtype == "float64"):
            m, _ = planner.simulate_batch_jit(sc.batch(dtype), p.validate().as_arrays(dtype), max_steps=200, trajectories=False)
        same = (r.status == np.asarray(m.status)) & (r.steps == np.asarray(m.steps)) & (r.stall_events == np.asarray(m.stall_events))
        if dtype == "float64":
            assert same.all(), int((~same).sum())
            for name in apfjax.METRIC_NAMES:
                assert np.allclose(getattr(r, name), np.asarray(getattr(m, name)), rtol=1e-14, atol=0, equal_nan=True), name
        else:  # float32: a near-tie between two headings may go the other way in another program
            assert same.mean() >= 0.99, same.mean()
    print("ok")
    """
)


def test_rollout_splits_the_scenarios_over_every_device():
    """apfjax.rollout on two devices: the scenarios split, the results of one device."""
    done = subprocess.run([sys.executable, "-c", ROLLOUT], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-3000:]
