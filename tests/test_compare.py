"""Paired comparisons: the statistics (apfjax.stats) and ``apfjax compare`` on small real sweeps."""

import csv
import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from apfjax.stats import (
    binomial_half_cdf,
    bootstrap_mean_interval,
    holm,
    mcnemar_exact,
    median_interval,
    newcombe_paired_interval,
    paired_comparison,
    paired_counts,
    pooled_by_scene,
)

Z = 1.959963984540054

# ----------------------------------------------------------------------------- statistics


def test_mcnemar_by_hand():
    # 12 pairs only A, 2 only B: P(X <= 2), X ~ Bin(14, 1/2), is (1 + 14 + 91) / 2^14.
    assert mcnemar_exact(12, 2) == pytest.approx(2 * 106 / 2**14, rel=1e-15)
    assert mcnemar_exact(2, 12) == mcnemar_exact(12, 2)
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 2**5, rel=1e-15)
    assert mcnemar_exact(3, 4) == 1.0  # 2 * P(X <= 3 | 7) = 2 * 64 / 128
    assert mcnemar_exact(7, 7) == 1.0
    assert mcnemar_exact(0, 0) == 1.0  # no discordant pair
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 3)


def test_mcnemar_agrees_with_scipy():
    from scipy.stats import binomtest

    for b in range(41):
        for c in range(41):
            if b + c:
                assert mcnemar_exact(b, c) == pytest.approx(binomtest(b, b + c, 0.5).pvalue, rel=1e-12), (b, c)
    # above the exact-integer limit (2,000 discordant pairs) the tail is summed in floating point
    for b, c in [(1000, 1001), (1500, 1600), (2400, 2600), (3000, 2900), (10, 5000), (40000, 41000), (120000, 125000)]:
        assert mcnemar_exact(b, c) == pytest.approx(binomtest(b, b + c, 0.5).pvalue, rel=1e-8, abs=1e-300), (b, c)


def test_binomial_tail_edges():
    assert binomial_half_cdf(-1, 10) == 0.0 and binomial_half_cdf(10, 10) == 1.0 and binomial_half_cdf(0, 0) == 1.0
    for n in (7, 2500, 9001):  # the two tails add up to one, in both summations
        for k in (0, n // 3, n // 2 - 1, n // 2):
            assert binomial_half_cdf(k, n) + binomial_half_cdf(n - k - 1, n) == pytest.approx(1.0, rel=1e-10)


def test_newcombe_published_examples():
    # Newcombe (1998), Statistics in Medicine 17: 2635-2650, Table II, method 10 (the
    # examples (a, b, c, d) and limits to 4 decimals as the paper prints them).
    published = {(36, 12, 2, 0): (0.0569, 0.3404), (18, 12, 2, 18): (0.0562, 0.3290), (53, 0, 0, 1): (-0.0729, 0.0729),
                 (0, 30, 0, 0): (0.8395, 1.0)}
    for table, (lo, hi) in published.items():
        got = newcombe_paired_interval(*table)
        assert got == pytest.approx((lo, hi), abs=5e-5), table


def test_newcombe_by_hand():
    # (36, 12, 2, 0): the marginals are 48/50 and 38/50; ad - bc < 0 so phi is uncorrected.
    def wilson(k, n):
        p = k / n
        centre, half = (p + Z * Z / (2 * n)) / (1 + Z * Z / n), Z / (1 + Z * Z / n) * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n))
        return centre - half, centre + half

    (l1, u1), (l2, u2) = wilson(48, 50), wilson(38, 50)
    phi = (0 - 24) / math.sqrt(48 * 2 * 38 * 12)
    theta = 10 / 50
    lo = theta - math.sqrt((0.96 - l1) ** 2 - 2 * phi * (0.96 - l1) * (u2 - 0.76) + (u2 - 0.76) ** 2)
    hi = theta + math.sqrt((u1 - 0.96) ** 2 - 2 * phi * (u1 - 0.96) * (0.76 - l2) + (0.76 - l2) ** 2)
    assert newcombe_paired_interval(36, 12, 2, 0) == pytest.approx((lo, hi), rel=1e-12)


def test_newcombe_properties():
    rng = np.random.default_rng(5)
    for _ in range(500):
        table = [int(v) for v in rng.integers(0, 30, size=4)]
        if not sum(table):
            continue
        a, b, c, d = table
        n = sum(table)
        lo, hi = newcombe_paired_interval(*table)
        theta = (b - c) / n
        assert -1.0 <= lo <= theta <= hi <= 1.0, table
        lo4, hi4 = newcombe_paired_interval(*(4 * v for v in table))  # the same proportions, four times the pairs
        assert hi4 - lo4 < hi - lo, table
    # for many pairs it is the Wald interval theta +- z sqrt(b + c - (b - c)^2 / n) / n
    for table in [(40, 25, 15, 20), (5, 50, 30, 15), (90, 3, 1, 6)]:
        a, b, c, d = (20000 * v for v in table)
        n = a + b + c + d
        theta, half = (b - c) / n, Z * math.sqrt(b + c - (b - c) ** 2 / n) / n
        lo, hi = newcombe_paired_interval(a, b, c, d)
        assert lo == pytest.approx(theta - half, abs=2e-3 * half) and hi == pytest.approx(theta + half, abs=2e-3 * half)
    assert all(math.isnan(v) for v in newcombe_paired_interval(0, 0, 0, 0))


def test_paired_counts_and_row():
    a_ok = [True, True, False, False, True, False]
    b_ok = [True, False, True, False, False, False]
    assert paired_counts(a_ok, b_ok) == (1, 2, 1, 2)
    row = paired_comparison(1, 2, 1, 2)
    assert row["n"] == 6 and row["success_a"] == 0.5 and row["success_b"] == pytest.approx(1 / 3)
    assert row["difference"] == pytest.approx(1 / 6) and (row["only_a"], row["only_b"]) == (2, 1)
    assert row["mcnemar_p"] == 1.0 and row["diff_ci_low"] < row["difference"] < row["diff_ci_high"]


