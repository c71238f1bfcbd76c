"""Time: ``speed`` and ``time_limit`` (docs/method.md, "Time"). Each step takes ``dt = lam /
speed``; a run's ``time`` is ``steps * dt``; the step budget is also at most
``max(floor(time_limit / dt), 1)``; ``time_limit = inf`` (the default) changes nothing."""

import math

import numpy as np
import pyarrow as pa
import pytest

import apfjax
from apfjax import limits
from apfjax.errors import InputError
from tests import reference

MAX_STEPS = 160
LAM = 0.2
# (speed, time_limit) per grid point of one float64 rollout: the first three leave the
# budget alone (speed alone changes only time), the next three cut it to 25, 100 and 1
# steps (a limit shorter than one step still allows one), the last is finite but longer
# than any budget.
POINTS = [(1.0, math.inf), (0.5, math.inf), (3.0, math.inf), (0.5, 10.0), (2.0, 10.0), (1.0, 0.1), (1.0, 1e9)]
CUT = {3: 25, 4: 100, 5: 1}


def _grid_params(**fixed) -> apfjax.Params:
    speed, time_limit = (np.array(v) for v in zip(*POINTS))
    return apfjax.Params(lam=LAM, speed=speed, time_limit=time_limit, **fixed)


@pytest.fixture(scope="module")
def scenes(random_scenarios):
    return random_scenarios.subset(range(30))


@pytest.fixture(scope="module")
def grid_run(scenes):
    return apfjax.rollout(scenes, _grid_params(restore="gradual", sigma=1.2, w2=150.0), max_steps=MAX_STEPS, dtype="float64")


@pytest.fixture(scope="module")
def reference_runs(scenes):
    dicts = reference.scenario_dicts(scenes)
    return [[reference.plan(sc, dict(restore="gradual", sigma=1.2, w2=150.0, lam=LAM, speed=s, time_limit=t), MAX_STEPS)
             for sc in dicts] for s, t in POINTS]


# ----------------------------------------------------------------------------- the parameters


@pytest.mark.parametrize("change,field", [
    (dict(speed=0.0), "speed"), (dict(speed=-1.0), "speed"), (dict(speed=math.nan), "speed"), (dict(speed=math.inf), "speed"),
    (dict(time_limit=0.0), "time_limit"), (dict(time_limit=-1.0), "time_limit"), (dict(time_limit=math.nan), "time_limit"),
    (dict(time_limit=-math.inf), "time_limit"), (dict(time_limit=np.array([5.0, math.nan])), "time_limit"),
    (dict(speed=np.array([1.0, 0.0])), "speed"),
])
def test_bad_speed_or_time_limit_is_one_line_naming_the_field(change, field):
    with pytest.raises(InputError) as info:
        apfjax.Params(**change).validate()
    assert info.value.field == field and len(str(info.value).splitlines()) == 1, str(info.value)


def test_defaults_and_an_infinite_time_limit():
    p = apfjax.Params()
    assert p.speed == 1.0 and p.time_limit == math.inf
    assert "speed" in apfjax.NUMERIC_FIELDS and "time_limit" in apfjax.NUMERIC_FIELDS
    from apfjax.params import reads

    for variant in ("adaptive", "traditional"):  # both variants read both: never null in the tables
        assert reads(variant, "speed") and reads(variant, "time_limit")
    apfjax.Params(time_limit=np.array([1.0, math.inf]), speed=np.array([0.5, 2.0])).validate()
    limits.check_parameters({"time_limit": [math.inf, 10.0]}, "float32", "here")  # inf is no limit in any dtype
    with pytest.raises(InputError, match="speed"):
        limits.check_parameters({"speed": [1e20]}, "float32", "here")


def _sweep_file(tmp_path, body: str):
    path = tmp_path / "time.toml"
    path.write_text('name = "time"\n[[scenarios]]\ngenerator = "paper"\n' + body)
    return path


