"""The shortest-path reference where users meet it: sweep tables, resume, the planner's
paths, the generators' require_feasible, the recording and the plan command."""

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

import apfjax
from apfjax import generators
from apfjax.stats import wilson_interval
from apfjax.sweep import reference as stored
from apfjax.sweep.executors import LocalExecutor
from apfjax.sweep.runner import run_sweep
from apfjax.sweep.spec import load_sweep
from tests.helpers import TINY, cli, tables_equal

# A source that makes infeasible scenes on purpose: big discs packed round start and goal.
CLUTTER = dict(count=24, seed=3, obstacles=30, radius=[0.8, 1.4], arena=[0.0, 0.0, 12.0, 12.0], min_distance=6.0)


def _read_csv(path):
    import csv

    with open(path) as fh:
        return list(csv.DictReader(fh))


def _num(text):
    return math.nan if text == "" else float(text)


@pytest.mark.slow  # the command line or a sweep
def test_sweep_tables_carry_the_reference(small_run):
    path, out, _ = small_run
    scenarios = load_sweep(path).load_scenarios()
    ref = apfjax.shortest_paths(scenarios)
    table = pq.read_table(out / "results.parquet")
    s = table.column("scenario_index").to_numpy()
    np.testing.assert_array_equal(table.column("feasible").to_numpy(zero_copy_only=False), ref.feasible[s])
    np.testing.assert_array_equal(table.column("shortest_length").to_numpy(), ref.length[s])
    status = np.array(table.column("status").to_pylist())
    length = table.column("path_length").to_numpy()
    optimality = table.column("optimality").to_numpy()
    ok = (status == "reached") & ref.feasible[s]
    np.testing.assert_allclose(optimality[ok], length[ok] / ref.length[s][ok], rtol=1e-12)
    assert np.isnan(optimality[~ok]).all()
    assert ok.any() and (~ok).any()

    rows = [r for r in _read_csv(out / "summary.csv") if r["source"] == "all"]
    g = table.column("grid_index").to_numpy()
    for row in rows:
        here = g == int(row["grid_index"])
        feasible = ref.feasible[s[here]]
        wins = (status[here] == "reached") & feasible
        assert int(row["feasible_runs"]) == feasible.sum()
        assert _num(row["success_rate_feasible"]) == pytest.approx(wins.sum() / feasible.sum())
        lo, hi = wilson_interval(int(wins.sum()), int(feasible.sum()))
        assert _num(row["success_feasible_ci_low"]) == pytest.approx(lo) and _num(row["success_feasible_ci_high"]) == pytest.approx(hi)
        median = _num(row["median_optimality_success"])
        if wins.any():
            assert median == pytest.approx(np.median(optimality[here][wins]))
            assert median >= 0.95  # the goal tolerance lets a path end up to one step short of the goal
        else:
            assert math.isnan(median)
        assert int(row["below_reference_runs"]) >= 0


@pytest.mark.slow  # the command line or a sweep
def test_reference_file_is_recorded_and_reads_back(small_run):
    path, out, _ = small_run
    manifest = json.loads((out / "manifest.json").read_text())
    scenarios = load_sweep(path).load_scenarios()
    assert stored.FILE in manifest["files"] and manifest["reference"]["rows"] == len(scenarios)
    back = stored.read(out, manifest["reference"], scenarios)
    fresh = apfjax.shortest_paths(scenarios)
    np.testing.assert_array_equal(back.feasible, fresh.feasible)
    np.testing.assert_array_equal(back.length, fresh.length)
    for a, b in zip(back.paths, fresh.paths):
        np.testing.assert_array_equal(a, b)
    assert "reference_s" in manifest["timings"]
    assert stored.read(out, {**manifest["reference"], "sha256": "0" * 64}, scenarios) is None  # a checksum that fails is not used


class _StopAfter(LocalExecutor):
    """Computes ``n`` chunks, then stops as an interrupted run does."""

    def __init__(self, n):
        super().__init__()
        self.n = n

    def run(self, spec, scenarios, pending):
        for i, item in enumerate(super().run(spec, scenarios, pending)):
            if i == self.n:
                raise KeyboardInterrupt
            yield item