def test_holm_against_a_hand_computation():
    # sorted: 0.005 x 4 = 0.02, 0.01 x 3 = 0.03, 0.03 x 2 = 0.06, 0.04 x 1 = 0.04 -> carried up to 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02], rel=1e-15)
    assert holm([0.5, 0.9]) == [1.0, 1.0] and holm([]) == [] and holm([0.2]) == [0.2]
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = list(rng.uniform(0, 0.2, size=int(rng.integers(1, 30))))
        assert holm(p) == pytest.approx(holm_by_hand(p), rel=1e-12)
        assert all(a >= b for a, b in zip(holm(p), p))  # never below the raw p


def test_median_interval_is_the_binomial_order_statistic_interval():
    from scipy.stats import binom

    rng = np.random.default_rng(8)
    for n in (6, 7, 10, 25, 101):
        x = rng.normal(size=n)
        lo, hi = median_interval(x)
        k = max(j for j in range(1, n + 1) if binom.cdf(j - 1, n, 0.5) <= 0.025)  # P(X < k) <= 2.5%
        xs = np.sort(x)
        assert (lo, hi) == (xs[k - 1], xs[n - k]) and lo <= np.median(x) <= hi
    assert all(math.isnan(v) for v in median_interval([1.0, 2.0, 3.0, 4.0, 5.0]))  # too few for 95%
    # coverage: the true median (0) lies inside in at least 95% of draws
    hits = sum(lo <= 0 <= hi for lo, hi in (median_interval(rng.normal(size=30)) for _ in range(2000)))
    assert hits / 2000 >= 0.94


def test_bootstrap_interval_is_seeded_and_covers_the_mean():
    rng = np.random.default_rng(1)
    x = rng.normal(0.3, 1.0, size=200)
    lo, hi = bootstrap_mean_interval(x)
    assert bootstrap_mean_interval(x) == (lo, hi) and lo < x.mean() < hi  # the same interval every time
    half = 1.96 * x.std(ddof=1) / math.sqrt(x.size)  # about the normal interval
    assert lo == pytest.approx(x.mean() - half, abs=0.25 * half) and hi == pytest.approx(x.mean() + half, abs=0.25 * half)
    assert bootstrap_mean_interval([2.0]) == (2.0, 2.0) and all(math.isnan(v) for v in bootstrap_mean_interval([]))


def test_pooled_by_scene_counts_each_scene_once():
    from scipy.stats import binomtest

    # 4 scenes; scene 0 in 3 settings (A - B = +1, +1, 0), scene 1 in 1 (-1), scene 2 in 2 (0, 0), scene 3 in none
    diff_sum, count = np.array([2.0, -1.0, 0.0, 0.0]), np.array([3, 1, 2, 0])
    a_sum, b_sum = np.array([3.0, 0.0, 1.0, 0.0]), np.array([1.0, 1.0, 1.0, 0.0])
    r = pooled_by_scene(diff_sum, count, a_sum, b_sum)
    assert r["n"] == 3 and (r["only_a"], r["only_b"]) == (1, 1)
    assert r["difference"] == pytest.approx((2 / 3 - 1 + 0) / 3) and r["value_a"] == pytest.approx((1 + 0 + 0.5) / 3)
    assert r["p"] == pytest.approx(binomtest(1, 2, 0.5).pvalue) and r["diff_ci_low"] <= r["difference"] <= r["diff_ci_high"]


def scene_means(results, axis, va, vb, measure):
    """Per scene, the mean over matched settings of A - B of one outcome, recomputed from the results table."""
    import pyarrow.parquet as pq

    from apfjax.params import UNUSED_BY_VARIANT
    from apfjax.sweep.spec import ALL_PARAMS

    runs = {}
    for r in pq.read_table(results).to_pylist():
        params = frozenset((c, r[c]) for c in ALL_PARAMS if c != axis and r[c] is not None and c not in UNUSED_BY_VARIANT[r["variant"]])
        runs.setdefault(r[axis], {}).setdefault(params, {}).setdefault(r["scenario_index"], float(r["status"] == measure))
    sums: dict = {}
    for sa, ra in runs[va].items():
        for sb, rb in runs[vb].items():
            da, db = dict(sa), dict(sb)
            if any(da[c] != db[c] for c in da.keys() & db.keys()):
                continue
            for s in ra.keys() & rb.keys():
                d, n = sums.get(s, (0.0, 0))
                sums[s] = (d + ra[s] - rb[s], n + 1)
    return {s: d / n for s, (d, n) in sums.items()}


def check_pooled(pooled, results, axis, va, vb):
    """The pooled rows: the scene as the unit, n the scenes, p the sign test over the scenes' mean differences."""
    from scipy.stats import binomtest

    for measure, r in pooled.items():
        means = scene_means(results, axis, va, vb, measure)
        pos, neg = sum(d > 0 for d in means.values()), sum(d < 0 for d in means.values())
        assert int(r["n"]) == len(means) and (int(r["only_a"]), int(r["only_b"])) == (pos, neg) and r["test"] == "sign"
        assert float(r["difference"]) == pytest.approx(sum(means.values()) / len(means), rel=1e-9, abs=1e-12)
        assert float(r["p"]) == pytest.approx(binomtest(pos, pos + neg, 0.5).pvalue if pos + neg else 1.0, rel=1e-9)
        assert float(r["diff_ci_low"]) <= float(r["difference"]) <= float(r["diff_ci_high"])


# ----------------------------------------------------------------------------- the command

