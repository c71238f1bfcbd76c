"""The Numba baseline (benchmarks/numba_baseline.py, the ``bench`` extra) makes apfjax's
decisions in float64, and its obstacle cull changes no bit."""

import sys
from pathlib import Path

import numpy as np
import pytest

import apfjax

pytest.importorskip("numba")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import numba_baseline as nb  # noqa: E402

from apfjax.generators import generate  # noqa: E402


@pytest.mark.slow  # compiles the Numba kernel when its cache is cold (about 10 s)
def test_float64_decisions_equal_apfjax_and_the_cull_is_exact():
    sc = generate("random", {"count": 50, "seed": 5, "obstacles": 10, "min_distance": 12.0})
    steps = 80
    ref = apfjax.rollout(sc, apfjax.Params(**nb.PARAMS, budget_ratio=nb.BUDGET_RATIO), max_steps=steps, dtype="float64", trajectories=True)
    full = nb.rollout_numba(sc, nb.PARAMS, steps, np.float64, cull=False, details=True)
    culled = nb.rollout_numba(sc, nb.PARAMS, steps, np.float64, cull=True, details=True)
    status, taken, stalls, headings, _ = full
    np.testing.assert_array_equal(status, ref.status)
    np.testing.assert_array_equal(taken, ref.steps)
    np.testing.assert_array_equal(stalls, ref.stall_events)
    np.testing.assert_array_equal(headings, ref.heading)
    for a, b in zip(full[:4], culled[:4]):
        np.testing.assert_array_equal(a, b)
    assert culled[4].sum() < full[4].sum()  # the cull left obstacles out
