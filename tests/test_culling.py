"""Exact obstacle culling (apfjax.culling): the near-slot rule is sound, the culled kernels give
the same bits as the unculled ones, and the results agree with the NumPy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import apfjax
from apfjax import culling, kernels, planner
from apfjax.generators import generate
from tests import reference
from tests.test_agreement import _replay_check

ADAPTIVE = dict(restore="gradual", sigma=1.2, w2=150.0)
TRADITIONAL = dict(variant="traditional", eta=100.0, rho0=1.0, lam=0.25)


def _clutter(count, obstacles, seed, arena=60.0):
    return generate("random", {"count": count, "seed": seed, "obstacles": obstacles, "min_distance": 12.0,
                               "arena": [0, 0, arena, arena]})


def _ring(count, n, seed):
    """Scenes where every obstacle is near at the start: ``n`` equal discs on a circle
    around the start, a gap towards the goal."""
    rng = np.random.default_rng(seed)
    records = []
    for i in range(count):
        start = rng.uniform(20, 30, 2)
        angle = np.linspace(0.3, 2 * np.pi - 0.3, n)
        ring = [[float(start[0] + 1.6 * np.cos(a)), float(start[1] + 1.6 * np.sin(a)), 0.1] for a in angle]
        records.append({"name": f"ring{i}", "start": start.tolist(), "goal": (start + [12.0, 0.0]).tolist(),
                        "robot_radius": 0.3, "obstacles": ring})
    return apfjax.Scenarios.from_records(records, source="ring")


def _cages(count, n, seed):
    """Scenes whose goal sits inside a closed ring of ``n`` small discs, 3 from the start along
    an axis (an exact distance): at a large w2 the robot never gets in and runs to its step
    budget, ``ceil(10 * 3 / lam)``: 250 steps at lam 0.12 (the product with lam's reciprocal,
    ``30 * (1 / 0.12)``, is 250 + 1 ulp: 251)."""
    rng = np.random.default_rng(seed)
    records = []
    for i in range(count):
        goal = np.round(rng.uniform(15, 25, 2))
        ring = [[float(goal[0] + 1.2 * np.cos(a)), float(goal[1] + 1.2 * np.sin(a)), 0.12] for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]
        away = [[-3.0, 0.0], [0.0, 3.0], [3.0, 0.0], [0.0, -3.0]][i % 4]
        records.append({"name": f"cage{i}", "start": (goal + away).tolist(), "goal": goal.tolist(), "robot_radius": 0.3,
                        "obstacles": ring})
    return apfjax.Scenarios.from_records(records, source="cage")


def _bits(a):
    """A float array's bits (so that -0.0 and 0.0 differ, and one ulp shows), else the array."""
    a = np.asarray(a)
    return a.view({8: np.uint64, 4: np.uint32}[a.itemsize]) if a.dtype.kind == "f" else a


# w2 up to 1e6 with kappas that are not powers of two (w2cur / 0.5 is exact however it is
# compiled; w2cur / 0.9 is not), and lam 0.12 (whose reciprocal's product misses the step
# budget of the cages by one step).
LARGE_W2 = dict(sigma=1.2, w2=np.array([300.0, 1e4, 1e5, 1e6]), kappa=np.array([0.5, 0.9, 0.7, 0.9]),
                lam=np.array([0.2, 0.2, 0.12, 0.12]))


def _equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def _near_counts(scenarios, point, positions, steps=planner.CULL_BLOCK, dtype="float64"):
    """(S,) near-slot counts of each scenario at positions (S, 2)."""
    with jax.enable_x64(dtype == "float64"):
        batch = scenarios.batch(dtype)
        S = len(scenarios)
        params = jax.tree.map(lambda a: jnp.broadcast_to(a, (S,)), apfjax.Params(**point).as_arrays(dtype))
        _, count = culling.near_words(jnp.asarray(positions, dtype), culling.slot_major(batch), batch.robot_radius, params,
                                      steps)
        return np.asarray(count)