SCENES = """
max_steps = 150
[[scenarios]]
file = "scenes.json"
"""
# Both variants, both restore rules: 12 adaptive points and 1 traditional, 8 scenes.
SWEEP_A = 'name = "cmp"\n' + SCENES + """
[params]
kappa = 0.5
[grid]
variant = ["adaptive", "traditional"]
restore = ["reset", "gradual"]
sigma = [0.5, 1.0, 2.0]
w2 = [100.0, 800.0]
"""
# The same scenes and adaptive grid with adaptation off (kappa = 1).
SWEEP_B = 'name = "cmp"\n' + SCENES + """
[params]
kappa = 1.0
[grid]
restore = ["reset", "gradual"]
sigma = [0.5, 1.0, 2.0]
w2 = [100.0, 800.0]
"""


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory):
    """A persistent JAX compilation cache shared by this module's command lines (the
    sweeps here compile the same programs: the second one and every rerun reuse them)."""
    return tmp_path_factory.mktemp("jax-cache")


def run_cli(jax_cache, *args):
    """``python -m apfjax ARGS`` in a subprocess, as a user runs it, with the module's compilation cache."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "JAX_COMPILATION_CACHE_DIR": str(jax_cache),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    return subprocess.run([sys.executable, "-m", "apfjax", *args], capture_output=True, text=True, timeout=600, env=env)


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory, jax_cache):
    """SWEEP_A and SWEEP_B over one scenario file (the paper's cases and five random
    scenes) run from the command line: {name: (sweep file, folder)}."""
    from apfjax.generators import generate
    from apfjax.scenarios import Scenarios, save_scenarios

    root = tmp_path_factory.mktemp("compare")
    random = generate("random", {"count": 5, "seed": 4, "obstacles": [2, 5], "arena": [0, 0, 12, 12], "min_distance": 6.0})
    save_scenarios(Scenarios.concatenate([generate("paper", {}), random]), root / "scenes.json")
    out = {}
    for name, text in (("a", SWEEP_A), ("b", SWEEP_B)):
        path = root / f"{name}.toml"
        path.write_text(text)
        done = run_cli(jax_cache, "sweep", str(path), "--out", str(root / name), "--trajectories", "none", "--quiet")
        assert done.returncode == 0, done.stderr
        out[name] = (path, root / name)
    return out


def copy_run(folder, to):
    shutil.copytree(folder, to)
    return to


def tree(folder) -> dict:
    """Every path under ``folder`` with its size and modification time (what a refused command must leave alone)."""
    from pathlib import Path

    return {str(p.relative_to(folder)): (p.is_dir(), p.stat().st_size, p.stat().st_mtime_ns) for p in Path(folder).rglob("*")}


def rewrite(folder, name, change):
    """Rewrite ``folder/name`` (a Parquet table) through ``change(table) -> table`` and
    record its new checksum in the manifest, as if the sweep had written it so."""
    import hashlib

    import pyarrow.parquet as pq

    path = folder / name
    pq.write_table(change(pq.read_table(path)), path)
    manifest = json.loads((folder / "manifest.json").read_text())
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    if name == "reference.parquet":
        manifest["reference"]["sha256"] = sha
    else:
        manifest["outputs"][name] = sha
    (folder / "manifest.json").write_text(json.dumps(manifest))


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def expected(results_a, results_b, axis=None, va=None, vb=None, differing=()):
    """The compare.csv rows, recomputed from the results tables directly: {(parameters
    of the pair): (n, only_a, only_b, success_a, success_b)}. A setting is the run's
    parameters but the axis (those its variant does not read null); settings of A and B
    match when they agree wherever both have a value (``differing`` aside)."""
    import pyarrow.parquet as pq

    from apfjax.params import UNUSED_BY_VARIANT
    from apfjax.sweep.spec import ALL_PARAMS

    def settings(path, value):
        out = {}
        for r in pq.read_table(path).to_pylist():
            if axis is not None and r[axis] != value:
                continue
            params = {c: r[c] for c in ALL_PARAMS if c != axis and r[c] is not None and c not in UNUSED_BY_VARIANT[r["variant"]]}
            out.setdefault(frozenset(params.items()), {}).setdefault(r["scenario_index"], r["status"] == "reached")
        return out

    got = {}
    for sa, runs_a in settings(results_a, va).items():
        for sb, runs_b in settings(results_b, vb).items():
            da, db = dict(sa), dict(sb)
            if any(da[c] != db[c] for c in da.keys() & db.keys() if c not in differing):
                continue
            scenes = runs_a.keys() & runs_b.keys()
            oa = sum(runs_a[s] and not runs_b[s] for s in scenes)
            ob = sum(runs_b[s] and not runs_a[s] for s in scenes)
            merged = {**{c: v for c, v in db.items() if c not in differing}, **{c: v for c, v in da.items() if c not in differing}}
            got[frozenset(merged.items())] = (len(scenes), oa, ob, round(sum(runs_a[s] for s in scenes) / len(scenes), 9),
                                              round(sum(runs_b[s] for s in scenes) / len(scenes), 9))
    return got


def csv_pairs(rows, skip=(), measure="reached"):
    """compare.csv's group rows of one outcome as {(parameters): (n, only_a, only_b, rate_a, rate_b)}."""
    from apfjax.sweep.spec import ALL_PARAMS

    out = {}
    for r in rows:
        if r["group"] == "pooled" or r["measure"] != measure:
            continue
        params = {}
        for c in ALL_PARAMS:
            if c in r and r[c] != "" and c not in skip:
                params[c] = r[c] if c in ("restore", "variant", "collision_check") else (int(r[c]) if c == "K" else float(r[c]))
        out[frozenset(params.items())] = (int(r["n"]), int(r["only_a"]), int(r["only_b"]), round(float(r["value_a"]), 9),
                                          round(float(r["value_b"]), 9))
    return out