@pytest.mark.parametrize("body,field", [
    ("[grid]\nspeed = [1.0, 0.0]\n", "grid.speed"),
    ("[grid]\nspeed = [1.0, inf]\n", "grid.speed"),
    ("[grid]\nspeed = [1.0, nan]\n", "grid.speed"),
    ("[params]\ntime_limit = nan\n", "params.time_limit"),
    ("[params]\ntime_limit = 0\n", "params.time_limit"),
    ("[params]\ntime_limit = -inf\n", "params.time_limit"),
    ("[params]\nspeed = -1\n", "params.speed"),
    ("[grid]\ntime_limit = [10.0, -1.0]\n", "grid.time_limit"),
])
def test_a_sweep_file_refuses_bad_values_naming_the_key(tmp_path, body, field):
    from apfjax.sweep.spec import load_sweep

    path = _sweep_file(tmp_path, body)
    with pytest.raises(InputError) as info:
        load_sweep(path)
    line = str(info.value)
    assert info.value.field.startswith(field) and str(path) in line and len(line.splitlines()) == 1, line  # grid.speed[1]


def test_a_sweep_file_takes_an_infinite_time_limit_and_its_largest_budget(tmp_path):
    """``inf`` in [params] or on an axis; the default max_steps is the largest budget of the
    (grid point x scenario) table, the time term included."""
    from apfjax.sweep.spec import load_sweep

    spec = load_sweep(_sweep_file(tmp_path, "[params]\ntime_limit = inf\n"))
    assert spec.values("time_limit") == (math.inf,)
    spec = load_sweep(_sweep_file(tmp_path, "[grid]\nspeed = [0.5, 1.0, 4.0]\ntime_limit = [3.0, 7.5, inf]\n"
                                            "lam = [0.1, 0.3]\nbudget_ratio = [1.5, 3.0]\n"))
    scenarios = spec.load_scenarios()
    dist = np.hypot(*(scenarios.goal - scenarios.start).T)
    points = spec.grid_points()
    table = [[reference_budget(d, p) for d in dist] for p in points]
    assert spec.with_max_steps(scenarios).max_steps == int(np.max(table))
    columns = apfjax.Params.stack(points)
    assert limits.largest_budget(scenarios, columns) == int(np.max(table))
    host = limits.step_budgets(dist[None, :], apfjax.Params(**{f: getattr(columns, f)[:, None] for f in apfjax.NUMERIC_FIELDS}))
    assert np.array_equal(host, np.array(table, np.float64))


def reference_budget(dist: float, point: dict, max_steps: int = 10**9) -> int:
    """The step budget in plain Python float64 (as tests/reference.py computes it)."""
    dt = point["lam"] / point["speed"]
    budget = min(max_steps, math.ceil(point["budget_ratio"] * dist / point["lam"]))
    return budget if math.isinf(point["time_limit"]) else min(budget, max(math.floor(point["time_limit"] / dt), 1))


def test_plan_refuses_a_bad_speed_or_time_limit_in_process(capsys):
    from apfjax.cli import main

    for flag, value in (("--speed", "0"), ("--speed", "inf"), ("--time-limit", "-1"), ("--time-limit", "nan"), ("--time_limit", "0")):
        assert main(["plan", "--paper", flag, value]) == 2
        err = capsys.readouterr().err.strip()
        want = "--speed" if flag == "--speed" else "--time-limit"
        assert len(err.splitlines()) == 1 and f"command line: {want}: " in err, err


def test_results_check_refuses_an_impossible_time():
    from apfjax.results_check import check_metric_values

    good = pa.table({"status": ["reached", "timeout"], "steps": pa.array([3, 5], pa.int32()), "time": [0.6, 1.0]})
    check_metric_values(good, "results.parquet", 10)
    for bad in ([-0.1, 1.0], [math.nan, 1.0], [0.6, math.inf]):
        with pytest.raises(InputError) as info:
            check_metric_values(good.set_column(2, "time", pa.array(bad)), "results.parquet", 10)
        assert info.value.field == "time"