def test_plan_rules():
    assert culling.choose_layout(culling.CULL_ABOVE, 4096) is None  # few slots: every slot is cheaper
    assert culling.choose_layout(100, 4096) == culling.CullLayout(culling.CAPACITY, culling.SPILL_CAPACITY, 4096 // culling.SPILL_SHARE)
    assert culling.choose_layout(culling.WIDE_ABOVE, 64).capacity == culling.CAPACITY
    assert culling.choose_layout(culling.WIDE_ABOVE + 1, 64).capacity == culling.WIDE_CAPACITY  # dense clutter: more near slots
    assert culling.choose_layout(33, 4096).spill_capacity == 33  # never more than every slot
    assert culling.choose_layout(40, 16).spill_lanes == culling.MIN_SPILL_LANES
    assert culling.choose_layout(1000, 64, 0) is None and culling.choose_layout(1000, 64, None) is None
    assert culling.choose_layout(10, 64, 4) == culling.CullLayout(4, 10, culling.MIN_SPILL_LANES)
    assert culling.choose_layout(10, 64, 12) is None  # a capacity at or above M culls nothing
    for bad in (-1, 1.5, True, "yes"):
        with pytest.raises(ValueError):
            culling.choose_layout(100, 64, bad)
    with pytest.raises(ValueError, match="cull"):
        apfjax.rollout(_clutter(2, 40, 0), max_steps=5, cull="sometimes")


@pytest.mark.slow
def test_capacity_follows_the_near_slots_the_runs_start_with():
    assert culling.capacity_for(culling.CULL_ABOVE, 50) == "auto"  # no culling at all there
    assert culling.capacity_for(100, culling.CAPACITY) == "auto"
    assert culling.capacity_for(100, 23) == 32 and culling.capacity_for(100, 17) == 32 and culling.capacity_for(100, 9) == 16
    assert culling.capacity_for(100, 40) == 0  # 64 of 100 slots: every slot is as cheap
    assert culling.capacity_for(1000, culling.WIDE_CAPACITY) == "auto" and culling.capacity_for(1000, 20) == 32
    # Counted at the starts of every run (here 64 scenes), as apfjax.culling.near_words counts.
    for arena, want in ((60.0, "auto"), (30.0, 16), (20.0, 32)):
        scenes = _clutter(64, 100, 3, arena=arena)
        with jax.enable_x64(True):
            batch, params = scenes.batch("float64"), apfjax.Params(**ADAPTIVE).as_arrays("float64")
            counts = culling.start_near_counts(batch, params, grid=False)
            direct = _near_counts(scenes, ADAPTIVE, scenes.start)
            assert np.array_equal(counts, direct)
            near = int(np.ceil(np.quantile(counts, culling.NEAR_QUANTILE)))
            assert culling.measured_cull(batch, params, grid=False) == culling.capacity_for(100, near) == want, (arena, near)
    # A grid: the runs sampled spread over every point and scenario.
    scenes = _clutter(8, 100, 3, arena=20.0)
    grid = apfjax.Params(lam=np.array([0.1, 0.2, 0.4]), w2=150.0).as_arrays("float32")  # a longer step reaches farther
    counts = culling.start_near_counts(scenes.batch("float32"), grid, grid=True, sample=24)
    per_point = [culling.start_near_counts(scenes.batch("float32"), apfjax.Params(lam=lam, w2=150.0).as_arrays("float32"), grid=False)
                 for lam in (0.1, 0.2, 0.4)]
    assert np.array_equal(counts, np.concatenate(per_point)) and per_point[0].sum() < per_point[2].sum()


@pytest.mark.slow
def test_a_measured_capacity_gives_the_same_bits():
    """Dense clutter (100 obstacles in a 20 x 20 arena): "auto" keeps 32 near slots a lane,
    and the float64 rollout is the same as without culling."""
    scenes = _clutter(16, 100, 5, arena=20.0)
    with jax.enable_x64(True):
        assert culling.measured_cull(scenes.batch("float64"), apfjax.Params(**ADAPTIVE).as_arrays("float64"), grid=False) == 32
    want = apfjax.rollout(scenes, apfjax.Params(**ADAPTIVE), max_steps=60, dtype="float64", cull=0)
    got = apfjax.rollout(scenes, apfjax.Params(**ADAPTIVE), max_steps=60, dtype="float64")
    assert _equal(got.positions, want.positions) and _equal(got.status, want.status) and _equal(got.min_clearance, want.min_clearance)


@pytest.mark.slow
def test_a_sweep_block_culls_by_its_scenes():
    """Every chunk of a sweep's block carries the capacity measured over the block's points
    and all of the sweep's scenes, and its program is keyed by it."""
    from apfjax.sweep import chunks
    from apfjax.sweep.programs import Kernel
    from apfjax.sweep.spec import load_sweep

    spec = load_sweep(_write(CLUTTER_SWEEP))
    scenarios = spec.load_scenarios()
    layout = chunks.layout_chunks(spec, len(scenarios), 16)
    for block in spec.blocks:
        points = apfjax.Params.stack(spec.grid_point(i) for i in range(block.start, block.start + block.size))
        with jax.enable_x64(True):
            want = culling.measured_cull(scenarios.batch("float64"), points.as_arrays("float64"), grid=True)
        assert want == 16
        members = [c for c in layout.chunks if block.start <= c.grid[0] < block.start + block.size]
        for chunk in members:
            inputs = chunks.chunk_inputs(spec, chunk, scenarios)
            assert inputs.cull == want and want in Kernel(16).program_key(inputs)


def _write(text):
    import tempfile
    from pathlib import Path

    path = Path(tempfile.mkdtemp(prefix="apfjax-test-")) / "sweep.toml"
    path.write_text(text)
    return path


@pytest.mark.slow
def test_first_slots_are_the_first_near_slots_in_order():
    rng = np.random.default_rng(0)
    for M in (1, 31, 32, 33, 70, 200):
        mask = rng.random((M, 64)) < rng.choice([0.01, 0.05, 0.3], size=64)
        mask[:, 0] = False  # a lane with none
        mask[:, 1] = True  # and one with all
        words = np.zeros((-(-M // 32), 64), np.uint32)
        for i in range(M):
            words[i // 32] |= mask[i].astype(np.uint32) << np.uint32(i % 32)
        for capacity in (1, 5, 16):
            picked = np.asarray(culling.first_slots(jnp.asarray(words), capacity, M))
            for lane in range(64):
                want = np.flatnonzero(mask[:, lane])[:capacity]
                assert picked[: len(want), lane].tolist() == want.tolist()
                assert (picked[len(want):, lane] == M).all()


@pytest.mark.slow
@pytest.mark.parametrize("point", [ADAPTIVE, TRADITIONAL], ids=["adaptive", "traditional"])
def test_near_rule_keeps_every_obstacle_that_decides(point):
    """Brute force in float64 over candidates in the block's reach: the obstacle that wins
    the adaptive min (or any with a non-zero traditional term), the nearest one and any
    touched one are always near."""
    rng = np.random.default_rng(1)
    sc = _clutter(40, [60, 300], seed=3, arena=40.0)
    prm = {**reference.DEFAULTS, **point}
    steps = planner.CULL_BLOCK
    p0 = rng.uniform(5, 35, (len(sc), 2))
    with jax.enable_x64(True):
        batch = sc.batch("float64")
        params = jax.tree.map(lambda a: jnp.broadcast_to(a, (len(sc),)), apfjax.Params(**point).as_arrays("float64"))
        near = np.asarray(culling.near_mask(jnp.asarray(p0), culling.slot_major(batch), batch.robot_radius, params, steps))
    assert near.sum(axis=0).mean() < 0.3 * sc.obstacle_mask.sum(axis=1).mean()  # it does cull
    reach = steps * prm["lam"]
    for i in range(len(sc)):
        m = sc.obstacle_mask[i]
        o, r, s = sc.obstacle_xy[i][m], sc.obstacle_radius[i][m], sc.obstacle_influence[i][m]
        R = sc.robot_radius[i]
        ang, rad = rng.uniform(0, 2 * np.pi, 4000), reach * np.sqrt(rng.uniform(0, 1, 4000))
        ang[:200], rad[:200] = np.linspace(0, 2 * np.pi, 200), reach  # the rim too
        c = p0[i] + np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
        dist = np.hypot(*(c[:, None, :] - o[None]).transpose(2, 0, 1))  # (points, obstacles)
        ok = near[: len(m), i][m]
        if point.get("variant") == "traditional":
            rho = np.maximum(dist - r - R, 1e-9)
            assert ok[(rho <= prm["rho0"] * s).any(axis=0)].all(), i
        else:
            x = (dist**2 - R**2 - r**2) / (prm["sigma"] * s) ** 2
            assert ok[np.unique(np.argmin(x, axis=1))].all(), i
        assert ok[np.unique(np.argmin(dist - r - R, axis=1))].all(), i
        assert ok[(dist < r + R).any(axis=0)].all(), i


@pytest.mark.slow
@pytest.mark.parametrize("point", [ADAPTIVE, TRADITIONAL], ids=["adaptive", "traditional"])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_a_hint_keeps_every_slot_kept_without_one(point, dtype):
    """The near rule's minima taken over hinted slots only (the last block's, some at
    random, none but padding, or slots that are absent) keep a superset of the slots kept
    without a hint; with the block's own near slots as the hint, the same set."""
    rng = np.random.default_rng(4)
    sc = _clutter(48, [40, 200], seed=9, arena=40.0)
    S, M = len(sc), sc.capacity
    p0 = rng.uniform(5, 35, (S, 2))
    with jax.enable_x64(dtype == "float64"):
        batch = sc.batch(dtype)
        slots = culling.slot_major(batch)
        params = jax.tree.map(lambda a: jnp.broadcast_to(a, (S,)), apfjax.Params(**point).as_arrays(dtype))
        near = lambda p, hint=None: np.asarray(culling.near_mask(jnp.asarray(p, dtype), slots, batch.robot_radius, params,  # noqa: E731
                                                                 planner.CULL_BLOCK, hint))
        exact = near(p0)
        own = np.full((M, S), M, np.int32)
        for lane in range(S):
            idx = np.flatnonzero(exact[:, lane])
            own[: len(idx), lane] = idx
        assert np.array_equal(near(p0, jnp.asarray(own)), exact)
        # The two slots near_words finds attaining the minima are a hint as good as all of them.
        _, _, nearest = culling.near_words(jnp.asarray(p0, dtype), slots, batch.robot_radius, params, planner.CULL_BLOCK,
                                           nearest=True)
        assert np.array_equal(near(p0, nearest), exact)
        assert exact[np.asarray(nearest), np.arange(S)].all()
        moved = p0 + rng.uniform(-1, 1, (S, 2)) * planner.CULL_BLOCK * apfjax.Params(**point).lam  # the next block's start
        last = jnp.asarray(own[: culling.CAPACITY])
        hints = [last, jnp.asarray(rng.integers(0, M, (culling.CAPACITY, S)), jnp.int32),
                 jnp.full((culling.CAPACITY, S), M, jnp.int32)]
        without = near(moved)
        for hint in hints:
            assert (near(moved, hint) | ~without).all()
        assert near(moved, last).sum() <= 1.5 * without.sum()  # the last block's slots are a close hint


@pytest.mark.slow
def test_the_next_hint_holds_the_minima_of_a_respilled_lane():
    """advance's next hint: a lane within its capacity keeps its near slots (and no more);
    for a lane respilled past its capacity, the two slots that attain the near rule's
    minima over every slot are added, so its next hint is never looser than exact."""
    sc = _clutter(16, [40, 120], seed=2, arena=30.0)
    S, M = len(sc), sc.capacity
    with jax.enable_x64(True):
        batch = sc.batch("float64")
        slots = culling.slot_major(batch)
        params = jax.tree.map(lambda a: jnp.broadcast_to(a, (S,)), apfjax.Params(**ADAPTIVE).as_arrays("float64"))
        p = batch.start
        words, count, nearest = culling.near_words(p, slots, batch.robot_radius, params, planner.CULL_BLOCK, nearest=True)
        layout = culling.CullLayout(capacity=2, spill_capacity=M, spill_lanes=S)
        lanes = jnp.arange(S)
        hint0 = (jnp.full((4, S), M, jnp.int32), jnp.zeros((S,), bool))
        out, (hint, ok) = culling.advance(lambda sc, lanes: lanes, batch, lanes, p, params, jnp.ones((S,), bool),
                                          steps=planner.CULL_BLOCK, layout=layout, slots=slots, hint=hint0)
    count, nearest, hint = np.asarray(count), np.asarray(nearest), np.asarray(hint)
    assert np.array_equal(np.asarray(out), np.arange(S)) and np.asarray(ok).all()
    spilled = count > 2
    assert spilled.any() and (~spilled).any()
    assert np.array_equal(hint[2:, spilled], nearest[:, spilled])
    assert (hint[2:, ~spilled] == M).all()


@pytest.mark.slow
@pytest.mark.parametrize("point", [ADAPTIVE, TRADITIONAL], ids=["adaptive", "traditional"])
def test_float64_matches_reference_with_hundreds_of_obstacles(point):
    """200-500 obstacles, culled (and the culled path is the one taken): the headings are
    exactly the NumPy reference's."""
    scenarios = _clutter(6, [200, 500], seed=5)
    assert culling.choose_layout(scenarios.capacity, len(scenarios)) is not None
    result = apfjax.rollout(scenarios, apfjax.Params(**point), max_steps=120, dtype="float64")
    statuses = set()
    for i, sc in enumerate(reference.scenario_dicts(scenarios)):
        ref = reference.plan(sc, point, 120)
        n = ref["steps"]
        statuses.add(ref["status"])
        assert result.status_names[i] == ref["status"] and result.steps[i] == n, i
        np.testing.assert_array_equal(result.heading[i, :n], ref["headings"], err_msg=f"scenario {i}")
        np.testing.assert_allclose(result.positions[i, : n + 1], ref["positions"], rtol=0, atol=1e-9)
        assert abs(result.min_clearance[i] - ref["min_clearance"]) <= 1e-9
    if point is ADAPTIVE:  # (the traditional field traps the robot in every such clutter: all time out)
        assert len(statuses) >= 2, statuses
    # Every block of every running scene fitted the capacity or spilled: none fell back to all slots.
    layout = culling.choose_layout(scenarios.capacity, len(scenarios))
    for b0 in range(0, 120, planner.CULL_BLOCK):
        counts = _near_counts(scenarios, point, result.positions[:, b0])[result.steps > b0]
        assert (counts <= layout.spill_capacity).all() and (counts > layout.capacity).sum() <= layout.spill_lanes, (b0, counts)


@pytest.mark.slow
@pytest.mark.parametrize("point", [ADAPTIVE, TRADITIONAL], ids=["adaptive", "traditional"])
def test_culled_rollout_is_bit_identical(point):
    """simulate_batch culled and not: the same bits. float64 at 33-71 slots over a grid with a
    capacity of 3 (so that lanes spill and blocks fall back), float32 at 200-500 slots."""
    w2 = {"w2": np.array([100.0, 400.0])} if point is ADAPTIVE else {}
    cases = [(_clutter(24, [33, 71], seed=7, arena=30.0), apfjax.Params(**{**point, **w2}), "float64", 3),
             (_clutter(8, [200, 500], seed=8), apfjax.Params(**point), "float32", "auto")]
    for scenarios, params, dtype, cull in cases:
        want = apfjax.rollout(scenarios, params, max_steps=90, dtype=dtype, cull=0)
        got = apfjax.rollout(scenarios, params, max_steps=90, dtype=dtype, cull=cull)
        for field in ("positions", "w2cur", "heading", "status", "steps", "path_length", "min_clearance", "turning"):
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=f"{field} {dtype}")


def _check_w2_rule_and_budget(result, scenarios, params, dtype):
    """Every change of w2cur is the method's (the correctly rounded ``w2cur / kappa``, as the
    NumPy reference computes it), and the cages that time out at lam 0.12 do so at their step
    budget, 250 steps. Returns how many uncapped gradual restores by a kappa that is not a
    power of two it checked."""
    t = np.dtype(dtype).type
    G = params.grid_size
    grid = (slice(None), None, None) if G else ()
    value = lambda f: np.broadcast_to(np.asarray(getattr(params, f), dtype), (G,) if G else ())[grid]  # noqa: E731
    kappa, w2, floor = value("kappa"), value("w2"), value("w2_floor_ratio")
    prev, cur = result.w2cur[..., :-1], result.w2cur[..., 1:]
    up = np.broadcast_to(w2, prev.shape) if params.restore == "reset" else np.minimum(prev / kappa, w2)
    want = np.where(cur > prev, up, np.maximum(kappa * prev, floor * w2))
    changed = cur != prev
    assert np.array_equal(_bits(cur[changed]), _bits(want[changed]))
    cages = np.array([n.startswith("cage") for n in scenarios.names])
    lam = np.broadcast_to(value("lam")[..., 0] if G else value("lam"), result.steps.shape)
    assert np.ceil(t(10) * t(3) / t(0.12)) == 250  # (the reciprocal's product: 251)
    timed_out = cages & (lam == t(0.12)) & (result.status_names == "timeout")
    assert timed_out.any() and (result.steps[timed_out] == 250).all()
    return int((changed & (cur > prev) & (cur < w2) & (np.log2(kappa) % 1 != 0)).sum())


@pytest.mark.parametrize("dtype", ["float64", pytest.param("float32", marks=pytest.mark.slow)])
def test_the_step_divides_exactly_with_shared_or_own_parameters(dtype):
    """The step's two quotients, the gradual restore's ``w2cur / kappa`` and the step budget's
    ``budget_ratio |g - s| / lam``, are the correctly rounded ones whether the lanes share
    kappa and lam (the unculled batch: ``vmap`` over scenarios with the point's parameters
    unbatched) or each lane holds its own (the culled rollout, the sweep's kernels). XLA
    compiles a division by a broadcast as a multiplication by the reciprocal, one ulp off:
    culled and unculled w2cur differed, and a budget by one step."""
    sc = apfjax.Scenarios.concatenate([_clutter(6, [40, 64], seed=1, arena=40.0), _cages(2, 44, seed=3)])
    S = len(sc)
    t = np.dtype(dtype).type
    point = apfjax.Params(restore="gradual", kappa=0.9, w2=1e6, lam=0.12)
    w2cur = np.random.default_rng(0).uniform(1.0, 0.9e6, S).astype(dtype)
    dist = np.sqrt(((sc.goal - sc.start).astype(dtype) ** 2).sum(axis=1))
    want_w2 = np.minimum(w2cur / t(0.9), t(1e6))
    want_budget = np.minimum(np.ceil(t(10) * dist / t(0.12)), 1000).astype(np.int32)
    assert (want_budget[-2:] == 250).all()
    with jax.enable_x64(dtype == "float64"):
        batch = sc.batch(dtype)
        shared = point.as_arrays(dtype)
        own = jax.tree.map(lambda a: jnp.asarray(np.broadcast_to(np.asarray(a), (S,))), shared)
        headings = planner.heading_constant(point.K, dtype)

        def first_step(sc, pa, w2cur):  # a first step never stalls: w2cur <- min(w2cur / kappa, w2)
            budget = planner.step_budget(sc, pa, 1000)
            state = planner.init_state(sc, pa)._replace(w2cur=w2cur)
            state, _ = planner.plan_step(state, jnp.int32(0), sc, pa, headings, budget)
            return state.w2cur, state.status, budget

        for name, in_axes, params in (("shared", (0, None, 0), shared), ("own", (0, 0, 0), own)):
            got_w2, status, budget = jax.jit(jax.vmap(first_step, in_axes=in_axes))(batch, params, jnp.asarray(w2cur))
            assert (np.asarray(status) == planner.RUNNING).all()
            assert np.array_equal(_bits(got_w2), _bits(want_w2)), name
            assert np.array_equal(np.asarray(budget), want_budget), name


@pytest.mark.slow
@pytest.mark.parametrize("restore", ["gradual", "reset"])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_culled_rollout_is_bit_identical_at_large_w2(dtype, restore):
    """Culled and not, 40-64 obstacle slots, a grid with w2 up to 1e6: every metric and every
    trajectory field the same bits, w2cur included (an attack found w2cur one ulp apart in
    hundreds of steps: the unculled batch's lanes share kappa, whose division XLA compiled as
    a multiplication by its reciprocal), and w2cur and the step budgets are the method's."""
    scenarios = apfjax.Scenarios.concatenate([_clutter(5, [40, 64], seed=1, arena=40.0), _cages(2, 44, seed=3)])
    params = apfjax.Params(restore=restore, **LARGE_W2)
    assert culling.choose_layout(scenarios.capacity, len(scenarios) * params.grid_size) is not None
    want = apfjax.rollout(scenarios, params, max_steps=260, dtype=dtype, cull=0)
    got = apfjax.rollout(scenarios, params, max_steps=260, dtype=dtype)
    differ = [name for name in ("positions", "w2cur", "heading", *apfjax.METRIC_NAMES)
              if not np.array_equal(_bits(getattr(got, name)), _bits(getattr(want, name)))]
    assert not differ, differ
    restores = [_check_w2_rule_and_budget(r, scenarios, params, dtype) for r in (want, got)]
    assert restore == "reset" or min(restores) > 100, restores  # it has teeth
    assert len(set(want.status_names.ravel())) >= 2


@pytest.mark.slow
def test_culled_rollout_at_one_point_is_bit_identical():
    """As above at one parameter point (float64, gradual), where the culled rollout's lanes
    hold one broadcast value of each parameter."""
    scenarios = apfjax.Scenarios.concatenate([_clutter(5, [40, 64], seed=1, arena=40.0), _cages(2, 44, seed=3)])
    params = apfjax.Params(restore="gradual", **LARGE_W2).point(3)
    want = apfjax.rollout(scenarios, params, max_steps=260, dtype="float64", cull=0)
    got = apfjax.rollout(scenarios, params, max_steps=260, dtype="float64")
    differ = [name for name in ("positions", "w2cur", "heading", *apfjax.METRIC_NAMES)
              if not np.array_equal(_bits(getattr(got, name)), _bits(getattr(want, name)))]
    assert not differ, differ
    assert min(_check_w2_rule_and_budget(r, scenarios, params, "float64") for r in (want, got)) > 20


@pytest.mark.slow
@pytest.mark.parametrize("point", [ADAPTIVE, TRADITIONAL], ids=["adaptive", "traditional"])
def test_fallback_when_every_obstacle_is_near(point):
    """Ring scenes: all 40 obstacles are near at the start, in every lane, so the first block
    steps on every slot; the results equal the unculled ones and the reference."""
    scenarios = _ring(12, 40, seed=2)
    counts = _near_counts(scenarios, point, scenarios.start)
    assert (counts == 40).all(), counts
    params = apfjax.Params(**point)
    want = apfjax.rollout(scenarios, params, max_steps=60, dtype="float64", cull=0)
    got = apfjax.rollout(scenarios, params, max_steps=60, dtype="float64")
    assert _equal(tuple(got.metrics().values()) + (got.positions, got.heading), tuple(want.metrics().values()) + (want.positions, want.heading))
    for i, sc in enumerate(reference.scenario_dicts(scenarios)):
        ref = reference.plan(sc, point, 60)
        n = ref["steps"]
        assert got.status_names[i] == ref["status"] and got.steps[i] == n
        np.testing.assert_array_equal(got.heading[i, :n], ref["headings"])


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_sweep_kernels_culled_are_bit_identical(dtype):
    """The work queue and the block kernel with its trajectories, culled (a capacity of 2:
    lanes spill and blocks fall back) and not, w2 up to 1e6 with kappas that are not powers
    of two; in float64 their w2cur, statuses and steps are also the unculled rollout's (whose
    lanes share the parameters) and the method's."""
    scenarios = apfjax.Scenarios.concatenate([_clutter(28, [40, 120], seed=9, arena=40.0), _cages(4, 44, seed=5)])
    point = apfjax.Params(restore="gradual", sigma=np.array([0.5, 1.0, 1.5]), w2=np.array([1e6, 1e4, 300.0]),
                          kappa=np.array([0.9, 0.7, 0.5]), lam=np.array([0.12, 0.2, 0.12]))
    N = 3 * len(scenarios)
    with jax.enable_x64(dtype == "float64"):
        batch = scenarios.batch(dtype)
        params, gradual = kernels.without_restore(point)
        params = params.as_arrays(dtype)
        runs = {}
        for cull in (0, 2):
            queue = kernels.simulate_queue_jit(batch, params, None, 0, gradual, max_steps=260, lanes=48, cull=cull)
            block = kernels.simulate_block_grid_jit(batch, params, N, gradual, max_steps=260, trajectories=True, cull=cull)
            runs[cull] = (queue, block)
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(_bits(a), _bits(b)), runs[2], runs[0]))
    statuses = np.bincount(np.asarray(runs[0][0].status).ravel(), minlength=3)
    assert (statuses > 0).sum() >= 2, statuses
    if dtype == "float64":
        metrics, trajectories = runs[0][1]
        result = apfjax.rollout(scenarios, point, max_steps=260, dtype=dtype, cull=0)
        assert np.array_equal(_bits(result.w2cur), _bits(trajectories.w2cur))
        for name in ("status", "steps", "stall_events"):
            assert np.array_equal(getattr(result, name), np.asarray(getattr(metrics, name))), name
        assert _check_w2_rule_and_budget(result, scenarios, point, dtype) > 100


@pytest.mark.slow
@pytest.mark.parametrize("point", [ADAPTIVE, TRADITIONAL], ids=["adaptive", "traditional"])
def test_float32_replay_culled(point):
    scenarios = _clutter(6, [200, 400], seed=12)
    result = apfjax.rollout(scenarios, apfjax.Params(**point), max_steps=160, dtype="float32")  # as _replay_check
    for i in range(len(scenarios)):
        _replay_check(result, scenarios, point, i)


CLUTTER_SWEEP = """
name = "clutter"
max_steps = 120
dtype = "float64"
[[scenarios]]
generator = "random"
count = 12
seed = 4
obstacles = [40, 90]
arena = [0, 0, 30, 30]
min_distance = 10.0
[params]
kappa = 0.9  # w2cur / 0.9 is not exact (w2cur / 0.5 is, however it is compiled)
[grid]
variant = ["adaptive", "traditional"]
sigma = [0.6, 1.2]
restore = ["reset", "gradual"]
"""


@pytest.mark.slow
def test_sweep_results_unchanged_by_culling(tmp_path, monkeypatch):
    """A float64 sweep of 40-90 obstacles, its adaptive chunk (48 runs) through the work queue
    (16 lanes), its traditional one (12 runs) through the block kernel: results.parquet is the
    same with culling and without."""
    import pyarrow.parquet as pq

    from apfjax.sweep import programs
    from apfjax.sweep.runner import run_sweep
    from apfjax.sweep.spec import load_sweep
    from tests.helpers import tables_equal

    path = tmp_path / "clutter.toml"
    path.write_text(CLUTTER_SWEEP)
    monkeypatch.setattr(programs.Kernel.__init__, "__defaults__", (16,))
    tables = {}
    for name, above in (("culled", culling.CULL_ABOVE), ("all", 10**9)):
        monkeypatch.setattr(culling, "CULL_ABOVE", above)
        out = tmp_path / name
        run_sweep(load_sweep(path), out, chunk_runs=96, progress=False)
        tables[name] = pq.read_table(out / "results.parquet")
    assert tables["culled"].num_rows == 12 * 5
    assert tables_equal(tables["culled"], tables["all"])