def check_stats(rows):
    """Every outcome row: its difference, interval and McNemar p from its own counts; its
    Holm p from the p-values of its measure's rows."""
    from scipy.stats import binomtest

    settings = [r for r in rows if r["group"] != "pooled"]
    assert {r["measure"] for r in settings} == {"reached", "collided", "timeout"}
    for r in settings:
        n, oa, ob = int(r["n"]), int(r["only_a"]), int(r["only_b"])
        d, lo, hi = float(r["difference"]), float(r["diff_ci_low"]), float(r["diff_ci_high"])
        assert d == pytest.approx(float(r["value_a"]) - float(r["value_b"]), abs=1e-9) and d == pytest.approx((oa - ob) / n)
        assert -1 <= lo <= d <= hi <= 1 and r["test"] == "mcnemar"
        assert float(r["p"]) == pytest.approx(binomtest(oa, oa + ob, 0.5).pvalue if oa + ob else 1.0, rel=1e-8)
    for measure in ("reached", "collided", "timeout"):
        mine = [r for r in settings if r["measure"] == measure]
        assert [float(r["p_holm"]) for r in mine] == pytest.approx(holm_by_hand([float(r["p"]) for r in mine]), rel=1e-9)
    # the three outcomes of a setting add up: a run ends in exactly one of them
    for g in {r["group"] for r in settings}:
        mine = {r["measure"]: r for r in settings if r["group"] == g}
        assert sum(float(r["value_a"]) for r in mine.values()) == pytest.approx(1.0)
        assert sum(float(r["difference"]) for r in mine.values()) == pytest.approx(0.0, abs=1e-9)


def holm_by_hand(p):
    """Holm's step-down adjustment, written out: sort, multiply by m - i, carry the maximum."""
    m = len(p)
    order = sorted(range(m), key=lambda i: p[i])
    adjusted, running = [0.0] * m, 0.0
    for i, k in enumerate(order):
        running = max(running, min(1.0, (m - i) * p[k]))
        adjusted[k] = running
    return adjusted


def check_figures(folder, comparison):
    """Every heatmap that heatmaps_of lays out exists and reads back as a PNG of its size."""
    import matplotlib.image as mpimg

    from apfjax.compare.figures import DPI, _cells, figure_inches, figure_title, heatmaps_of

    figures = heatmaps_of(comparison)
    assert figures and sorted(p.name for p in folder.glob("*.png")) == sorted(f.name for f in figures)
    for fig in figures:
        image = mpimg.imread(folder / fig.name)
        _, n = _cells(comparison, fig)
        w, _ = figure_inches(len(fig.xs), len(fig.ys), 1)
        lines = figure_title(comparison, fig, n, int((w - 0.3) * 72 / (0.56 * 8))).count("\n") + 1
        w, h = figure_inches(len(fig.xs), len(fig.ys), lines)
        assert image.ndim == 3 and abs(image.shape[1] - w * DPI) <= 1 and abs(image.shape[0] - h * DPI) <= 1
        assert image[..., :3].std() > 0.05  # drawn, not blank
    return figures


@pytest.mark.slow
@pytest.mark.parametrize("axis,values,a_only", [("restore", ("reset", "gradual"), set()),
                                                ("variant", ("adaptive", "traditional"), {"w2", "sigma", "restore"})])
def test_axis_compare_writes_what_the_results_say(sweeps, jax_cache, axis, values, a_only):
    from apfjax.compare.statistics import compare

    _, folder = sweeps["a"]
    done = run_cli(jax_cache, "compare", str(folder), "--axis", axis)
    assert done.returncode == 0, done.stderr
    assert f"A = {axis}={values[0]}, B = {axis}={values[1]}" in done.stdout and "exact McNemar test" in done.stdout
    out = folder / "compare" / axis
    rows = read_csv(out / "compare.csv")
    pairs = csv_pairs(rows)
    assert pairs == expected(folder / "results.parquet", folder / "results.parquet", axis, *values)
    assert len(pairs) == 6 if axis == "restore" else 12  # adaptive (sigma, w2) x restore, each with the one traditional point
    check_stats(rows)
    pooled = {r["measure"]: r for r in rows if r["group"] == "pooled"}
    assert set(pooled) == {"reached", "collided", "timeout"}
    check_pooled(pooled, folder / "results.parquet", axis, *values)
    comparison = compare([folder], axis=axis)
    assert a_only <= set(comparison.only_a) and (axis != "variant" or set(comparison.only_b) == {"eta", "rho0"})
    figures = check_figures(out, comparison)
    assert all((f.x, f.y) == ("sigma", "w2") for f in figures)  # the sweep's heatmap axes
    manifest = json.loads((folder / "manifest.json").read_text())
    written = {f"compare/{axis}/{p.name}" for p in out.iterdir()}
    assert written <= set(manifest["files"]) and len(written) == 1 + len(figures)