def test_every_reader_takes_time():
    from apfjax.compare.measures import METRICS, higher_is_better
    from apfjax.sensitivity.command import RUN_METRICS
    from apfjax.sweep.spec import SUMMARY_COLUMNS

    assert "time" in METRICS and not higher_is_better("time") and "time" in RUN_METRICS
    assert SUMMARY_COLUMNS.index("median_time_success") == SUMMARY_COLUMNS.index("median_steps_success") + 1


# ----------------------------------------------------------------------------- the kernel's budget


def _kernel_budgets(dtype, max_steps, **values):
    """The kernel's step_budget of one scene (start (0, 0), goal (3, 4)) at each parameter point."""
    import jax

    from apfjax import planner

    scene = apfjax.Scenarios.from_records([{"start": [0, 0], "goal": [3, 4], "robot_radius": 0.1, "obstacles": []}])
    with jax.enable_x64(dtype == "float64"):
        one = jax.tree.map(lambda a: a[0], scene.batch(dtype))
        params = apfjax.Params(**values).as_arrays(dtype)
        return np.asarray(jax.jit(jax.vmap(lambda p: planner.step_budget(one, p, max_steps)))(params))


def test_the_kernels_budget_is_the_hosts_in_float64():
    """Limits at and around whole numbers of steps: the kernel's budget (float64) equals the
    host's (limits.step_budgets) and the plain Python one, the time term deciding."""
    rng = np.random.default_rng(3)
    n = 400
    lam, speed = rng.uniform(0.05, 0.5, n), rng.uniform(0.1, 5.0, n)
    dt = lam / speed
    time_limit = rng.integers(0, 300, n) * dt * rng.choice([1 - 1e-15, 1.0, 1 + 1e-15], n) + rng.choice([0.0, 1e-9], n)
    time_limit = np.maximum(time_limit, 1e-6)
    got = _kernel_budgets("float64", 10**6, lam=lam, speed=speed, time_limit=time_limit, budget_ratio=1e4)
    params = apfjax.Params(lam=lam, speed=speed, time_limit=time_limit, budget_ratio=1e4)
    assert np.array_equal(got, limits.step_budgets(5.0, params, 10**6))
    want = [reference_budget(5.0, dict(lam=a, speed=b, time_limit=c, budget_ratio=1e4), 10**6) for a, b, c in zip(lam, speed, time_limit)]
    assert np.array_equal(got, want)
    assert (got == 1).any() and (got < 300).all()  # the time term decided every one


def test_the_float32_budget_never_overflows_and_is_at_least_one():
    t = np.float32
    lam, speed = np.array([0.2, 0.2, 1e-3, 0.2, 0.2, 0.3]), np.array([1.0, 1.0, 1e12, 1e-3, 1.0, 0.7])
    time_limit = np.array([math.inf, 0.05, 1e14, 1e-10, 7.3, 4.1])
    got = _kernel_budgets("float32", 10**6, lam=lam, speed=speed, time_limit=time_limit, budget_ratio=1e6)
    assert got.dtype == np.int32
    assert got[0] == 10**6 and got[2] == 10**6  # no limit; a quotient of 1e29 steps, clamped before the cast
    assert got[1] == 1 and got[3] == 1  # a limit shorter than one step: one step
    for i in (4, 5):
        assert got[i] == np.floor(t(time_limit[i]) / (t(lam[i]) / t(speed[i])))
    # the ratio term still decides when it is the smaller: ceil(2 * 5 / 0.2) = 50
    one = np.ones(1)
    assert _kernel_budgets("float32", 10**6, lam=0.2 * one, time_limit=1e3 * one, budget_ratio=2.0 * one).item() == 50


# ----------------------------------------------------------------------------- runs


