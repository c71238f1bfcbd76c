"""Numbers in the documentation are checked here, not typed and left: every cell of the table
of the paper's cases (docs/commands.md) is run as it is written, and the performance page's
culling table and figures are those of the recorded benchmark result."""

import re

import numpy as np
import pytest

import apfjax
from tests.helpers import ROOT

pytestmark = pytest.mark.slow  # subprocesses, sweeps or many compiles: left out of the quick loop (-m "not slow")

COMMANDS = ROOT / "docs" / "commands.md"


def paper_table():
    """[(row parameters, column, eta/rho0 or None, [(status, steps)] * 3)] from docs/commands.md."""
    text = COMMANDS.read_text()
    block = text[text.index("### The paper's cases, as apfjax prints them"):]
    table = block[block.index("\n|"):].split("\n\n")[0].strip().splitlines()
    lines = table[2:]  # after the header and the rule
    cells = []
    for line in lines:
        parts = [p.strip() for p in line.strip().strip("|").split("|")]
        head, columns = parts[0], parts[1:]
        row = {
            "w2": float(re.search(r"w2 ([\d.]+)", head).group(1)),
            "sigma": float(re.search(r"σ ([\d.]+)", head).group(1)),
            "lam": float(re.search(r"λ ([\d.]+)", head).group(1)),
            "restore": re.search(r"(reset|gradual)", head).group(1),
        }
        for column, cell in zip(("adaptive", "kappa1", "traditional"), columns):
            main, _, note = cell.partition("(")
            gains = re.match(r"η ([\d.]+), ρ0 ([\d.]+)", note)
            cells.append((row, column, (float(gains.group(1)), float(gains.group(2))) if gains else None, _outcomes(main)))
            other = re.search(r"with η ([\d.]+), ρ0 ([\d.]+): ([^)]*)", note)
            if other:
                cells.append((row, column, (float(other.group(1)), float(other.group(2))), _outcomes(other.group(3))))
    return cells


def _outcomes(text):
    out, status = [], None
    for part in text.split("/"):
        words = part.split()
        if len(words) == 2:
            status = words[0]
        out.append((status, int(words[-1])))
    assert len(out) == 3, text
    return out


CELLS = paper_table()


def test_the_table_is_parsed_whole():
    assert len(CELLS) >= 9
    assert {c[1] for c in CELLS} == {"adaptive", "kappa1", "traditional"}


@pytest.mark.parametrize("row,column,gains,expected", CELLS, ids=[f"{c[0]['restore']}-{c[0]['lam']}-{c[1]}-{c[2]}" for c in CELLS])
def test_every_cell_of_the_paper_table(row, column, gains, expected):
    params = apfjax.Params(**row)
    if column == "kappa1":
        params = params.replace(kappa=1.0)
    if column == "traditional":
        eta, rho0 = gains
        params = params.replace(variant="traditional", eta=eta, rho0=rho0)
    result = apfjax.rollout(apfjax.paper_cases(), params, dtype="float64", trajectories=False)
    got = [(str(s), int(n)) for s, n in zip(result.status_names, result.steps)]
    assert got == expected
    assert np.all(result.steps >= 1)


def _markdown_of(benchmark: str) -> str:
    """What ``benchmarks/BENCHMARK.py --markdown`` prints (its table from the recorded result)."""
    import subprocess
    import sys

    return subprocess.run([sys.executable, f"benchmarks/{benchmark}.py", "--markdown"], cwd=ROOT, capture_output=True,
                          text=True, check=True).stdout.strip()


def _rendered(page: str) -> str:
    """``page`` with its generated parts filled in, as the documentation build fills them (docs/hooks.py)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("docs_hooks", ROOT / "docs" / "hooks.py")
    hooks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hooks)
    return hooks.render(page)


def test_the_culling_table_is_the_recorded_culling_benchmark():
    """The performance page's culling table is what benchmarks/culling.py prints from the
    result it recorded, and the ratios quoted beside it are that result's."""
    import json

    table = _markdown_of("culling")
    page = (ROOT / "docs" / "performance.md").read_text()
    assert "<!-- performance:culling -->" in page.splitlines() and "<!-- performance:culling_summary -->" in page.splitlines()
    text = _rendered(page)
    assert table in text
    result = json.loads((ROOT / "benchmarks" / "results" / "culling.json").read_text())
    assert f"100 obstacles run at {result['ratio_100']:.0%} of the 10-obstacle rate" in text
    assert f"1,000 obstacles at {result['ratio_1000']:.0%}" in text
    assert f"is **{result['x_careful']:.1f}x** the best batched NumPy" in text


def test_the_side_by_side_table_is_the_recorded_contenders_benchmark():
    """The performance page's table of every implementation is what benchmarks/contenders.py
    prints from the result it recorded: every contender at 10, 100 and 1,000 obstacles."""
    import json

    table = _markdown_of("contenders")
    assert table and table in _rendered((ROOT / "docs" / "performance.md").read_text())
    result = json.loads((ROOT / "benchmarks" / "results" / "contenders.json").read_text())
    assert {r["obstacles"] for r in result["rows"]} == {10, 100, 1000}
    names = {r["implementation"] for r in result["rows"]}
    assert {"apfjax.rollout", "Numba, cull + fast exp", "NumPy, careful batched", "NumPy loop, float64"} <= names
    for r in result["rows"]:
        assert r["steps_per_s"] > 0 and (r["outcomes_equal"] is None or r["outcomes_equal"] >= 0.9), r
