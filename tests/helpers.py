"""What several test modules share: the small sweeps and the command line run as a user runs it."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent  # the repository

# The conftest shared_cli fixture's arguments for runs of bundled sweeps that several tests read:
# the README's sensitivity example (tests/test_docs.py derives it from the README) and the traps.
SENSITIVITY_RUN = ("sweep", "sweeps/sensitivity.toml", "--out", "{out}")
TRAPS_RUN = ("sweep", "sweeps/traps.toml", "--out", "{out}", "--trajectories", "1", "--quiet")

# 16 scenarios x 20 grid points (adaptive: sigma x w2 x lam; traditional: lam), about 10 s from the command line.
SMALL = """
name = "small"
max_steps = 150
[[scenarios]]
generator = "paper"
[[scenarios]]
generator = "random"
count = 13
seed = 2
obstacles = [3, 8]
arena = [0, 0, 12, 12]
min_distance = 6.0
[params]
kappa = 0.5
[grid]
variant = ["adaptive", "traditional"]
sigma = [0.5, 1.0, 2.0]
w2 = {start = 50, stop = 800, num = 3, scale = "log"}
lam = [0.2, 0.3]
[heatmap]  # two metrics, not the default four: the tests run this sweep many times
x = "sigma"
y = "w2"
metrics = ["success_rate", "timeout_rate"]
"""

# 8 scenarios x 6 grid points in 6 chunks of 8 runs: a finished folder to tamper with.
TINY = """
name = "tiny"
max_steps = 120
[[scenarios]]
generator = "paper"
[[scenarios]]
generator = "random"
count = 5
seed = 4
obstacles = [2, 5]
arena = [0, 0, 12, 12]
min_distance = 6.0
[grid]
sigma = [0.5, 1.0]
w2 = [100.0, 300.0, 900.0]
[heatmap]
x = "sigma"
y = "w2"
metrics = ["success_rate"]
"""


# A design sweep over 6 random scenes (the kind and n filled in): three variant blocks, both restore rules.
DESIGN = """
name = "design"
max_steps = 120
[[scenarios]]
generator = "random"
count = 6
seed = 5
obstacles = [3, 6]
[grid]
variant = ["adaptive", "traditional"]
restore = ["reset", "gradual"]
[design]
kind = "{kind}"
n = {n}
seed = 7
sigma = {{low = 0.3, high = 3.0, scale = "log"}}
lam = {{low = 0.1, high = 0.3}}
eta = {{low = 1, high = 100, scale = "log"}}
"""


def cli(*args, **kw):
    """``python -m apfjax ARGS`` in a subprocess, as a user runs it (``env``: variables
    added to this process's environment)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **kw.pop("env", {})}
    return subprocess.run([sys.executable, "-m", "apfjax", *args], capture_output=True, text=True, timeout=600, env=env, **kw)


def tables_equal(a, b) -> bool:
    """Arrow tables equal in schema and values, NaN equal to NaN (``optimality`` is NaN
    where it does not apply, and ``Table.equals`` counts NaN != NaN)."""
    import numpy as np
    import pyarrow as pa

    if a.schema != b.schema or a.num_rows != b.num_rows:
        return False
    for name in a.column_names:
        x, y = a.column(name), b.column(name)
        if pa.types.is_floating(x.type):
            if not np.array_equal(x.to_numpy(), y.to_numpy(), equal_nan=True):
                return False
        elif not x.equals(y):
            return False
    return True


def assert_agrees_with_reference(result, refs, labels) -> set:
    """The float64 agreement of an ``apfjax.rollout`` result with the NumPy reference's runs
    ``refs`` (tests/reference.py), run by run (``labels``: how each is named in a failure):
    statuses, steps, time, headings, stalls and cuts exactly; positions to 1e-9, w2cur to
    1e-12 relative, the path metrics to 1e-9. Returns the statuses seen."""
    import numpy as np

    statuses = set()
    for i, ref in enumerate(refs):
        n = ref["steps"]
        statuses.add(ref["status"])
        assert result.status_names[i] == ref["status"], labels[i]
        assert result.steps[i] == n and result.time[i] == ref["time"], (labels[i], result.steps[i], n, result.time[i], ref["time"])
        np.testing.assert_array_equal(result.heading[i, :n], ref["headings"], err_msg=labels[i])
        assert result.stall_events[i] == ref["stall_events"], labels[i]
        np.testing.assert_allclose(result.positions[i, : n + 1], ref["positions"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(result.w2cur[i, :n], ref["w2cur"], rtol=1e-12)
        assert result.cut_steps[i] == ref["cut_steps"], labels[i]
        for metric in ("path_length", "path_ratio", "min_clearance", "final_distance", "turning", "max_cut"):
            got, want = getattr(result, metric)[i], ref[metric]
            if np.isinf(want):
                assert got == want
            else:
                assert abs(got - want) <= 1e-9, (metric, labels[i], got, want)
    return statuses