def test_float64_agrees_with_the_reference_where_the_limit_cuts(grid_run, reference_runs):
    cut = 0
    for g, runs in enumerate(reference_runs):
        for i, ref in enumerate(runs):
            assert grid_run.status_names[g, i] == ref["status"], (g, i)
            assert grid_run.steps[g, i] == ref["steps"], (g, i)
            assert grid_run.time[g, i] == ref["time"], (g, i)
            np.testing.assert_array_equal(grid_run.heading[g, i, :ref["steps"]], ref["headings"])
        if g in CUT:
            timeouts = grid_run.status_names[g] == "timeout"
            assert (grid_run.steps[g] <= CUT[g]).all() and (grid_run.steps[g][timeouts] == CUT[g]).all()
            cut += int(timeouts.sum())
    assert cut > 20 and len(set(grid_run.status_names[4])) >= 2  # it has teeth


def test_time_is_steps_times_dt(grid_run):
    speed, time_limit = (np.array(v)[:, None] for v in zip(*POINTS))
    assert grid_run.time.dtype == np.float64 and grid_run.time.shape == grid_run.steps.shape
    assert np.array_equal(grid_run.time, grid_run.steps * (LAM / speed))
    np.testing.assert_allclose(grid_run.time, grid_run.steps * LAM / speed, rtol=1e-15)
    within = np.broadcast_to(time_limit, grid_run.time.shape)
    limited = np.isfinite(within) & (within >= LAM / speed)  # (a limit below one step still allows one)
    assert (grid_run.time[limited] <= within[limited] * (1 + 1e-12)).all()
    assert "time" in grid_run.metrics() and list(grid_run.metrics())[-1] == "time"


def test_speed_changes_only_time_and_the_limit_only_the_budget(grid_run):
    """Without a limit every speed gives the same runs, bit for bit, but for time; a finite
    limit above every budget changes nothing; a limit that cuts the budget gives the runs
    without it, stopped at the cut."""
    fields = ("positions", "w2cur", "heading", *apfjax.METRIC_NAMES)
    for g in (1, 2, 6):
        for name in fields:
            assert np.array_equal(getattr(grid_run, name)[g], getattr(grid_run, name)[0], equal_nan=True), (g, name)
    assert np.array_equal(grid_run.time[1], 2 * grid_run.time[0]) and not np.array_equal(grid_run.time[2], grid_run.time[0])
    free = grid_run.steps[0]
    for g, n in CUT.items():
        early = free <= n  # finished by the cut: the same run
        for name in fields:
            assert np.array_equal(getattr(grid_run, name)[g][early], getattr(grid_run, name)[0][early], equal_nan=True), (g, name)
        late = ~early
        assert (grid_run.steps[g][late] == n).all() and (grid_run.status_names[g][late] == "timeout").all()
        np.testing.assert_array_equal(grid_run.positions[g][late][:, :n + 1], grid_run.positions[0][late][:, :n + 1])
        np.testing.assert_array_equal(grid_run.heading[g][late][:, :n], grid_run.heading[0][late][:, :n])


def test_no_time_limit_is_the_run_that_never_set_one(scenes, grid_run):
    """The grid's first point (time_limit = inf and speed = 1 given as arrays) against a
    rollout whose parameters never name them: the same bits (another program)."""
    plain = apfjax.rollout(scenes, apfjax.Params(restore="gradual", sigma=1.2, w2=150.0, lam=LAM), max_steps=MAX_STEPS, dtype="float64")
    for name in ("positions", "w2cur", "heading", *apfjax.METRIC_NAMES, "time"):
        assert np.array_equal(getattr(plain, name), getattr(grid_run, name)[0], equal_nan=True), name