@pytest.mark.slow
def test_two_folders(sweeps, jax_cache, tmp_path):
    (_, folder_a), (_, folder_b) = sweeps["a"], sweeps["b"]
    out = tmp_path / "ab"
    done = run_cli(jax_cache, "compare", str(folder_a), str(folder_b), "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "A = a (kappa=0.5), B = b (kappa=1)" in done.stdout
    rows = read_csv(out / "compare.csv")
    assert {r["kappa_a"] for r in rows if r["group"] != "pooled"} == {"0.5"} and {r["kappa_b"] for r in rows if r["group"] != "pooled"} == {"1"}
    pairs = csv_pairs(rows, skip=("kappa",))
    assert len(pairs) == 12  # A's traditional point has no counterpart in B (adaptive only)
    assert pairs == expected(folder_a / "results.parquet", folder_b / "results.parquet", differing=("kappa",))
    check_stats(rows)
    assert len(list(out.glob("difference_*.png"))) == 6  # one per restore rule and outcome
    assert not (folder_b / "compare").exists()  # nothing written into the compared folders


@pytest.mark.slow
def test_force_after_compare_removes_exactly_its_files(sweeps, jax_cache, tmp_path):
    from apfjax.compare.command import run_compare

    path, original = sweeps["b"]
    folder = copy_run(original, tmp_path / "b")
    before = set(tree(folder))
    assert run_cli(jax_cache, "compare", str(folder), "--axis", "restore").returncode == 0
    assert run_compare([folder], axis="w2", out=folder / "compare" / "w2")[1].owner == folder  # --out inside: listed too
    # an earlier compare's file that this one does not write again is removed (and unlisted)
    manifest = json.loads((folder / "manifest.json").read_text())
    (folder / "compare/restore/difference_old.png").write_bytes(b"old")
    manifest["files"].append("compare/restore/difference_old.png")
    (folder / "manifest.json").write_text(json.dumps(manifest))
    run_compare([folder], axis="restore")
    manifest = json.loads((folder / "manifest.json").read_text())
    assert not (folder / "compare/restore/difference_old.png").exists() and "compare/restore/difference_old.png" not in manifest["files"]
    written = {str(p.relative_to(folder)) for p in (folder / "compare").rglob("*") if p.is_file()}
    assert written == {n for n in manifest["files"] if n.startswith("compare/")} and len(written) > 2
    (folder / "mine.txt").write_text("not apfjax's")  # --force leaves it
    done = run_cli(jax_cache, "sweep", str(path), "--out", str(folder), "--force", "--trajectories", "none", "--quiet")
    assert done.returncode == 0, done.stderr
    assert set(tree(folder)) == before | {"mine.txt"}  # the compare files and their folders are gone: nothing stray


def run_main(capsys, *args):
    from apfjax.cli import main

    rc = main(list(args))
    return rc, capsys.readouterr()


@pytest.mark.slow
def test_bad_input_exits_2_with_one_line_and_writes_nothing(sweeps, jax_cache, tmp_path, capsys):
    (_, folder_a), (_, folder_b) = sweeps["a"], sweeps["b"]
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "data.txt").write_text("x")
    unfinished = copy_run(folder_b, tmp_path / "unfinished")
    manifest = json.loads((unfinished / "manifest.json").read_text())
    (unfinished / "manifest.json").write_text(json.dumps({**manifest, "complete": False}))
    renamed = copy_run(folder_b, tmp_path / "renamed")
    rewrite(renamed, "results.parquet", lambda t: t.set_column(t.schema.get_field_index("scenario"), "scenario",
                                                               _replace(t.column("scenario"), "case2", "elsewhere")))
    moved = copy_run(folder_b, tmp_path / "moved")  # same names, another scene: its digest differs
    rewrite(moved, "results.parquet", lambda t: t.set_column(t.schema.get_field_index("scene_sha256"), "scene_sha256",
                                                             _replace(t.column("scene_sha256"), t.column("scene_sha256")[0].as_py(),
                                                                      "0" * 64)))
    older = copy_run(folder_b, tmp_path / "older")  # written before scene digests: the references tell the scenes apart
    rewrite(older, "results.parquet", lambda t: t.drop_columns(["scene_sha256"]))
    rewrite(older, "reference.parquet", lambda t: t.set_column(t.schema.get_field_index("shortest_length"), "shortest_length",
                                                               _scale_first(t.column("shortest_length"))))
    apart = copy_run(folder_b, tmp_path / "apart")  # no sigma value in common with A
    rewrite(apart, "results.parquet", lambda t: t.set_column(t.schema.get_field_index("sigma"), "sigma", _shift(t.column("sigma"))))
    _shift_sweep_axis(apart, "sigma")  # its sweep.toml says so too: the results' values are the sweep's
    linked = copy_run(folder_b, tmp_path / "linked")  # its compare/ leads elsewhere: apfjax writes only through its own folders
    (tmp_path / "elsewhere").mkdir()
    (linked / "compare").symlink_to(tmp_path / "elsewhere")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    same = copy_run(folder_b, tmp_path / "same")  # a copy: the same settings
    # damaged tables whose checksum was made to match: the values are checked too
    forged = {}
    for name, change in (("status", lambda t: _set(t, "status", 3, "<script>x</script>")), ("steps", lambda t: _set(t, "steps", 0, -5)),
                         ("sigma", lambda t: _set(t, "sigma", 0, None)), ("missing", lambda t: t.slice(1))):
        forged[name] = copy_run(folder_b, tmp_path / f"forged-{name}")
        rewrite(forged[name], "results.parquet", change)
    out = tmp_path / "out"
    cases = [
        ([str(tmp_path / "nope"), "--axis", "restore"], "does not exist"),
        ([str(plain), "--axis", "restore"], "not an apfjax sweep folder"),
        ([str(unfinished), "--axis", "restore"], "unfinished"),
        ([str(folder_b), "--axis", "velocity"], "--axis: 'velocity' is not a parameter"),
        ([str(folder_b), "--axis", "eta"], "sweep.toml: --axis: eta is not swept"),
        ([str(folder_b), "--axis", "sigma"], "--values: sigma has 3 values"),
        ([str(folder_b), "--axis", "sigma", "--values", "0.5", "7"], "--values: '7' is not a value of sigma"),
        ([str(folder_b), "--axis", "sigma", "--values", "0.5", "0.50"], "--values: A and B must differ"),
        ([str(folder_b), "--values", "0.5", "1"], "--axis"),
        ([str(folder_b)], "--axis"),
        ([str(folder_a), str(folder_b)], "--out: is needed"),
        ([str(folder_a), str(folder_b), "--axis", "restore", "--out", str(out)], "--axis"),
        ([str(folder_a), str(folder_a), "--out", str(out)], "DIR_B"),
        ([str(folder_a), str(renamed), "--out", str(out)], "different scenarios: #1 is 'case2'"),
        ([str(folder_a), str(moved), "--out", str(out)], "is not the same scene"),
        ([str(folder_a), str(older), "--out", str(out)], "is not the same scene"),
        ([str(folder_a), str(apart), "--out", str(out)], "nothing to compare: no value of sigma is in both sweeps"),
        ([str(folder_b), "--axis", "restore", "--out", str(a_file)], "--out: exists and is not a folder"),
        ([str(linked), "--axis", "restore"], "is a symbolic link or not a folder"),
        ([str(folder_b), "--axis", "restore", "--outcome", "success"], "--outcome: 'success' is not an outcome"),
        ([str(folder_b), "--axis", "restore", "--metric", "speed"], "--metric: 'speed' is not a per-run metric"),
        ([str(folder_b), "--axis", "restore", "--metric", "steps", "--outcome", "reached"], "--metric: give --outcome or --metric"),
        ([str(folder_b), "--axis", "restore", "--best", "fastest"], "--best: 'fastest' is neither an outcome"),
        ([str(folder_b), "--axis", "restore", "--best", "steps", "--split-seed", "x"], "--split-seed: must be an integer"),
        ([str(folder_b), "--axis", "restore", "--best", "steps", "--split-seed", "-1"], "--split-seed: must be an integer >= 0"),
        ([str(folder_b), "--axis", "restore", "--out", ""], "--out: is empty"),
        ([str(folder_a), "--axis", "restore", "--out", str(folder_b / "compare" / "x")], "which this comparison does not compare"),
        ([str(folder_b), str(same), "--out", str(out)], "DIR_B: runs the same settings as"),
        ([str(forged["status"]), "--axis", "restore"], "status: a status is '<script>x</script>', not one of"),
        ([str(forged["steps"]), "--axis", "restore"], "steps: a count is -5, below 0"),
        ([str(forged["sigma"]), "--axis", "restore"], "sigma: grid point 0 has sigma = None, but sweep.toml gives"),
        ([str(forged["missing"]), "--axis", "restore"], "scenario_index: holds"),
    ]
    folders = [folder_a, folder_b, plain, unfinished, renamed, moved, older, apart, linked, tmp_path / "elsewhere", same, *forged.values()]
    before = {str(f): tree(f) for f in folders}
    for args, words in cases:
        rc, captured = run_main(capsys, "compare", *args)
        assert rc == 2, (args, captured.err)
        assert captured.err.startswith("apfjax: error: ") and words in captured.err, (args, captured.err)
        assert len(captured.err.strip().splitlines()) == 1 and not captured.out
        assert {str(f): tree(f) for f in folders} == before and not out.exists(), args
    from apfjax.run_folder import RunFolder

    with RunFolder(folder_b):  # another apfjax process holds the folder (its lock file now holds our PID)
        held = tree(folder_b)
        rc, captured = run_main(capsys, "compare", str(folder_b), "--axis", "restore")
        assert rc == 2 and "is in use by another apfjax process" in captured.err and len(captured.err.strip().splitlines()) == 1
        assert tree(folder_b) == held
    # one of them as a user meets it: a subprocess, one line on standard error
    done = run_cli(jax_cache, "compare", str(tmp_path / "nope"), "--axis", "restore")
    assert done.returncode == 2 and done.stderr.strip() == f"apfjax: error: {tmp_path / 'nope'}: DIR: does not exist"


