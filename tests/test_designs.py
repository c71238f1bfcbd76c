"""Sampling designs ([design] in a sweep file) and the sensitivity indices of a design sweep."""

import csv
import json
import math
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from apfjax.sensitivity.analysis import analyse, sobol_indices
from apfjax.sweep.designs import Design, Range
from apfjax.sweep.runner import run_sweep
from apfjax.sweep.spec import load_sweep
from tests.helpers import DESIGN, cli, tables_equal

ISHIGAMI_S1 = (0.3139, 0.4424, 0.0)  # a = 7, b = 0.1 (Ishigami and Homma 1990; SALib's documented example)
ISHIGAMI_ST = (0.5576, 0.4424, 0.2437)


def ishigami(X):
    return np.sin(X[:, 0]) + 7 * np.sin(X[:, 1]) ** 2 + 0.1 * X[:, 2] ** 4 * np.sin(X[:, 0])


def test_ishigami_indices_through_the_design_and_the_analysis():
    """The planner replaced by the Ishigami function: the design's points and apfjax's
    analysis recover its known indices within their intervals."""
    ranges = tuple(Range(f"x{i}", -math.pi, math.pi) for i in (1, 2, 3))
    design = Design("sobol", 2048, 1, ranges)
    X = design.points(ranges)
    assert X.shape == (2048 * 5, 3)
    found = sobol_indices(["x1", "x2", "x3"], ishigami(X))
    for f, s1, st in zip(found, ISHIGAMI_S1, ISHIGAMI_ST):
        assert abs(f.values["S1"] - s1) <= f.conf["S1"], f
        assert abs(f.values["ST"] - st) <= f.conf["ST"], f
    # Many identical "scenes" (the function plus tiny noise): the scene intervals are narrow
    # and hold the indices.
    V = ishigami(X)[:, None] + np.random.default_rng(0).normal(0, 1e-3, (len(X), 4))
    found = analyse("sobol", ["x1", "x2", "x3"], None, V, scene_resamples=20)
    for f, st in zip(found, ISHIGAMI_ST):
        lo, hi = f.scenes["ST"]
        assert lo <= f.values["ST"] <= hi and hi - lo < 0.02 and abs(f.values["ST"] - st) < 0.05


def test_morris_ranks_the_ishigami_inputs():
    ranges = tuple(Range(f"x{i}", -math.pi, math.pi) for i in (1, 2, 3))
    design = Design("morris", 200, 2, ranges)
    assert design.points(ranges).shape == (200 * 4, 3)
    found = analyse("morris", ["x1", "x2", "x3"], design.unit_points(3), ishigami(design.points(ranges))[:, None])
    mu = {f.parameter: f.values["mu_star"] for f in found}
    assert mu["x3"] < mu["x1"] and mu["x3"] < mu["x2"] and all(v > 0 for v in mu.values())





def _spec(tmp_path, kind="sobol", n=4):
    path = tmp_path / f"{kind}.toml"
    path.write_text(DESIGN.format(kind=kind, n=n))
    return load_sweep(path)


@pytest.mark.parametrize("kind,n,count", [("sobol", 4, lambda d: 4 * (d + 2)), ("morris", 3, lambda d: 3 * (d + 1)),
                                          ("lhs", 9, lambda d: 9), ("halton", 9, lambda d: 9)])
def test_design_points_lie_in_their_ranges_and_count_as_the_method_says(tmp_path, kind, n, count):
    spec = _spec(tmp_path, kind, n)
    blocks = spec.blocks
    # adaptive (reset, gradual) samples sigma and lam; traditional reads eta and lam, not restore
    assert [(b.variant, b.names) for b in blocks] == [("adaptive", ("sigma", "lam"))] * 2 + [("traditional", ("lam", "eta"))]
    ranges = {"sigma": (0.3, 3.0), "lam": (0.1, 0.3), "eta": (1.0, 100.0)}
    for b in blocks:
        assert b.size == count(len(b.names))
        X = np.array(b.points)
        for j, name in enumerate(b.names):
            lo, hi = ranges[name]
            assert ((X[:, j] >= lo) & (X[:, j] <= hi)).all()
        for i in (0, b.size - 1):  # every grid point is a design point, with the fixed values besides
            point = spec.grid_point(b.start + i)
            assert [point[n] for n in b.names] == list(b.points[i]) and point["variant"] == b.variant
    assert blocks[0].points == blocks[1].points  # the same points for each restore rule
    if kind in ("lhs", "halton"):  # space-filling: a log range is uniform in its logarithm
        sig = np.log(np.array(blocks[0].points)[:, 0])
        assert np.histogram(sig, bins=3, range=(np.log(0.3), np.log(3.0)))[0].min() >= 2
    if kind == "lhs":  # one point in each of the n strata of every axis
        for j, (name, (lo, hi)) in enumerate([("sigma", (0.3, 3.0)), ("lam", (0.1, 0.3))]):
            u = np.array(blocks[0].points)[:, j]
            u = np.log(u / lo) / np.log(hi / lo) if name == "sigma" else (u - lo) / (hi - lo)
            assert sorted(np.floor(u * n).astype(int)) == list(range(n))
    again = _spec(tmp_path, kind, n)
    assert again.blocks == blocks and again.sample_sha256() == spec.sample_sha256()


