"""apfjax sweep as a user runs it, and the library underneath."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import apfjax
from apfjax.sweep import chunks as chunking
from apfjax.sweep.bundled import bundled_sweep
from apfjax.sweep.runner import SweepError, run_sweep
from apfjax.sweep.spec import load_sweep
from tests.helpers import SMALL, cli, tables_equal

pytestmark = pytest.mark.slow  # subprocesses, sweeps or many compiles: left out of the quick loop (-m "not slow")


def test_outputs_read_back(small_run):
    path, out, done = small_run
    spec = load_sweep(path)
    table = pq.read_table(out / "results.parquet")
    n_scen = 3 + 13
    # adaptive: sigma x w2 x lam; traditional reads neither sigma nor w2: lam alone
    assert table.num_rows == spec.grid_size * n_scen == (3 * 3 * 2 + 2) * n_scen
    schema = table.schema
    assert schema.field("scenario").type == pa.string()
    assert schema.field("status").type == pa.string()
    for name in ("scenario_index", "grid_index", "steps", "stall_events", "K"):
        assert schema.field(name).type == pa.int32(), name
    for name in (*apfjax.NUMERIC_FIELDS, "path_length", "path_ratio", "min_clearance", "final_distance", "turning"):
        assert schema.field(name).type == pa.float64(), name
    assert set(table.column("status").to_pylist()) <= {"reached", "collided", "timeout"}
    df = table.to_pydict()
    # one row per (grid point, scenario), sorted, parameters as swept
    pairs = list(zip(df["grid_index"], df["scenario_index"]))
    assert pairs == sorted(pairs) and len(set(pairs)) == len(pairs)
    adaptive = np.array(df["variant"]) == "adaptive"
    assert set(np.array(df["sigma"])[adaptive]) == {0.5, 1.0, 2.0} and set(np.array(df["w2"])[adaptive]) == {50.0, 200.0, 800.0}
    assert set(np.array(df["kappa"])[adaptive]) == {0.5} and set(df["variant"]) == {"adaptive", "traditional"}
    for name in ("sigma", "w2", "kappa", "restore", "w2_floor_ratio"):  # not read by the traditional variant: null
        assert set(np.array(df[name], dtype=object)[~adaptive]) == {None}, name
    assert set(np.array(df["eta"], dtype=object)[adaptive]) == {None} and None not in np.array(df["eta"], dtype=object)[~adaptive]
    assert set(df["source"]) == {"paper", "random"} and df["source"][:3] == ["paper"] * 3
    assert df["scenario"][:3] == ["case1", "case2", "case3"]

    with open(out / "summary.csv") as fh:
        every = list(csv.DictReader(fh))
    summary = [r for r in every if r["source"] == "all"]
    assert len(summary) == spec.grid_size and len(every) == 3 * spec.grid_size
    for row in summary:  # the per-source rows add up to the pooled one
        parts = [r for r in every if r["grid_index"] == row["grid_index"] and r["source"] != "all"]
        assert [r["source"] for r in parts] == ["paper", "random"]
        assert sum(int(r["runs"]) for r in parts) == int(row["runs"])
        for rate in ("success_rate", "collision_rate", "timeout_rate"):
            assert sum(float(r[rate]) * int(r["runs"]) for r in parts) == pytest.approx(float(row[rate]) * int(row["runs"]))
        assert sum(int(r["feasible_runs"]) for r in parts) == int(row["feasible_runs"])
    status = np.array(df["status"])
    grid = np.array(df["grid_index"])
    for row in summary:
        g = int(row["grid_index"])
        mine = status[grid == g]
        assert int(row["runs"]) == len(mine) == n_scen
        assert float(row["success_rate"]) == pytest.approx(np.mean(mine == "reached"))
        assert float(row["collision_rate"]) == pytest.approx(np.mean(mine == "collided"))
        assert float(row["timeout_rate"]) == pytest.approx(np.mean(mine == "timeout"))
        assert float(row["success_ci_low"]) <= float(row["success_rate"]) <= float(row["success_ci_high"])
        steps = np.array(df["steps"])[(grid == g) & (status == "reached")]
        if len(steps):
            assert float(row["median_steps_success"]) == pytest.approx(np.median(steps))

    from matplotlib.image import imread

    pngs = sorted((out / "heatmaps").glob("*.png"))
    # 2 metrics x (pooled + 2 sources) x (adaptive: one per lam, sigma x w2 inside; traditional: one over lam)
    assert len(pngs) == 2 * 3 * (2 + 1)
    for png in pngs:
        img = imread(png)
        assert img.ndim == 3 and img.shape[0] >= 300 and img.shape[1] >= 400
    names = {p.name for p in pngs}
    assert "success_rate_source=all_variant=adaptive_lam=0.2.png" in names
    assert "timeout_rate_source=random_variant=traditional.png" in names
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and [r["index"] for r in manifest["chunks"]["done"]] == list(range(manifest["chunks"]["total"]))
    assert manifest["format"] == "apfjax-sweep" and manifest["format_version"] == 1
    assert manifest["versions"]["jax"] and manifest["devices"]
    resolved = load_sweep(out / "sweep.toml")
    assert resolved.grid == spec.grid and resolved.fingerprint() == spec.fingerprint()
    assert "best grid points" in done.stdout and "results.parquet" in done.stdout


def test_finished_folder_is_not_overwritten_without_force(small_run):
    path, out, _ = small_run
    before = (out / "results.parquet").read_bytes()
    again = cli("sweep", str(path), "--out", str(out), "--trajectories", "none", "--quiet")
    assert again.returncode == 2 and "--force" in again.stderr
    assert (out / "results.parquet").read_bytes() == before


def test_killed_sweep_resumes_to_the_same_table(small_run, tmp_path):
    path, full, _ = small_run
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "apfjax", "sweep", str(path), "--out", str(out), "--trajectories", "none",
                             "--chunk-size", "16", "--quiet"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    manifest = out / "manifest.json"
    deadline = time.time() + 240
    while time.time() < deadline:
        try:
            if len(json.loads(manifest.read_text())["chunks"]["done"]) >= 3:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    state = json.loads(manifest.read_text())
    assert not state["complete"] and 3 <= len(state["chunks"]["done"]) < state["chunks"]["total"]
    assert not (out / "results.parquet").exists()
    refused = cli("sweep", str(path), "--out", str(out), "--trajectories", "none", "--quiet", "--chunk-size", "16")
    assert refused.returncode == 2 and "--resume" in refused.stderr
    resumed = cli("sweep", str(path), "--out", str(out), "--trajectories", "none", "--resume", "--chunk-size", "16")
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming" in resumed.stderr
    a = pq.read_table(full / "results.parquet")
    b = pq.read_table(out / "results.parquet")
    assert tables_equal(a, b)
    first, second = json.loads(manifest.read_text())["sessions"]  # the killed session stays in the history
    assert first["finished"] is None and first["chunks_computed"] >= 3 and not first["resumed"]
    assert second["resumed"] and second["finished"] and first["chunks_computed"] + second["chunks_computed"] == state["chunks"]["total"]
    assert "this session computed" in resumed.stdout
    assert (full / "summary.csv").read_text() == (out / "summary.csv").read_text()


def test_resume_refuses_a_changed_sweep(small_sweep, tmp_path):
    out = tmp_path / "o"
    spec = load_sweep(small_sweep)
    run_sweep(spec, out, chunk_runs=40, progress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["complete"] = False
    (out / "manifest.json").write_text(json.dumps(manifest))
    small_sweep.write_text(SMALL.replace("seed = 2", "seed = 3"))
    again = cli("sweep", str(small_sweep), "--out", str(out), "--resume", "--chunk-size", "40", "--trajectories", "none")
    assert again.returncode == 2 and "different sweep" in again.stderr


def test_each_program_compiles_once(small_sweep, tmp_path, monkeypatch):
    spec = load_sweep(small_sweep)
    from apfjax.sweep import programs

    kernels = []
    real = programs.Kernel

    class Counting(real):
        def __init__(self):
            super().__init__()
            kernels.append(self)

    monkeypatch.setattr(programs, "Kernel", Counting)
    run_sweep(spec, tmp_path / "o", chunk_runs=20, progress=False)
    # two variants -> two compiled programs, whatever the numeric values, restore rules and chunk count
    assert len(kernels[0]._compiled) == 2


def test_non_finite_chunk_is_reported_not_written(small_sweep, tmp_path, monkeypatch):
    spec = load_sweep(small_sweep)
    from apfjax.sweep.programs import Kernel

    real_run = Kernel.run

    def poisoned(self, inputs):
        out = real_run(self, inputs)
        if inputs.chunk.index == 2:
            out["path_length"] = out["path_length"].copy()
            out["path_length"][0] = np.nan
        return out

    monkeypatch.setattr(Kernel, "run", poisoned)
    with pytest.raises(SweepError, match="chunk 2 .*non-finite path_length"):
        run_sweep(spec, tmp_path / "o", chunk_runs=40, progress=False)
    assert not (tmp_path / "o" / "chunks" / "chunk-000002.parquet").exists()
    assert not (tmp_path / "o" / "results.parquet").exists()
    assert [r["index"] for r in json.loads((tmp_path / "o" / "manifest.json").read_text())["chunks"]["done"]] == [0, 1]


def test_chunks_cover_every_run_once():
    spec = load_sweep(bundled_sweep("paper"))
    for runs in (1, 2, 5, 7, 100, 10_000):
        layout = chunking.layout_chunks(spec, 3, runs)
        seen = set()
        for c in layout.chunks:
            assert c.shape == layout.chunks[0].shape
            for g in range(*c.grid):
                for s in range(*c.scenarios):
                    assert (g, s) not in seen
                    seen.add((g, s))
            # a chunk stays inside one categorical block
            assert any(b.start <= c.grid[0] and c.grid[1] <= b.start + b.size for b in spec.blocks)
        assert len(seen) == spec.grid_size * 3


PAPER_TABLE = [
    # (variant, restore, kappa, lam, w2, sigma, eta, rho0) -> statuses of case1..3
    (("adaptive", "reset", 0.5, 0.2, 300.0, 0.75, None, None), ["reached"] * 3, [67, 66, 76]),
    (("adaptive", "reset", 1.0, 0.2, 300.0, 0.75, None, None), ["reached", "timeout", "timeout"], None),
    (("traditional", None, None, 0.2, None, None, 10.0, 2.0), ["reached", "timeout", "timeout"], None),  # reads none of the others
    (("traditional", None, None, 0.1, None, None, 100.0, 5.0), ["timeout"] * 3, None),
    (("adaptive", "gradual", 0.5, 0.1, 100.0, 2.0, None, None), ["reached"] * 3, [161, 151, 127]),
    (("adaptive", "gradual", 1.0, 0.1, 100.0, 2.0, None, None), ["timeout"] * 3, None),
    (("adaptive", "reset", 0.5, 0.1, 100.0, 2.0, None, None), ["reached", "timeout", "timeout"], None),
    (("adaptive", "reset", 1.0, 0.1, 100.0, 2.0, None, None), ["timeout"] * 3, None),
]


def test_bundled_paper_sweep_reproduces_the_spec_table(tmp_path):
    spec = load_sweep(bundled_sweep("paper"))
    outcome = run_sweep(spec, tmp_path / "paper", progress=False)
    table = pq.read_table(outcome.results).to_pydict()
    keys = ("variant", "restore", "kappa", "lam", "w2", "sigma", "eta", "rho0")
    found = {}
    for i in range(len(table["scenario"])):
        found.setdefault(tuple(table[k][i] for k in keys), {})[table["scenario"][i]] = (table["status"][i], table["steps"][i])
    for point, statuses, steps in PAPER_TABLE:
        got = found[point]
        assert [got[c][0] for c in ("case1", "case2", "case3")] == statuses, point
        if steps:
            assert [got[c][1] for c in ("case1", "case2", "case3")] == steps, point
    # 3 metrics (the file leaves out success_rate_feasible: every paper scene is feasible): adaptive over
    # sigma x w2 at each (restore, kappa, lam), traditional over its own eta x rho0 at each lam
    assert len(outcome.heatmaps) == 3 * (2 * 2 * 2 + 2)
    assert all(r["feasible_runs"] == r["runs"] for r in outcome.summary)
    assert len(table["scenario"]) == 3 * (2 * 2 * 2 * 36 + 2 * 9)  # 306 grid points, not the full product's 5,184
    assert spec.dtype == "float32"  # the dtype of the counts quoted below
    # The counts that docs/method.md and sweeps/paper.toml quote: case 3 escaped at how many of
    # the 36 sigma x w2 points (adaptive, kappa 0.5).
    escaped = {}
    for i in range(len(table["scenario"])):
        if table["scenario"][i] == "case3" and table["variant"][i] == "adaptive" and table["kappa"][i] == 0.5:
            key = (table["restore"][i], table["lam"][i])
            escaped[key] = escaped.get(key, 0) + (table["status"][i] == "reached")
    assert escaped == {("reset", 0.2): 10, ("reset", 0.1): 0, ("gradual", 0.2): 32, ("gradual", 0.1): 28}
    # The comparison of the restore rules (apfjax compare DIR --axis restore), as docs/comparing.md quotes it.
    from apfjax.compare.statistics import compare
    from apfjax.compare.text import _pooled_lines

    comparison = compare([outcome.out], axis="restore")
    reached = comparison.rows_of("reached")
    assert len(reached) == 144 and (sum(r["only_a"] for r in reached), sum(r["only_b"] for r in reached)) == (1, 107)
    page = (Path(__file__).resolve().parents[1] / "docs" / "comparing.md").read_text()
    assert "**107** (setting, case)" in page and "reset in **1**" in page
    table_lines = _pooled_lines(comparison)[1].splitlines()  # the pooled table as the tool prints it
    assert table_lines[0] in page and next(line for line in table_lines if line.startswith("reached")) in page


def test_scenarios_command_writes_a_shareable_file(tmp_path):
    out = tmp_path / "traps.json"
    done = cli("scenarios", "trap", "--count", "12", "--seed", "4", "--width", "2.5", "3.5", "--out", str(out))
    assert done.returncode == 0, done.stderr
    back = apfjax.load_scenarios(out)
    again = apfjax.generators.generate("trap", {"count": 12, "seed": 4, "width": [2.5, 3.5]})
    assert back.names == again.names and np.array_equal(back.obstacle_xy, again.obstacle_xy)
    bad = cli("scenarios", "random", "--count", "0", "--out", str(tmp_path / "x.json"))
    assert bad.returncode == 2 and "--count" in bad.stderr and not (tmp_path / "x.json").exists()


BAD_SWEEPS = [
    ("colour = 'red'\n", "colour", "unknown key"),
    ("[grid]\nsigma = 'wide'\n", "grid.sigma", "list of values"),
    ("[grid]\nsigma = []\n", "grid.sigma", "empty"),
    ("[grid]\nsigma = {start = 2, stop = 1, num = 3}\n", "grid.sigma", "reversed"),
    ("[grid]\nsigma = {start = 1, stop = 2, num = 0}\n", "grid.sigma.num", "empty"),
    ("[grid]\nsigma = [0.5, nan]\n", "grid.sigma[1]", "finite"),
    ("[grid]\nsigma = [0.5, -1.0]\n", "grid.sigma", "(0, inf)"),
    ("[grid]\nsmell = [1, 2]\n", "grid.smell", "unknown parameter"),
    ("[params]\nkappa = 2.0\n", "params.kappa", "(0, 1]"),
    ("[params]\nrestore = 'never'\n", "params.restore", "reset"),
    ("[params]\ncollision_check = 'swep'\n", "params.collision_check", "positions, swept"),
    ("[grid]\ncollision_check = ['positions', 'swep']\n", "grid.collision_check[1]", "positions, swept"),
    ("[grid]\ncollision_check = {start = 1, stop = 2, num = 2}\n", "grid.collision_check", "categorical axis"),
    ("[params]\nw2 = 'lots'\n", "params.w2", "number"),
    ("[heatmap]\nx = 'eta'\n", "heatmap.x", "not a grid axis"),
]

BASE = 'name = "bad"\nmax_steps = 50\n[[scenarios]]\ngenerator = "paper"\n'


@pytest.mark.parametrize("extra,key,words", BAD_SWEEPS)
def test_bad_sweep_files_exit_2_and_write_nothing(tmp_path, extra, key, words):
    path = tmp_path / "bad.toml"
    text = extra + BASE if not extra.startswith("[") else BASE + extra
    path.write_text(text)
    out = tmp_path / "out"
    done = cli("sweep", str(path), "--out", str(out), "--quiet")
    assert done.returncode == 2, done.stderr
    line = done.stderr.strip()
    assert len(line.splitlines()) == 1 and "bad.toml" in line and key in line and words in line, line
    assert not out.exists()


@pytest.mark.parametrize(
    "text,key",
    [
        ('name = "x"\nmax_steps = 50\n[[scenarios]]\nfile = "missing.json"\n', "scenarios[0].file"),
        ('name = "x"\nmax_steps = "many"\n[[scenarios]]\ngenerator = "paper"\n', "max_steps"),
        ('name = "x"\nmax_steps = 50\n', "scenarios"),
        ('name = "x"\nmax_steps = 50\n[[scenarios]]\ngenerator = "random"\ncount = -3\n', "scenarios[0].count"),
        ('name = "x"\nmax_steps = 50\n[[scenarios]]\ngenerator = "random"\nobstacles = [9, 2]\n', "scenarios[0].obstacles"),
        ('name = "x"\nmax_steps = 50\n[[scenarios]]\ngenerator = "paper"\n[params]\nsigma = 1.0\n[grid]\nsigma = [1.0, 2.0]\n', "grid.sigma"),
        ('name = "x"\nmax_steps = 50\n[[scenarios]\n', None),
    ],
)
def test_more_bad_sweep_files(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    done = cli("sweep", str(path), "--out", str(tmp_path / "out"), "--quiet")
    assert done.returncode == 2
    line = done.stderr.strip()
    assert len(line.splitlines()) == 1 and "bad.toml" in line and (key is None or key in line), line
    assert not (tmp_path / "out").exists()


def test_start_inside_an_obstacle_in_a_scenario_file(tmp_path):
    scen = tmp_path / "inside.json"
    scen.write_text(json.dumps({"scenarios": [{"name": "stuck", "start": [1, 1], "goal": [8, 1], "robot_radius": 0.5, "obstacles": [[1.2, 1, 0.5]]}]}))
    path = tmp_path / "s.toml"
    path.write_text('name = "x"\nmax_steps = 50\n[[scenarios]]\nfile = "inside.json"\n')
    done = cli("sweep", str(path), "--out", str(tmp_path / "out"), "--quiet")
    assert done.returncode == 2
    assert "inside.json" in done.stderr and "stuck" in done.stderr and "obstacles[0]" in done.stderr and "start" in done.stderr
    assert not (tmp_path / "out").exists()


def test_ray_executor_without_ray_says_how_to_install(small_sweep, tmp_path):
    code = ("import sys; sys.modules['ray'] = None\n"
            "from apfjax.cli import main\n"
            f"sys.exit(main(['sweep', {str(small_sweep)!r}, '--out', {str(tmp_path / 'o')!r}, '--executor', 'ray']))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert 'pip install "apfjax[ray]"' in done.stderr and not (tmp_path / "o").exists()


def test_grid_point_matches_the_full_grid():
    spec = load_sweep(bundled_sweep("paper"))
    points = spec.grid_points()
    for i in (0, 1, 35, 36, 287, len(points) - 1):
        assert spec.grid_point(i) == points[i]
    # categorical axes outermost: each (variant, restore) is one contiguous block
    blocks = [(p["variant"], p["restore"]) for p in points]
    assert blocks == sorted(blocks, key=lambda b: (["adaptive", "traditional"].index(b[0]), ["reset", "gradual"].index(b[1])))


def test_max_steps_defaults_to_the_largest_step_budget(tmp_path):
    path = tmp_path / "nomax.toml"
    path.write_text('name = "nomax"\n[[scenarios]]\ngenerator = "paper"\n[grid]\nlam = [0.2, 0.4]\n')
    spec = load_sweep(path)
    assert spec.max_steps is None
    outcome = run_sweep(spec, tmp_path / "o", progress=False)
    assert outcome.manifest.max_steps == 600  # ceil(10 * 12 / 0.2): cases 1 and 2 are 12 apart
    assert load_sweep(tmp_path / "o" / "sweep.toml").max_steps == 600  # the resolved sweep reruns as it ran
    steps = pq.read_table(outcome.results).to_pydict()
    budgets = {0.2: [600, 600, 440], 0.4: [300, 300, 220]}
    for lam, scenario, status, n in zip(steps["lam"], steps["scenario_index"], steps["status"], steps["steps"]):
        if status == "timeout":
            assert n == budgets[lam][scenario]  # the budget ended the run, not the scan


def case3_escapes(results) -> dict:
    """{(restore, lam): the sigma x w2 points (adaptive, kappa 0.5) at which case 3 was reached}."""
    table = pq.read_table(results).to_pylist()
    escaped = {}
    for r in table:
        if r["scenario"] == "case3" and r["variant"] == "adaptive" and r["kappa"] == 0.5:
            key = (r["restore"], r["lam"])
            escaped[key] = escaped.get(key, 0) + (r["status"] == "reached")
    return escaped


def test_paper_sweep_counts_in_float64(tmp_path):
    """docs/method.md quotes the float64 counts too: near-ties decide a few points."""
    outcome = run_sweep(load_sweep(bundled_sweep("paper")), tmp_path / "paper64", dtype="float64", progress=False, report=False)
    assert case3_escapes(outcome.results) == {("reset", 0.2): 9, ("reset", 0.1): 0, ("gradual", 0.2): 32, ("gradual", 0.1): 29}
    method = (Path(__file__).resolve().parents[1] / "docs" / "method.md").read_text()
    assert "float64, `--x64`, near-ties go the other way at a few points: 9 and 0, 32\n  and 29" in method


def test_documented_best_against_best_on_the_bundled_traps(shared_cli):
    """The --best example of docs/comparing.md, as the tool prints it (float32, the sweep's
    dtype), on the bundled traps sweep run from the command line (once a session:
    tests/test_report_browser.py opens its report)."""
    from apfjax.compare.statistics import compare
    from apfjax.compare.text import format_report
    from tests.helpers import TRAPS_RUN

    assert load_sweep(bundled_sweep("traps")).dtype == "float32"
    out, done = shared_cli(*TRAPS_RUN)
    assert done.returncode == 0, done.stderr
    comparison = compare([out], axis="variant", best="reached")
    printed = format_report(comparison).splitlines()
    page = (Path(__file__).resolve().parents[1] / "docs" / "comparing.md").read_text()
    quoted = [line for line in printed if line.startswith(("best by", "  A chose", "  B chose", "n  ", "300 "))]
    assert len(quoted) == 5 and all(line in page for line in quoted), quoted
