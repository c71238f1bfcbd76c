"""Grids per variant, results by scenario source and heatmaps of any summary metric."""

import csv
import xml.etree.ElementTree as ET

import numpy as np
import pyarrow.parquet as pq
import pytest

import apfjax
from apfjax.params import UNUSED_BY_VARIANT
from apfjax.sweep.runner import run_sweep
from apfjax.sweep.spec import load_sweep, parse_sweep
from tests.helpers import cli

pytestmark = pytest.mark.slow  # sweeps from the command line

SWEEP = """
name = "mixed"
max_steps = 160
dtype = "float64"
[[scenarios]]
generator = "paper"
label = "cases"
[[scenarios]]
generator = "random"
count = 5
seed = 4
obstacles = [2, 5]
arena = [0, 0, 12, 12]
min_distance = 6.0
[grid]
variant = ["adaptive", "traditional"]
restore = ["reset", "gradual"]
sigma = [0.5, 2.0]
eta = [10.0, 50.0]
lam = [0.2, 0.3]
[heatmap]
x = "sigma"
y = "lam"
metrics = ["success_rate", "median_optimality_success"]
"""


def _spec(text=SWEEP):
    import tomllib

    return parse_sweep(tomllib.loads(text), "mixed.toml")


def test_each_variant_sweeps_only_the_axes_it_reads():
    spec = _spec()
    points = spec.grid_points()
    # adaptive: restore x sigma x lam (eta ignored); traditional: eta x lam (restore, sigma ignored)
    assert spec.grid_size == len(points) == 2 * 2 * 2 + 2 * 2
    for v in ("adaptive", "traditional"):
        mine = [p for p in points if p["variant"] == v]
        for name in UNUSED_BY_VARIANT[v]:
            assert len({p[name] for p in mine}) == 1, (v, name)  # never swept for this variant
        used = [n for n in ("restore", "sigma", "eta", "lam") if n not in UNUSED_BY_VARIANT[v]]
        combos = {tuple(p[n] for n in used) for p in mine}
        assert len(combos) == len(mine)  # every run once
    blocks = spec.blocks
    assert [(b.variant, b.categories.get("restore")) for b in blocks] == [("adaptive", "reset"), ("adaptive", "gradual"),
                                                                        ("traditional", None)]
    assert [spec.grid_point(i) for i in range(spec.grid_size)] == points


def test_remaining_runs_equal_the_full_product_and_rollout(tmp_path):
    """Dropping the axes a variant ignores changes no result: each run equals apfjax.rollout
    at its parameters, whatever value the ignored ones take (float64: the same decisions)."""
    path = tmp_path / "mixed.toml"
    path.write_text(SWEEP)
    out = tmp_path / "out"
    done = cli("sweep", str(path), "--out", str(out), "--trajectories", "none", "--quiet")
    assert done.returncode == 0, done.stderr
    spec = load_sweep(path)
    scenarios = spec.load_scenarios()
    table = pq.read_table(out / "results.parquet").to_pydict()
    g = np.array(table["grid_index"])
    for index, point in enumerate(spec.grid_points()):
        rows = np.flatnonzero(g == index)
        for ignored in ({}, {"sigma": 3.0, "restore": "gradual", "w2": 1000.0, "eta": 77.0, "rho0": 4.0}):
            chosen = {**point, **{k: v for k, v in ignored.items() if k in UNUSED_BY_VARIANT[point["variant"]]}}
            params = apfjax.Params(**{k: chosen[k] for k in apfjax.NUMERIC_FIELDS}, K=chosen["K"], restore=chosen["restore"],
                                   variant=chosen["variant"])
            result = apfjax.rollout(scenarios, params, max_steps=spec.max_steps, dtype="float64", trajectories=False)
            assert list(result.status_names) == [table["status"][r] for r in rows], point
            assert list(result.steps) == [table["steps"][r] for r in rows], point
            np.testing.assert_allclose(result.path_length, [table["path_length"][r] for r in rows], rtol=1e-12)
    assert set(table["source"]) == {"cases", "random"}
    assert "by scenario source" in cli("sweep", str(path), "--out", str(out), "--resume").stdout


def test_heatmaps_of_chosen_metrics_with_their_colour_bars(tmp_path):
    path = tmp_path / "mixed.toml"
    path.write_text(SWEEP)
    out = tmp_path / "out"
    outcome = run_sweep(load_sweep(path), out, progress=False, figure_format="svg")
    names = sorted(p.name for p in outcome.heatmaps)
    # 2 metrics x (pooled + 2 sources) x (adaptive: one per restore, sigma x lam; traditional: one, lam x eta in place of sigma)
    assert len(names) == 2 * 3 * 3 and names == sorted(p.name for p in (out / "heatmaps").iterdir())
    assert "median_optimality_success_source=cases_variant=traditional.svg" in names

    def texts(name):
        root = ET.parse(out / "heatmaps" / name).getroot()
        return ["".join(t.itertext()) for t in root.iter("{http://www.w3.org/2000/svg}text")]

    rate = texts("success_rate_source=all_variant=adaptive_restore=gradual.svg")
    assert "success rate (higher is better: yellow)" in rate and {"0.0", "0.2", "0.4", "0.6", "0.8", "1.0"} <= set(rate)  # the fixed 0-1 scale
    trad = texts("median_optimality_success_source=all_variant=traditional.svg")
    assert "median optimality success (lower is better: yellow)" in trad
    assert "lam" in trad and "eta" in trad and "sigma" not in " ".join(trad)  # its own axes
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    values = [float(r["median_optimality_success"]) for r in rows if r["median_optimality_success"]]
    shown = {float(t) for t in trad if t.replace(".", "").isdigit()}
    assert values and not shown <= {0.0, 0.2, 0.4, 0.6, 0.8, 1.0}  # its own scale, not the rates' one