@pytest.mark.slow  # compiles twice
def test_float32_without_a_limit_is_unchanged_and_with_one_is_cut(scenes):
    fixed = dict(restore="gradual", sigma=1.2, w2=150.0)
    plain = apfjax.rollout(scenes, apfjax.Params(lam=LAM, **fixed), max_steps=MAX_STEPS, trajectories=False)
    grid = apfjax.rollout(scenes, _grid_params(**fixed), max_steps=MAX_STEPS, trajectories=False)
    for name in apfjax.METRIC_NAMES:
        for g in (0, 1, 2, 6):
            assert np.array_equal(getattr(plain, name), getattr(grid, name)[g], equal_nan=True), (g, name)
    for g, n in CUT.items():
        assert (grid.steps[g] <= n).all() and (grid.steps[g][grid.status_names[g] == "timeout"] == n).all()


@pytest.mark.slow
def test_a_grid_over_speed_and_time_limit_compiles_once(scenes):
    import chex
    import jax

    from apfjax import planner

    statics = ("max_steps", "trajectories", "grid")
    chex.clear_trace_counter()
    once = jax.jit(chex.assert_max_traces(planner.simulate_batch, n=1), static_argnames=statics)
    for speed, time_limit in (([1.0, 2.0], [math.inf, math.inf]), ([0.3, 5.0], [4.0, math.inf]), ([1.0, 1.0], [0.01, 1e9])):
        params = apfjax.Params(speed=np.array(speed), time_limit=np.array(time_limit), sigma=np.array([0.5, 1.0]))
        jax.block_until_ready(once(scenes.batch("float32"), params.as_arrays("float32"), max_steps=40, trajectories=False, grid=True))
    chex.clear_trace_counter()


@pytest.mark.slow  # compiles the plan
def test_plan_prints_time(capsys):
    import json

    from apfjax.cli import main

    assert main(["plan", "--paper", "--x64", "--speed", "0.5", "--time-limit", "20", "--json", "--trajectories", "none", "--quiet"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["steps"] for r in rows] == [50] * 3 and all(r["status"] == "timeout" and r["time"] == 50 * (0.2 / 0.5) for r in rows)
    assert main(["plan", "--paper", "--x64", "--trajectories", "none", "--quiet"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:4] == ["scenario", "status", "steps", "time"]
    assert [line.split()[2:4] for line in table[2:5]] == [["67", "13.4"], ["66", "13.2"], ["76", "15.2"]]


@pytest.mark.slow  # a sweep
def test_a_sweep_writes_time_and_its_readers_take_it(tmp_path, capsys):
    import csv

    import pyarrow.parquet as pq

    from apfjax.cli import main
    from apfjax.sweep.runner import run_sweep
    from apfjax.sweep.spec import load_sweep

    path = tmp_path / "time.toml"
    path.write_text('name = "time"\ndtype = "float64"\n[[scenarios]]\ngenerator = "paper"\n[[scenarios]]\ngenerator = "random"\n'
                    'count = 6\nseed = 2\n[grid]\nvariant = ["adaptive", "traditional"]\nspeed = [0.5, 2.0]\n'
                    'time_limit = [12.0, inf]\n')
    out = tmp_path / "out"
    run_sweep(load_sweep(path), out, progress=False, report=False, log=lambda _: None)
    table = pq.read_table(out / "results.parquet")
    assert table.schema.field("time").type == pa.float64()
    assert table.schema.field("speed").type == pa.float64() and table.column("time_limit").null_count == 0
    steps, lam, speed = (table.column(c).to_numpy() for c in ("steps", "lam", "speed"))
    assert np.array_equal(table.column("time").to_numpy(), steps * (lam / speed))
    limited = table.column("time_limit").to_numpy() == 12.0
    assert (steps[limited] <= np.floor(12.0 / (lam[limited] / speed[limited]))).all()
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert all("median_time_success" in r for r in rows) and {r["time_limit"] for r in rows} == {"12", "inf"}
    assert main(["compare", str(out), "--axis", "speed", "--metric", "time"]) == 0
    assert "time" in capsys.readouterr().out
    assert main(["report", str(out)]) == 0
