"""``apfjax compare``: the command's entry (:func:`run_compare`), used by the command line."""

from __future__ import annotations

from apfjax.compare.matching import SPLIT_SEED
from apfjax.compare.statistics import Comparison, compare
from apfjax.compare.writing import Written, write
from apfjax.errors import InputError


def run_compare(dirs, *, axis=None, values=None, out=None, outcome=None, metric=None, best=None,
                split_seed=SPLIT_SEED) -> tuple[Comparison, Written]:
    """``apfjax compare``: :func:`apfjax.compare.statistics.compare` then :func:`apfjax.compare.writing.write`."""
    if out is None and len(dirs) == 2 and axis is None:  # said before reading anything
        raise InputError("is needed to compare two folders (where compare.csv and the heatmaps go)", source="command line",
                         field="--out")
    comp = compare(dirs, axis=axis, values=values, outcome=outcome, metric=metric, best=best, split_seed=split_seed)
    return comp, write(comp, out)

