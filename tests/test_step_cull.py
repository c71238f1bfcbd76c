"""The heading choice culled per step (apfjax.choice): the kept slots hold every slot that is
the exponent's minimum at some heading, the culled choice is the same heading as on every
slot (also when lanes overflow the capacity and are chosen again), and the programs that
cull per step give the same bits as with culling off."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import apfjax
from apfjax import choice, culling, kernels, planner, potentials
from apfjax.generators import generate


def _scenes(count, obstacles, seed, arena=20.0):
    return generate("random", {"count": count, "seed": seed, "obstacles": obstacles, "min_distance": 12.0,
                               "arena": [0, 0, arena, arena]})


def _lanes(scenes, dtype, seed, **params):
    """B lanes of the scenes with positions around their obstacles (many next to one, some
    far), each lane with its own parameters, as the programs hold them."""
    batch = scenes.batch(dtype)
    B, M = batch.obstacle_mask.shape
    rng = np.random.default_rng(seed)
    near = np.asarray(batch.obstacle_xy)[np.arange(B), rng.integers(0, M, B)]
    offset = rng.normal(0.0, 1.5, (B, 2)) * np.where(rng.random(B) < 0.8, 1.0, 6.0)[:, None]
    p = jnp.asarray(near + offset, dtype)
    arrays = apfjax.Params(**{"sigma": 0.9, "w2": 300.0, "lam": 0.2, **params}).as_arrays(dtype)
    lane_params = jax.tree.map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), arrays)
    w2cur = jnp.asarray(rng.choice([0.0, 0.3, 300.0, 1e5], B), dtype)
    return p, w2cur, batch, lane_params


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_the_kept_slots_hold_every_minimum(dtype):
    ctx = jax.enable_x64(dtype == "float64")
    with ctx:
        p, _, batch, lane_params = _lanes(_scenes(512, 16, seed=1), dtype, seed=2)
        headings = planner.heading_constant(120, p.dtype)
        picked, more = jax.jit(lambda p, b, pa: choice.remaining_slots(p, culling.slot_major(b), b.robot_radius, pa, 16))(
            p, batch, lane_params)
        base, sx, sy = jax.vmap(potentials.exponent_terms)(p, batch, lane_params)  # (B, M)
        terms = np.asarray(base)[:, :, None] + np.asarray(sx)[:, :, None] * np.asarray(headings[:, 0]) \
            + np.asarray(sy)[:, :, None] * np.asarray(headings[:, 1])  # (B, M, K)
        winners = terms == terms.min(axis=1, keepdims=True)  # slots attaining the minimum, per heading
        kept = np.asarray(picked).T.astype(int)  # (B, 16), M: none
        assert not np.asarray(more).any()
        for lane in range(p.shape[0]):
            need = set(np.nonzero(winners[lane].any(axis=1))[0])
            assert need <= set(kept[lane]), (lane, need, kept[lane])
        counts = (kept < 16).sum(axis=1)
        assert counts.mean() < 6  # and it culls: most slots can never be the minimum


@pytest.mark.parametrize("dtype, capacity", [pytest.param("float32", 1, marks=pytest.mark.slow), pytest.param("float32", 4, marks=pytest.mark.slow),
                                             pytest.param("float64", 1, marks=pytest.mark.slow), ("float64", 4)])
def test_the_culled_choice_is_the_choice_on_every_slot(dtype, capacity, monkeypatch):
    # capacity 1 overflows in most lanes: they are chosen again, a few at a time (several
    # passes of the loop that does it).
    monkeypatch.setattr(choice, "FIX_SHARE", 64)
    with jax.enable_x64(dtype == "float64"):
        p, w2cur, batch, lane_params = _lanes(_scenes(1024, 12, seed=3), dtype, seed=4, w_a=0.7)
        B = p.shape[0]
        active = jnp.asarray(np.random.default_rng(5).random(B) < 0.9)
        culled = jax.jit(lambda p, w, a, b, pa: choice.choose_headings(p, w, a, b, culling.slot_major(b), pa, capacity))(
            p, w2cur, active, batch, lane_params)
        full = jax.jit(jax.vmap(choice.full_choice))(p, w2cur, batch, lane_params)
        np.testing.assert_array_equal(np.asarray(culled)[np.asarray(active)], np.asarray(full)[np.asarray(active)])


def test_capacity_rule():
    adaptive, traditional = apfjax.Params(), apfjax.Params(variant="traditional", eta=10.0, rho0=1.0)
    assert choice.step_capacity(10, adaptive) == choice.STEP_CAPACITY
    assert choice.step_capacity(choice.STEP_CULL_ABOVE, adaptive) is None
    assert choice.step_capacity(10, adaptive, cull=0) is None
    assert choice.step_capacity(10, traditional) is None


@pytest.mark.slow  # sixteen compiled programs
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_programs_culled_per_step_give_the_same_results(dtype, monkeypatch):
    """The every-lane metrics program, the rollout with trajectories, the work queue and the
    block program (with its trajectories) cull per step at 12 obstacles. Against the same programs with the cull
    made unreachable, every metric and trajectory is the same bits in float64. In float32
    a run may take the other heading at a near-tie (XLA:CPU contracts multiplies and adds
    into fused multiply-adds differently in differently fused programs, docs/numerics.md):
    at most one run in fifty differs there."""
    scenes = _scenes(96, 12, seed=6)
    params = apfjax.Params(restore="gradual", sigma=[0.6, 1.1], w2=300.0, lam=0.2, budget_ratio=4.0)

    def everything():
        jax.clear_caches()
        with jax.enable_x64(dtype == "float64"):
            batch, arrays = scenes.batch(dtype), params.as_arrays(dtype)
            until_done, _ = planner.simulate_batch_jit(batch, arrays, max_steps=200, trajectories=False, grid=True)
            scan, scan_traces = planner.simulate_batch_jit(batch, arrays, max_steps=200, trajectories=True, grid=True)
            queue = kernels.simulate_queue_jit(batch, arrays, max_steps=200, lanes=64)
            block, traces = kernels.simulate_block(batch, arrays, max_steps=200, lanes=192, trajectories=True)
            return [[np.asarray(a).reshape(192, -1) for a in m] for m in (until_done, scan, scan_traces, queue, block, traces)]

    culled = everything()
    monkeypatch.setattr(choice, "STEP_CULL_ABOVE", 10**6)
    plain = everything()
    for program, (a, b) in enumerate(zip(culled, plain)):
        differs = np.zeros(192, bool)
        for x, y in zip(a, b):
            differs |= (_bits(x) != _bits(y)).any(axis=1)
        assert differs.sum() <= (0 if dtype == "float64" else 192 // 50), (program, np.nonzero(differs))
    assert len(np.unique(culled[0][0])) > 1  # runs end in more than one way


def _bits(a):
    return a.view({8: np.uint64, 4: np.uint32}[a.itemsize]) if a.dtype.kind == "f" else a