BAD = [
    ('[[scenarios]]\ngenerator = "paper"\n[[scenarios]]\ngenerator = "paper"\n', "scenarios[1].label", "already labels"),
    ('[[scenarios]]\ngenerator = "paper"\nlabel = "a"\n[[scenarios]]\ngenerator = "trap"\nlabel = "A"\n', "scenarios[1].label",
     "ignoring case"),
    ('[[scenarios]]\ngenerator = "paper"\nlabel = "ALL"\n', "scenarios[0].label", "pool"),
    ('[[scenarios]]\ngenerator = "paper"\nlabel = "σ"\n', "scenarios[0].label", "ASCII"),
    ('[[scenarios]]\ngenerator = "paper"\n[grid]\neta = [1.0, 10.0]\n', "grid.eta", "no variant of this sweep reads eta"),
    ('[[scenarios]]\ngenerator = "paper"\n[params]\nvariant = "traditional"\n[grid]\nrestore = ["reset", "gradual"]\n',
     "grid.restore", "no variant"),
    ('[[scenarios]]\ngenerator = "paper"\n[[scenarios]]\nfile = "s.json"\nrequire_feasible = true\n', "scenarios[1].require_feasible",
     "'file' and 'label'"),
    ('[[scenarios]]\ngenerator = "paper"\nlabel = "a b"\n', "scenarios[0].label", "letters"),
    ('[[scenarios]]\ngenerator = "paper"\nlabel = "all"\n', "scenarios[0].label", "pool every source"),
    ('[[scenarios]]\ngenerator = "paper"\nlabel = 3\n', "scenarios[0].label", "letters"),
    ('[[scenarios]]\ngenerator = "paper"\n[grid]\nsigma = [1.0, 2.0]\n[heatmap]\nx = "sigma"\nmetrics = ["speed"]\n',
     "heatmap.metrics[0]", "not a summary column"),
    ('[[scenarios]]\ngenerator = "paper"\n[grid]\nsigma = [1.0, 2.0]\n[heatmap]\nx = "sigma"\nmetrics = "success_rate"\n',
     "heatmap.metrics", "list"),
    ('[[scenarios]]\ngenerator = "paper"\n[grid]\nsigma = [1.0, 2.0]\n[heatmap]\nx = "sigma"\nmetrics = ["runs"]\n',
     "heatmap.metrics[0]", "not a summary column"),
]


@pytest.mark.parametrize("body,field,words", BAD)
def test_bad_labels_and_metrics_are_one_line_naming_the_field(tmp_path, body, field, words):
    apfjax.save_scenarios(apfjax.paper_cases(), tmp_path / "s.json")
    path = tmp_path / "bad.toml"
    path.write_text('name = "bad"\nmax_steps = 50\n' + body)
    out = tmp_path / "out"
    done = cli("sweep", str(path), "--out", str(out), "--quiet")
    assert done.returncode == 2, done.stderr
    assert field in done.stderr and words in done.stderr and done.stderr.count("\n") == 1, done.stderr
    assert not out.exists()


def test_labels_default_to_the_generator_or_file_stem(tmp_path):
    cases = tmp_path / "my cases.json"
    apfjax.save_scenarios(apfjax.paper_cases(), cases)
    path = tmp_path / "s.toml"
    path.write_text('name = "s"\n[[scenarios]]\nfile = "my cases.json"\n[[scenarios]]\ngenerator = "trap"\ncount = 2\n')
    spec = load_sweep(path)
    assert spec.source_labels == ["my_cases", "trap"]
    assert load_sweep(path).resolved()["scenarios"][0]["label"] == "my_cases"


def test_a_file_named_all_needs_a_label_of_its_own(tmp_path):
    apfjax.save_scenarios(apfjax.paper_cases(), tmp_path / "all.json")
    path = tmp_path / "s.toml"
    path.write_text('name = "s"\n[[scenarios]]\nfile = "all.json"\n[[scenarios]]\ngenerator = "paper"\n')
    with pytest.raises(apfjax.InputError, match=r"scenarios\[0\]\.label.*the default label 'all', from the file name"):
        load_sweep(path)
    path.write_text('name = "s"\n[[scenarios]]\nfile = "all.json"\nlabel = "mine"\n[[scenarios]]\ngenerator = "paper"\n')
    assert load_sweep(path).source_labels == ["mine", "paper"]


def test_heatmap_keys_default_one_by_one():
    base = '[[scenarios]]\ngenerator = "paper"\n[grid]\nsigma = [1.0, 2.0]\nw2 = [100.0, 300.0]\nlam = [0.1, 0.2]\n'
    assert (_spec(base + '[heatmap]\nmetrics = ["collision_rate"]\n').heatmap_x, _spec(base + '[heatmap]\nmetrics = ["collision_rate"]\n').heatmap_y) == ("sigma", "w2")
    only_x = _spec(base + '[heatmap]\nx = "lam"\n')
    assert (only_x.heatmap_x, only_x.heatmap_y) == ("lam", "w2")