@pytest.mark.slow  # a design sweep first (the design_run fixture)
def test_sensitivity_equals_salib_on_the_results_table(design_run):
    from SALib.analyze import sobol

    path, out = design_run
    done = cli("sensitivity", str(out))
    assert done.returncode == 0, done.stderr
    assert "variant=adaptive, restore=reset: 16 points x 6 scenes" in done.stdout
    with open(out / "sensitivity.csv") as fh:
        rows = list(csv.DictReader(fh))
    spec = load_sweep(out / "sweep.toml", files_must_exist=False)
    table = pq.read_table(out / "results.parquet")
    g = np.asarray(table.column("grid_index"))
    reached = np.asarray(table.column("status").to_pylist()) == "reached"
    for block in spec.blocks:
        Y = np.array([reached[g == i].mean() for i in range(block.start, block.start + block.size)])
        labels = {"variant": block.variant, "restore": block.categories.get("restore", "")}
        mine = [r for r in rows if r["variant"] == labels["variant"] and r["restore"] == labels["restore"]]
        assert len(mine) == 2 * len(block.names)
        if np.ptp(Y) == 0:
            assert all(float(r["value"]) == 0 for r in mine)
            continue
        want = sobol.analyze({"num_vars": len(block.names), "names": list(block.names), "bounds": [[0, 1]] * len(block.names)},
                             Y, calc_second_order=False, num_resamples=100, conf_level=0.95, seed=spec.design.seed)
        for j, name in enumerate(block.names):
            got = {r["index"]: r for r in mine if r["parameter"] == name}
            assert float(got["S1"]["value"]) == pytest.approx(want["S1"][j], abs=1e-12)
            assert float(got["ST"]["value"]) == pytest.approx(want["ST"][j], abs=1e-12)
            assert float(got["ST"]["conf"]) == pytest.approx(want["ST_conf"][j], abs=1e-12)
    manifest = json.loads((out / "manifest.json").read_text())
    assert {"sensitivity.csv", "sensitivity.png"} <= set(manifest["files"]) and set(manifest["analysis_outputs"]) == {
        "sensitivity.csv", "sensitivity.png"}
    assert (out / "sensitivity.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # pooled over restore: one analysis per variant
    pooled = cli("sensitivity", str(out), "--by", "", "--metric", "steps")
    assert pooled.returncode == 0, pooled.stderr
    assert "variant=adaptive: 16 points x 6 scenes" in pooled.stdout and "restore=" not in pooled.stdout


@pytest.mark.slow  # a design sweep first (the design_run fixture)
def test_resume_of_a_design_sweep_is_bit_identical(design_run, tmp_path):
    from apfjax import run_folder

    path, ref = design_run
    out = tmp_path / "again"
    shutil.copytree(ref, out)
    m = json.loads((out / "manifest.json").read_text())
    m["complete"] = False
    dropped = [c["index"] for c in m["chunks"]["done"][1::2]]
    m["chunks"]["done"] = m["chunks"]["done"][::2]
    (out / "manifest.json").write_text(json.dumps(m))
    (out / "results.parquet").unlink()
    for i in dropped:
        (out / run_folder.chunk_file(i)).unlink()
    run_sweep(load_sweep(path), out, resume=True, progress=False, report=False)
    assert tables_equal(pq.read_table(out / "results.parquet"), pq.read_table(ref / "results.parquet"))


BAD_DESIGNS = [
    ('kind = "sobol"\nn = 6\nsigma = {low = 0.3, high = 3.0}', "design.n", "power of two"),
    ('kind = "sobol"\nn = 8\nsigma = {low = 0.0, high = 3.0, scale = "log"}', "design.sigma.low", "log range"),
    ('kind = "sobol"\nn = 8\nsigma = {low = -1.0, high = 3.0, scale = "log"}', "design.sigma.low", "log range"),
    ('kind = "sobol"\nn = 8\nsigma = {low = 3.0, high = 0.3}', "design.sigma", "reversed"),
    ('kind = "sobol"\nn = 8\neta = {low = 1.0, high = 3.0}', "design.eta", "no variant of this sweep reads eta"),
    ('kind = "latin"\nn = 8\nsigma = {low = 0.3, high = 3.0}', "design.kind", "one of grid, sobol"),
    ('kind = "lhs"\nn = 8\nsmell = {low = 0.3, high = 3.0}', "design.smell", "unknown key"),
    ('kind = "lhs"\nn = 8\nsigma = {low = 0.3, high = 3.0}\nlevels = 4', "design.levels", "only a Morris"),
    ('kind = "morris"\nn = 8\nlevels = 3\nsigma = {low = 0.3, high = 3.0}', "design.levels", "even"),
    ('kind = "lhs"\nsigma = {low = 0.3, high = 3.0}', "design.n", "missing"),
    ('kind = "lhs"\nn = 8', "design", "samples no parameter"),
    ('kind = "lhs"\nn = 8\nkappa = {low = 0.5, high = 1.5}', "design.kappa", "kappa"),
    ('kind = "lhs"\nn = 8\nsigma = {low = 0.3, high = 3.0}\n[params]\nsigma = 1.0', "design.sigma", "both fixed"),
    ('kind = "lhs"\nn = 8\nsigma = {low = 0.3, high = 3.0}\n[grid]\nw2 = [100.0, 300.0]', "grid.w2", "samples its numeric"),
    ('kind = "lhs"\nn = 8\nsigma = {low = 0.3, high = 3.0}\nsigma = {low = 0.3, high = 2.0}', None, "not valid TOML"),
    ('kind = "sobol"\nn = 1\nsigma = {low = 0.3, high = 3.0}', "design.n", "n >= 2"),
    # the range's end, not a sampled point, whatever the seed (both seeds sample below 1e15)
    ('kind = "lhs"\nn = 4\nseed = 1\nw2 = {low = 1.0, high = 1e16, scale = "log"}', "design.w2", "1e+16 is beyond what float32"),
]


@pytest.mark.parametrize("body,key,words", BAD_DESIGNS)
def test_bad_designs_are_one_line_exit_2_and_write_nothing(tmp_path, body, key, words):
    path = tmp_path / "bad.toml"
    path.write_text(f'name = "bad"\nmax_steps = 50\n[[scenarios]]\ngenerator = "paper"\n[design]\n{body}\n')
    out = tmp_path / "out"
    done = cli("sweep", str(path), "--out", str(out))
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and words in lines[0], lines
    if key is not None:
        assert f": {key}:" in lines[0], lines
    assert not out.exists()


@pytest.mark.slow  # the command line, and a sweep from it
def test_sensitivity_refuses_what_it_cannot_analyse(design_run, small_run, tmp_path):
    _, out = design_run
    _, grid_out, _ = small_run
    for args, field in ((["--metric", "smell"], "--metric"), (["--by", "K"], "--by"), (["--source", "nowhere"], "--source")):
        done = cli("sensitivity", str(out), *args)
        assert done.returncode == 2 and field in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
    done = cli("sensitivity", str(out), "--by", "variant")  # the variant is always apart: the same as --by ""
    assert done.returncode == 0 and done.stdout == cli("sensitivity", str(out), "--by", "").stdout, done.stderr
    done = cli("sensitivity", str(grid_out))
    assert done.returncode == 2 and "design.kind" in done.stderr and "sobol or morris" in done.stderr, done.stderr
    lhs = tmp_path / "lhs"
    run_sweep(_spec(tmp_path, "lhs", 4), lhs, progress=False, report=False)
    done = cli("sensitivity", str(lhs))
    assert done.returncode == 2 and "lhs design" in done.stderr, done.stderr
    assert not (lhs / "sensitivity.csv").exists()


@pytest.mark.slow  # a design sweep first (the design_run fixture)
def test_a_design_sweep_draws_binned_maps_and_partial_dependence(design_run):
    from apfjax.sweep import binning

    _, out = design_run
    spec = load_sweep(out / "sweep.toml", files_must_exist=False)
    names = [m.name() for m in binning.heatmaps(spec)] + binning.partial_dependence_names(spec)
    assert sorted(names) == sorted(p.name for p in (out / "heatmaps").iterdir())
    assert "success_rate_variant=traditional.png" in names and "partial_dependence_variant=adaptive.png" in names
    for name in names:
        assert (out / "heatmaps" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    maps = binning.heatmaps(spec)
    with pytest.raises(ValueError, match="binned"):
        spec.heatmaps()  # a design has no grid to draw
    assert {(m.variant, m.x, m.y) for m in maps} == {("adaptive", "sigma", "lam"), ("traditional", "lam", "eta")}
    rows = binning.binned_rows(out / "results.parquet", spec)
    table = pq.read_table(out / "results.parquet")
    g = np.asarray(table.column("grid_index"))
    status = np.asarray(table.column("status").to_pylist())
    sigma, lam = np.asarray(table.column("sigma").to_pylist(), float), np.asarray(table.column("lam").to_pylist(), float)
    ranges = {r.name: r for r in spec.design.ranges}
    for block in spec.blocks:
        mine = [r for r in rows if r["source"] == "all" and r["variant"] == block.variant
                and all(r.get(k) == v for k, v in block.categories.items())]
        assert sum(r["runs"] for r in mine) == block.size * 6  # every run in one cell
        if block.variant == "adaptive":
            inside = (g >= block.start) & (g < block.start + block.size)
            for r in mine:  # each cell: the runs whose sigma and lam fall in its bins
                cell = inside & (binning.which_bin(ranges["sigma"], np.where(inside, sigma, 1.0)) == binning.centres(
                    ranges["sigma"]).index(r["sigma"])) & (binning.which_bin(ranges["lam"], np.where(inside, lam, 0.2)) ==
                                                          binning.centres(ranges["lam"]).index(r["lam"]))
                assert r["runs"] == cell.sum() and r["success_rate"] == pytest.approx((status[cell] == "reached").mean())