def _set(table, name, row, value):
    """``table`` with column ``name`` set to ``value`` at ``row`` (its type kept)."""
    import pyarrow as pa

    values = table.column(name).to_pylist()
    values[row] = value
    i = table.schema.get_field_index(name)
    return table.set_column(i, table.schema.field(i), pa.array(values, table.schema.field(i).type))


def _replace(column, old, new):
    import pyarrow as pa

    return pa.array([new if v == old else v for v in column.to_pylist()], pa.string())


def _scale_first(column):
    import pyarrow as pa

    values = column.to_pylist()
    values[0] *= 1.5
    return pa.array(values, pa.float64())


def _shift_sweep_axis(folder, axis):
    """``folder``'s sweep.toml with every value of grid axis ``axis`` shifted as :func:`_shift`
    shifts a column, its new checksum recorded in the manifest."""
    import hashlib
    import re

    path = folder / "sweep.toml"
    text = path.read_text()
    m = re.search(rf"^{axis} = \[\n((?:    .*,\n)*)\]", text, flags=re.M)
    shifted = "".join(f"    {float(v.strip().rstrip(',')) + 10.0},\n" for v in m.group(1).splitlines())
    path.write_text(text[:m.start(1)] + shifted + text[m.end(1):])
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["outputs"]["sweep.toml"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))


def _shift(column):
    import pyarrow as pa

    return pa.array([None if v is None else v + 10.0 for v in column.to_pylist()], pa.float64())


