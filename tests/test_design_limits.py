"""What a [design] is refused for before it samples: its size (counted from n and D) above
the limits, and a variant that would sample none of its parameters."""

import itertools
import subprocess
import sys

import numpy as np
import pytest

from apfjax import limits
from apfjax.errors import InputError
from apfjax.params import NUMERIC_FIELDS, reads
from apfjax.sweep import designs
from apfjax.sweep.dry_run import dry_run
from apfjax.sweep.sizing import check_sweep_shape
from apfjax.sweep.spec import load_sweep
from tests.helpers import cli

HEAD = 'name = "d"\nmax_steps = 50\n[[scenarios]]\ngenerator = "paper"\n'

# 200,000 Morris trajectories of 4 points: 800,000 points, below the design's own bound
# (designs.MAX_POINTS) and above the grid-point limit; SALib takes about half a minute over them.
MORRIS = HEAD + """[design]
kind = "morris"
n = 200000
sigma = {low = 0.3, high = 3.0, scale = "log"}
w2 = {low = 30, high = 3000, scale = "log"}
lam = {low = 0.1, high = 0.3}
"""

# No block is above the limit, their total is: adaptive 30,000 x 2 x 2, traditional (which
# reads lam only, and not restore) 30,000 x 2.
CROSSED = HEAD + """[grid]
variant = ["adaptive", "traditional"]
restore = ["reset", "gradual"]
collision_check = ["positions", "swept"]
[design]
kind = "lhs"
n = 30000
sigma = {low = 0.3, high = 3.0, scale = "log"}
lam = {low = 0.1, high = 0.3}
"""


@pytest.fixture
def no_sampling(monkeypatch):
    def refuse(*args):
        raise AssertionError(f"the design was sampled {args} before it was sized")

    monkeypatch.setattr(designs, "_unit_points", refuse)


@pytest.mark.parametrize("text,points", [(MORRIS, 800_000), (CROSSED, 180_000)])
def test_an_oversize_design_is_refused_before_it_samples(tmp_path, no_sampling, text, points):
    path = tmp_path / "big.toml"
    path.write_text(text)
    spec = load_sweep(path)
    assert spec.grid_size == points  # design points x categorical combinations, from n and D alone
    with pytest.raises(InputError, match=f"{points:,} points, above the limit 100,000") as refused:
        dry_run(spec, tmp_path / "out", calibrate=False)
    assert str(path) in str(refused.value)
    check_sweep_shape(spec, limits.Limits.lifted())  # lifted: sized, still not sampled
    assert not (tmp_path / "out").exists()


@pytest.mark.slow  # the command line
def test_an_oversize_design_is_refused_before_it_samples_from_the_command_line(tmp_path):
    path = tmp_path / "big.toml"
    path.write_text(MORRIS)
    out = tmp_path / "out"
    script = ("import sys\nfrom apfjax.sweep import designs\n"
              "def refuse(*args):\n    raise SystemExit('the design was sampled before it was sized')\n"
              "designs._unit_points = refuse\nfrom apfjax.cli import main\n"
              f"sys.exit(main(['sweep', {str(path)!r}, '--dry-run', '--no-calibrate', '--out', {str(out)!r}]))\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{path}: design.n:" in lines[0] and "800,000 points" in lines[0] and "--allow-large" in lines[0], lines
    assert not out.exists()


def test_sizes_counted_before_sampling_are_the_sampled_sizes(tmp_path):
    """The count that sizes a design is the number of points it then samples, and each
    parameter's axis holds every value its points take."""
    for kind, n in (("sobol", 4), ("morris", 3), ("lhs", 5), ("halton", 5)):
        path = tmp_path / f"{kind}.toml"
        path.write_text(CROSSED.replace('"lhs"', f'"{kind}"').replace("n = 30000", f"n = {n}"))
        spec = load_sweep(path)
        assert spec.grid_size == sum(b.size for b in spec.blocks) > 0, kind
        for axis in spec.grid[3:]:
            taken = [np.asarray(b.points)[:, b.names.index(axis.name)] for b in spec.blocks if axis.name in b.names]
            assert axis.values == tuple(np.unique(np.concatenate(taken)).tolist()), (kind, axis.name)


UNSAMPLED = [  # (grid, design ranges, the variant that reads none of them)
    ('variant = ["adaptive", "traditional"]', ["sigma", "w2"], "traditional"),
    ('variant = ["adaptive", "traditional"]\nrestore = ["reset", "gradual"]', ["sigma", "w2", "kappa"], "traditional"),
    ('variant = ["traditional", "adaptive"]\nK = [60, 120]', ["eta", "rho0"], "adaptive"),
]


def _design_file(tmp_path, grid, names):
    ranges = "\n".join(f"{n} = {{low = 0.2, high = 0.4}}" for n in names)
    path = tmp_path / "unsampled.toml"
    path.write_text(f"{HEAD}[grid]\n{grid}\n[design]\nkind = \"lhs\"\nn = 4\n{ranges}\n")
    return path


@pytest.mark.parametrize("grid,names,variant", UNSAMPLED)
def test_a_variant_that_samples_no_parameter_of_the_design_is_refused(tmp_path, grid, names, variant):
    path = _design_file(tmp_path, grid, names)
    with pytest.raises(InputError) as refused:
        load_sweep(path)
    line = str(refused.value)
    assert refused.value.field == "grid.variant" and str(path) in line and len(line.splitlines()) == 1, line
    assert f"the {variant} variant samples no parameter of the design" in line, line
    assert "give [design] a range of a parameter it reads (w_a, " in line, line  # what to do


def test_every_block_of_an_accepted_design_samples_a_parameter(tmp_path):
    """Whatever the variants, the categorical axes and the one sampled parameter: refused,
    or every block (every categorical combination) samples at least one dimension."""
    grids = ['variant = ["adaptive", "traditional"]', 'variant = ["adaptive", "traditional"]\nrestore = ["reset", "gradual"]',
             'variant = ["traditional"]\nrestore = ["reset", "gradual"]', 'restore = ["reset", "gradual"]\nK = [60, 120]',
             'collision_check = ["positions", "swept"]\nvariant = ["adaptive", "traditional"]']
    accepted = 0
    for grid, name in itertools.product(grids, NUMERIC_FIELDS):
        try:
            spec = load_sweep(_design_file(tmp_path, grid, [name]))
        except InputError as exc:
            assert exc.field in ("grid.variant", f"design.{name}", "grid.restore"), exc
            continue
        accepted += 1
        assert all(b.names == (name,) for b in spec.blocks), (grid, name)
        assert all(reads(b.variant, name) for b in spec.blocks)
    assert accepted > len(NUMERIC_FIELDS)


@pytest.mark.slow  # the command line
def test_a_variant_that_samples_nothing_is_refused_by_a_dry_run(tmp_path):
    path = _design_file(tmp_path, *UNSAMPLED[0][:2])
    out = tmp_path / "out"
    for extra in (["--dry-run", "--no-calibrate"], ["--resume"]):
        done = cli("sweep", str(path), "--out", str(out), "--quiet", *extra)
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and f"{path}: grid.variant: the traditional variant" in lines[0], lines
        assert not out.exists()