@pytest.mark.slow  # the command line or a sweep
def test_resume_reuses_the_stored_reference_and_recomputes_a_changed_one(tmp_path, monkeypatch, tiny):
    _, finished, full = tiny
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run_sweep(load_sweep(path), out, chunk_runs=8, progress=False, executor=_StopAfter(2))
    assert (out / stored.FILE).is_file()

    import apfjax.tangent_graph as tg

    def refuse(_):
        raise AssertionError("the stored reference should have been reused")

    monkeypatch.setattr(tg, "shortest_paths", refuse)
    messages = []
    run_sweep(load_sweep(path), out, resume=True, chunk_runs=8, progress=False, log=messages.append)
    assert tables_equal(pq.read_table(out / "results.parquet"), full)
    monkeypatch.undo()

    # A reference changed on disk is said and computed again, never used.
    data = bytearray((out / stored.FILE).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (out / stored.FILE).write_bytes(bytes(data))
    messages = []
    run_sweep(load_sweep(path), out, resume=True, chunk_runs=8, progress=False, log=messages.append)
    assert any(stored.FILE in m and "writing the outputs again" in m for m in messages), messages
    assert tables_equal(pq.read_table(out / "results.parquet"), full)
    assert (out / stored.FILE).read_bytes() == (finished / stored.FILE).read_bytes()


def _segment_enters_disc(a, b, centres, radii):
    d = b - a
    t = np.clip(((centres - a) @ d) / max(d @ d, 1e-300), 0.0, 1.0)
    gap = np.linalg.norm(a + t[:, None] * d - centres, axis=1)
    return bool((gap < radii - 1e-9).any())


@pytest.mark.parametrize("point", [dict(), pytest.param(dict(w2=100.0, sigma=2.0, lam=0.1, restore="gradual"), marks=pytest.mark.slow),
                                   pytest.param(dict(variant="traditional"), marks=pytest.mark.slow)])
def test_reached_runs_are_never_shorter_than_the_reference(random_scenarios, point):
    """float64: a reached run plus its last stretch to the goal is a path from start to
    goal, so it is at least the shortest free path, unless one of its steps crossed an
    obstacle between step positions (SPEC: report such runs, never assume them away)."""
    ref = apfjax.shortest_paths(random_scenarios)
    result = apfjax.rollout(random_scenarios, apfjax.Params(**point), max_steps=400, dtype="float64")
    reached = result.status_names == "reached"
    assert reached.sum() >= 20
    cut = 0
    for s in np.flatnonzero(reached):
        m = random_scenarios.obstacle_mask[s]
        centres, radii = random_scenarios.obstacle_xy[s][m], random_scenarios.obstacle_radius[s][m] + random_scenarios.robot_radius[s]
        pos = result.positions[s, : result.steps[s] + 1]
        crossed = any(_segment_enters_disc(pos[k], pos[k + 1], centres, radii) for k in range(len(pos) - 1))
        total = result.path_length[s] + result.final_distance[s]
        if crossed:
            cut += 1
            continue
        assert ref.feasible[s], random_scenarios.names[s]  # a collision-free path exists: the planner drove one
        assert total >= ref.length[s] * (1 - 1e-9), (random_scenarios.names[s], total, ref.length[s])
    assert cut < reached.sum() // 4


def test_require_feasible_redraws_only_infeasible_scenes_deterministically():
    plain = generators.generate("random", CLUTTER)
    ref = apfjax.shortest_paths(plain)
    assert 0 < (~ref.feasible).sum() < len(plain)  # the source makes both kinds
    first_bad = int(np.flatnonzero(~ref.feasible)[0])

    feasible = generators.generate("random", {**CLUTTER, "require_feasible": True})
    again = generators.generate("random", {**CLUTTER, "require_feasible": True})
    assert apfjax.shortest_paths(feasible).feasible.all()
    assert feasible.to_records() == again.to_records()
    assert feasible.to_records()[:first_bad] == plain.to_records()[:first_bad]  # the same stream until the first redraw
    assert feasible.to_records()[first_bad] != plain.to_records()[first_bad]
    assert generators.generate("random", {**CLUTTER, "require_feasible": False}).to_records() == plain.to_records()


def test_require_feasible_that_never_succeeds_is_one_line_naming_the_field(monkeypatch):
    monkeypatch.setattr(generators, "MAX_REDRAWS", 2)
    ring = {**CLUTTER, "obstacles": 60, "radius": [1.2, 1.5], "require_feasible": True}
    with pytest.raises(apfjax.InputError) as err:
        generators.generate("random", ring, source="s.toml: scenarios[0]")
    assert "require_feasible" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.slow  # the command line or a sweep
def test_infeasible_scenes_are_counted_in_a_sweep(tmp_path):
    args = "\n".join(f"{k} = {json.dumps(v)}" for k, v in CLUTTER.items())
    path = tmp_path / "clutter.toml"
    path.write_text(f'name = "clutter"\nmax_steps = 200\n[[scenarios]]\ngenerator = "random"\n{args}\n[grid]\nsigma = [0.5, 1.0]\n')
    out = tmp_path / "out"
    done = cli("sweep", str(path), "--out", str(out), "--trajectories", "none", "--quiet")
    assert done.returncode == 0, done.stderr
    infeasible = int((~apfjax.shortest_paths(generators.generate("random", CLUTTER)).feasible).sum())
    for row in _read_csv(out / "summary.csv"):
        assert row["source"] == "all" and int(row["runs"]) - int(row["feasible_runs"]) == infeasible  # one source: pooled rows only
    bad = path.read_text().replace("[grid]", "require_feasible = 3\n[grid]")
    path.write_text(bad)
    refused = cli("sweep", str(path), "--out", str(tmp_path / "other"), "--quiet")
    assert refused.returncode == 2 and "scenarios[0].require_feasible" in refused.stderr and refused.stderr.count("\n") == 1
    assert not (tmp_path / "other").exists()


@pytest.mark.slow  # the command line or a sweep
def test_scenarios_command_takes_require_feasible(tmp_path):
    out = tmp_path / "s.json"
    flags = ["--count", "24", "--seed", "3", "--obstacles", "30", "--radius", "0.8", "1.4", "--arena", "0", "0", "12", "12",
             "--min-distance", "6"]
    done = cli("scenarios", "random", *flags, "--require-feasible", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert apfjax.shortest_paths(apfjax.load_scenarios(out)).feasible.all()


@pytest.mark.slow  # the command line or a sweep
def test_plan_prints_the_reference(tmp_path):
    scenarios = generators.generate("random", {**CLUTTER, "count": 6})
    path = tmp_path / "s.json"
    apfjax.save_scenarios(scenarios, path)
    ref = apfjax.shortest_paths(scenarios)
    done = cli("plan", str(path), "--trajectories", "none", "--json")
    assert done.returncode == 0, done.stderr
    rows = [json.loads(line) for line in done.stdout.splitlines()]
    assert [r["feasible"] for r in rows] == ref.feasible.tolist()
    for r, length in zip(rows, ref.length):
        assert r["shortest_length"] == (None if math.isinf(length) else pytest.approx(length))
        assert (r["optimality"] is None) == (r["status"] != "reached" or not r["feasible"])
    table = cli("plan", str(path), "--trajectories", "none")
    assert table.returncode == 0 and "shortest_length" in table.stdout.splitlines()[0]
    assert f"{int(ref.feasible.sum())}/6 feasible" in table.stdout


@pytest.mark.slow
def test_bundled_sweeps_and_default_generators_are_feasible():
    """What docs/shortest-path-reference.md says of the bundled sweeps' scenes."""
    from apfjax.sweep.bundled import bundled_sweep

    for name in ("paper", "random", "traps"):
        assert apfjax.shortest_paths(load_sweep(bundled_sweep(name)).load_scenarios()).feasible.all(), name


def test_a_corridor_gap_below_2r_leaves_the_way_round_the_wall():
    """The corridor's wall is finite: with every gap below 2R the scene stays feasible and
    the shortest path goes round an end of the wall (at least 20% longer than the
    straight line here, where the gap would have cost at most a few per cent)."""
    closed = generators.generate("corridor", {"count": 40, "seed": 12, "gap": [0.3, 0.95]})
    ref = apfjax.shortest_paths(closed)
    straight = np.hypot(*(closed.goal - closed.start).T)
    assert ref.feasible.all() and (ref.length > 1.2 * straight).all()