@pytest.mark.slow
def test_an_out_folder_holding_files_compare_did_not_write_is_refused(sweeps, jax_cache, tmp_path):
    (_, folder_a), (_, folder_b) = sweeps["a"], sweeps["b"]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "compare.csv").write_text("MY DATA")
    done = run_cli(jax_cache, "compare", str(folder_a), "--axis", "restore", "--out", str(mine))
    assert done.returncode == 2 and "did not write" in done.stderr and done.stderr.count("\n") == 1, done.stderr
    assert (mine / "compare.csv").read_text() == "MY DATA" and sorted(p.name for p in mine.iterdir()) == ["compare.csv"]
    ours = tmp_path / "ours"
    for _ in range(2):  # its own earlier output (listed in compare.json) is replaced
        again = run_cli(jax_cache, "compare", str(folder_a), "--axis", "restore", "--out", str(ours))
        assert again.returncode == 0, again.stderr
    assert "compare.json" in {p.name for p in ours.iterdir()}
    # the same folder through a symbolic link is the same folder
    link = tmp_path / "link"
    link.symlink_to(folder_b)
    same = run_cli(jax_cache, "compare", str(folder_b), str(link), "--out", str(tmp_path / "x"))
    assert same.returncode == 2 and "DIR_A itself" in same.stderr and not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- every outcome, metrics, best against best

# Feasible U-shaped traps: the traditional field times out in them, the adaptive one collides.
TRAPS = """
name = "utraps"
max_steps = 300
[[scenarios]]
generator = "trap"
count = 24
seed = 21
require_feasible = true
[grid]
variant = ["adaptive", "traditional"]
restore = ["reset", "gradual"]
sigma = [0.5, 2.0]
w2 = [100.0, 1000.0]
eta = [10.0, 100.0]
[heatmap]
x = "sigma"
y = "w2"
"""


@pytest.fixture(scope="module")
def traps(tmp_path_factory, jax_cache):
    root = tmp_path_factory.mktemp("traps")
    (root / "traps.toml").write_text(TRAPS)
    done = run_cli(jax_cache, "sweep", str(root / "traps.toml"), "--out", str(root / "run"), "--trajectories", "none", "--quiet")
    assert done.returncode == 0, done.stderr
    return root / "run"


@pytest.mark.slow
def test_traps_show_the_shift_from_timeouts_to_collisions(traps, jax_cache):
    import pyarrow.parquet as pq

    done = run_cli(jax_cache, "compare", str(traps), "--axis", "variant")
    assert done.returncode == 0, done.stderr
    for words in ("collided A/B", "timeout A/B", "p_holm", "pooled with the scene as the unit"):
        assert words in done.stdout
    rows = read_csv(traps / "compare" / "variant" / "compare.csv")
    check_stats(rows)
    settings = [r for r in rows if r["group"] != "pooled"]
    # adaptation turns the traditional field's timeouts into collisions: nonzero discordant counts both ways
    assert sum(int(r["only_a"]) for r in settings if r["measure"] == "collided") > 0
    assert sum(int(r["only_b"]) for r in settings if r["measure"] == "timeout") > 0
    assert any(float(r["p"]) < 1e-3 for r in settings if r["measure"] == "collided")
    table = pq.read_table(traps / "results.parquet").to_pylist()
    trad = [r for r in table if r["variant"] == "traditional"]
    assert trad and all(r["status"] == "timeout" for r in trad)  # the finding this test stands on
    pooled = {r["measure"]: r for r in rows if r["group"] == "pooled"}
    assert all(int(r["n"]) == 24 for r in pooled.values())  # each scene once, however many settings it meets
    check_pooled(pooled, traps / "results.parquet", "variant", "adaptive", "traditional")
    assert float(pooled["collided"]["difference"]) > 0 and float(pooled["timeout"]["difference"]) < 0
    figures = sorted(p.name for p in (traps / "compare" / "variant").glob("*.png"))
    assert {f.split("_")[1] for f in figures} == {"reached", "collided", "timeout"}


@pytest.mark.slow
def test_metric_steps_is_wilcoxon_on_the_pairs(sweeps, jax_cache):
    import pyarrow.parquet as pq
    from scipy.stats import wilcoxon

    _, folder = sweeps["a"]
    done = run_cli(jax_cache, "compare", str(folder), "--axis", "restore", "--metric", "steps")
    assert done.returncode == 0, done.stderr
    assert "Wilcoxon p" in done.stdout and "median A-B [95% CI]" in done.stdout
    rows = read_csv(folder / "compare" / "restore_steps" / "compare.csv")
    assert {r["measure"] for r in rows} == {"steps"}
    runs = {}
    for r in pq.read_table(folder / "results.parquet").to_pylist():
        if r["variant"] == "adaptive":
            runs[(r["restore"], r["sigma"], r["w2"], r["scenario_index"])] = r["steps"]
    settings = [r for r in rows if r["group"] != "pooled"]
    assert len(settings) == 6
    for r in settings:
        sigma, w2 = float(r["sigma"]), float(r["w2"])
        a = np.array([runs[("reset", sigma, w2, s)] for s in range(8)], float)
        b = np.array([runs[("gradual", sigma, w2, s)] for s in range(8)], float)
        p = 1.0 if np.all(a == b) else wilcoxon(a, b).pvalue
        assert float(r["p"]) == pytest.approx(p, rel=1e-12) and r["test"] == "wilcoxon"
        assert float(r["value_a"]) == np.median(a) and float(r["difference"]) == np.median(a - b)
        assert (int(r["only_a"]), int(r["only_b"])) == (int((a > b).sum()), int((a < b).sum()))
        lo, hi = median_interval(a - b)
        assert (float(r["diff_ci_low"]), float(r["diff_ci_high"])) == (lo, hi)
    assert [float(r["p_holm"]) for r in settings] == pytest.approx(holm_by_hand([float(r["p"]) for r in settings]))
    (pooled,) = [r for r in rows if r["group"] == "pooled"]
    assert int(pooled["n"]) == 8


