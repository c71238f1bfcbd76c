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