@pytest.mark.slow
def test_best_chooses_on_one_half_and_compares_on_the_other(traps, jax_cache):
    import pyarrow.parquet as pq

    from apfjax.compare.matching import split_scenes
    from apfjax.compare.reading import load_run
    from apfjax.compare.statistics import compare

    comp = compare([traps], axis="variant", best="collided", split_seed=5)
    info = comp.best
    table = pq.read_table(traps / "results.parquet").to_pylist()
    run = load_run(traps)
    choose = split_scenes(run.sources, run.present.any(axis=0), 5)
    assert info["chosen_on"] == int(choose.sum()) == 12 and info["compared_on"] == 12  # half each, no scene in both
    # each side's choice is its lowest collision rate on the choosing half (the first setting by grid index on ties)
    for variant, side in (("adaptive", "a"), ("traditional", "b")):
        rates = {}
        for r in table:
            if r["variant"] == variant and choose[r["scenario_index"]]:
                key = (r["grid_index"], tuple((c, r[c]) for c in ("sigma", "w2", "restore", "eta") if r[c] is not None))
                rates.setdefault(key, []).append(r["status"] == "collided")
        best_key = min(rates, key=lambda k: (sum(rates[k]) / len(rates[k]), k[0]))
        assert {c: v for c, v in best_key[1]} == {c: v for c, v in info[side].items() if c in ("sigma", "w2", "restore", "eta")}
        assert info["score_" + side] == pytest.approx(sum(rates[best_key]) / len(rates[best_key]))
    (setting,) = comp.settings
    used = np.flatnonzero(setting["_rows_a"] >= 0)
    assert not choose[used].any() and len(used) == 12  # compared only on the other half
    assert {r["measure"] for r in comp.rows} == {"reached", "collided", "timeout"} and all(r["n"] == 12 for r in comp.rows)
    # another seed, another split; the command line names the choice and the split
    assert not np.array_equal(split_scenes(run.sources, run.present.any(axis=0), 6), choose)
    done = run_cli(jax_cache, "compare", str(traps), "--axis", "variant", "--best", "collided", "--split-seed", "5")
    assert done.returncode == 0, done.stderr
    assert "chosen on 12 scenes, compared on 12 others (split seed 5, by source)" in done.stdout and "A chose " in done.stdout
    rows = read_csv(traps / "compare" / "variant_best_collided" / "compare.csv")
    assert {r["measure"] for r in rows} == {"reached", "collided", "timeout"} and all(r["n"] == "12" for r in rows)


def test_split_is_stratified_by_source():
    from apfjax.compare.matching import split_scenes

    sources = ["t"] * 10 + ["c"] * 7 + ["g"] * 1
    present = np.ones(18, bool)
    present[3] = False
    choose = split_scenes(sources, present, 0)
    assert choose[:10].sum() == 4 and choose[10:17].sum() == 3 and choose[17:].sum() == 0 and not choose[3]
    assert np.array_equal(choose, split_scenes(sources, present, 0))


@pytest.mark.slow
def test_a_failed_write_leaves_nothing_and_the_report_line_only_where_it_shows(sweeps, tmp_path, monkeypatch):
    from apfjax.compare import writing
    from apfjax.compare.statistics import compare
    from apfjax.compare.text import format_report
    from apfjax.errors import OutputError

    _, original = sweeps["b"]
    folder = copy_run(original, tmp_path / "b")
    manifest_before = (folder / "manifest.json").read_bytes()
    comp = compare([folder], axis="restore")

    def full_disk(comp, out, figures):
        (out / "compare.csv").write_text("partial")  # a file begun, then the disk is full
        raise OutputError(out / "difference.png", OSError(28, "No space left on device"))

    monkeypatch.setattr(writing, "_write_files", full_disk)
    for out in (folder / "compare" / "restore", tmp_path / "outside" / "deep"):
        with pytest.raises(OutputError):
            writing.write(comp, out)
        assert not out.exists()  # the folder it made is gone, and its parents it made
    assert not (folder / "compare").exists() and not (tmp_path / "outside").exists()
    assert (folder / "manifest.json").read_bytes() == manifest_before  # listed, then unlisted again
    monkeypatch.undo()
    written = writing.write(comp, folder / "elsewhere")  # inside the folder, where its report does not look
    assert "apfjax report" not in format_report(comp, written)
    written = writing.write(comp)
    assert f"apfjax report {folder} adds this comparison" in format_report(comp, written)


@pytest.mark.slow
def test_an_axis_with_one_value_is_refused(tmp_path, jax_cache, sweeps):
    path, _ = sweeps["b"]
    one = tmp_path / "one.toml"
    one.write_text(path.read_text().replace('restore = ["reset", "gradual"]', 'restore = ["reset"]'))
    (tmp_path / "scenes.json").write_bytes((path.parent / "scenes.json").read_bytes())
    assert run_cli(jax_cache, "sweep", str(one), "--out", str(tmp_path / "run"), "--trajectories", "none", "--quiet").returncode == 0
    done = run_cli(jax_cache, "compare", str(tmp_path / "run"), "--axis", "restore")
    assert done.returncode == 2 and "restore has one value in this sweep (reset): there is nothing to compare" in done.stderr
    assert done.stderr.count("\n") == 1 and not (tmp_path / "run" / "compare").exists()


def test_a_compare_csv_that_is_not_utf8_is_one_line(tmp_path):
    from apfjax.errors import InputError
    from apfjax.report.content import read_compare_csv

    path = tmp_path / "compare.csv"
    path.write_bytes(b"group,a,b\n0,\xff\xfe,x\n")
    with pytest.raises(InputError, match="cannot be read as a CSV file in UTF-8"):
        read_compare_csv(path)


@pytest.mark.slow
def test_a_reader_that_stops_early_is_no_error(sweeps, jax_cache):
    """``apfjax compare ... | head``: the reader goes away (here before anything is written), the command ends quietly."""
    _, folder = sweeps["a"]
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(jax_cache)}
    script = f'"{sys.executable}" -m apfjax compare "{folder}" --axis variant | true; exit "${{PIPESTATUS[0]}}"'
    done = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0 and done.stderr == "", done.stderr
