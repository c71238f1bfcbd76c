"""A's runs and B's (:class:`Sides`), and which of them are compared with which.

**Matching.** A run is matched with the run of the same scene (``scenario_index`` and
name) at the same parameters, except AXIS. A parameter a run's variant does not read is
null in ``results.parquet`` (and is taken as null here for folders written before it
was), and is not matched on: a setting of A and one of B match when they agree on
every parameter but AXIS that both have. Where each side is one variant this is the
parameters that no run of A and no run of B leaves null, so that with ``AXIS =
variant`` every adaptive (sigma, w2, ...) setting meets every traditional setting of
its lam. Runs of one side whose parameters are all equal are one setting (the first by
grid index stands for the others, which older folders repeat over the parameters a
variant does not read). Between two folders a parameter with one value in each, not the
same, is what the two sweeps change: it is not matched on, and it names A and B. Within
a matched pair of settings only the scenes run at both count.

**Best against best** (:mod:`apfjax.compare.statistics`) splits the scenes with
:func:`split_scenes` and picks each side's best setting with :func:`choose_best`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np

from apfjax.compare.columns import ordered, value_text
from apfjax.compare.measures import higher_is_better, is_outcome
from apfjax.compare.reading import RESULTS, SWEEP, Run, check_same_scenarios, load_run, scene_values
from apfjax.errors import InputError, short
from apfjax.sweep.spec import ALL_PARAMS
from apfjax.tables import format_value

SPLIT_SEED = 0


@dataclasses.dataclass
class Sides:
    """The runs of A and of B, before matching."""

    run_a: Run
    idx_a: list  # A's points (rows of run_a.points)
    run_b: Run
    idx_b: list
    exclude: set  # the axis (not matched on, not a column)
    differing: list  # what two sweeps change (A's and B's values as columns)
    label_a: str
    label_b: str
    title: str
    folder: Path | None  # the default output folder
    no_match: object  # () -> InputError, when nothing matches



def _no_match(source, why: str) -> InputError:
    return InputError(f"nothing to compare: {why}", source=str(source), field="matching")



def _pick_value(axis: str, text: str, values: list, source: str):
    """The axis value the command line's ``text`` names (as written, or as printed)."""
    for v in values:
        if str(v) == text:
            return v
    try:
        x = float(text)
    except ValueError:
        x = None
    if x is not None and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        exact = [v for v in values if v == x]
        if exact:
            return exact[0]
        printed = [v for v in values if format_value(float(v)) == format_value(x)]
        if len(printed) == 1:
            return printed[0]
    raise InputError(f"{short(text)} is not a value of {axis} (its values: {', '.join(value_text(v) for v in values)})",
                     source=source, field="--values")



def axis_sides(folder: Path, axis: str, values) -> Sides:
    if axis not in ALL_PARAMS:  # before reading the folder: a typo is said at once
        raise InputError(f"{short(axis)} is not a parameter (one of {', '.join(ALL_PARAMS)})", source="command line", field="--axis")
    run = load_run(folder, "DIR")
    sweep_file = str(folder / SWEEP)
    if axis not in run.grid:
        swept = ", ".join(run.grid) or "none"
        raise InputError(f"{axis} is not swept in this sweep (its axes: {swept})", source=sweep_file, field="--axis")
    axis_values = list(run.grid[axis])
    if len(axis_values) < 2:
        raise InputError(f"{axis} has one value in this sweep ({', '.join(value_text(v) for v in axis_values)}): there is nothing "
                         "to compare along it", source=sweep_file, field="--axis")
    if values is None:
        if len(axis_values) != 2:
            raise InputError(f"{axis} has {len(axis_values)} values ({', '.join(value_text(v) for v in axis_values)}); say which "
                             f"two to compare (--values A B)", source=sweep_file, field="--values")
        value_a, value_b = axis_values
    else:
        if len(values) != 2:
            raise InputError(f"takes two values (A B), got {len(values)}", source="command line", field="--values")
        value_a, value_b = (_pick_value(axis, str(v), axis_values, sweep_file) for v in values)
        if value_a == value_b:
            raise InputError(f"A and B must differ, got {axis}={value_text(value_a)} twice", source="command line", field="--values")
    idx_a = [i for i, p in enumerate(run.points) if p[axis] is not None and p[axis] == value_a]
    idx_b = [i for i, p in enumerate(run.points) if p[axis] is not None and p[axis] == value_b]
    for value, idx in ((value_a, idx_a), (value_b, idx_b)):
        if not idx:
            raise _no_match(folder / RESULTS, f"no run has {axis}={value_text(value)} (a variant that does not read {axis} "
                                              "leaves it empty)")
    why = f"no run at {axis}={value_text(value_a)} has a run at {axis}={value_text(value_b)} of the same scene and parameters"
    return Sides(run, idx_a, run, idx_b, {axis}, [], f"{axis}={value_text(value_a)}", f"{axis}={value_text(value_b)}", run.name,
                 folder / "compare" / axis, lambda: _no_match(folder / RESULTS, why))



def folder_sides(folder_a: Path, folder_b: Path) -> Sides:
    if os.path.abspath(folder_a) == os.path.abspath(folder_b) or (folder_a.is_dir() and folder_b.is_dir()
                                                                 and os.path.samefile(folder_a, folder_b)):
        raise InputError("is DIR_A itself; to compare two settings of one sweep, give one folder and --axis",
                         source=str(folder_b), field="DIR_B")
    run_a, run_b = load_run(folder_a, "DIR_A"), load_run(folder_b, "DIR_B")
    check_same_scenarios(run_a, run_b)
    idx_a, idx_b = list(range(len(run_a.points))), list(range(len(run_b.points)))
    seen_a = {c: {p[c] for p in run_a.points if p[c] is not None} for c in ALL_PARAMS}
    seen_b = {c: {p[c] for p in run_b.points if p[c] is not None} for c in ALL_PARAMS}
    # What the two sweeps change: a parameter with one value in each, not the same one.
    differing = [c for c in ALL_PARAMS if len(seen_a[c]) == 1 and len(seen_b[c]) == 1 and seen_a[c] != seen_b[c]]

    def no_match() -> InputError:
        apart = [c for c in ALL_PARAMS if c not in differing and seen_a[c] and seen_b[c] and not seen_a[c] & seen_b[c]]

        def listed(values):
            return ", ".join(value_text(v) for v in ordered(values))

        why = (f"no value of {apart[0]} is in both sweeps ({listed(seen_a[apart[0]])} in {folder_a}; {listed(seen_b[apart[0]])} "
               "here)" if apart else f"no setting of {folder_a} has one here with the same parameters")
        return _no_match(folder_b / RESULTS, why)

    extra_a, extra_b = [f"{c}={value_text(run_a.points[0][c])}" for c in differing], [f"{c}={value_text(run_b.points[0][c])}" for c in differing]
    for what in ("dtype", "max_steps"):
        if getattr(run_a.manifest, what) != getattr(run_b.manifest, what):
            extra_a.append(f"{what} {getattr(run_a.manifest, what)}")
            extra_b.append(f"{what} {getattr(run_b.manifest, what)}")
    if not extra_a and run_a.points == run_b.points:
        raise InputError(f"runs the same settings as {folder_a} (the same parameters, dtype and step limit): nothing tells A "
                         "from B; to compare two settings of one sweep, give one folder and --axis", source=str(folder_b), field="DIR_B")
    name_a, name_b = folder_a.name, folder_b.name
    if name_a == name_b:
        name_a, name_b = str(folder_a), str(folder_b)
    label_a = name_a + (f" ({', '.join(extra_a)})" if extra_a else "")
    label_b = name_b + (f" ({', '.join(extra_b)})" if extra_b else "")
    title = run_a.name if run_a.name == run_b.name else f"{run_a.name} vs {run_b.name}"
    return Sides(run_a, idx_a, run_b, idx_b, set(), differing, label_a, label_b, title, None, no_match)



def _groups(run: Run, idx: list, exclude) -> dict:
    """{every parameter but ``exclude`` (None where unread): (S,) int64, the point (row of
    ``run.points``) that ran each scene, -1 where none did} over the points ``idx`` of
    ``run``. Points alike in every parameter are one setting (the first run of each scene
    counts): a folder written before unread parameters were null repeats a variant's
    runs over the parameters it does not read."""
    names = [c for c in ALL_PARAMS if c not in exclude]
    members: dict = {}
    for i in idx:
        members.setdefault(tuple(run.points[i][c] for c in names), []).append(i)
    present = run.present
    out = {}
    for key, ids in members.items():
        rows = np.full(present.shape[1], -1, dtype=np.int64)
        for i in ids:
            rows[(rows < 0) & present[i]] = i
        out[key] = rows
    return out



def match(run_a: Run, idx_a: list, run_b: Run, idx_b: list, exclude=(), differing=()) -> tuple:
    """Match the points ``idx_a`` of ``run_a`` with the points ``idx_b`` of ``run_b``.

    A setting of A and one of B match when they agree on every parameter, except
    ``exclude`` (the axis) and ``differing`` (what two sweeps change), that neither
    leaves null; the parameters one side's variant does not read are not matched on.
    Returns (the parameters matched on, those only A's or only B's runs read, the row
    columns, the settings: dicts of the columns with "_rows_a", "_rows_b" (S,) the point
    of each side that ran each scene, -1 where that side has none or the other side
    lacks the scene)."""
    names = [c for c in ALL_PARAMS if c not in exclude]
    skip = set(differing)
    groups_a, groups_b = _groups(run_a, idx_a, exclude), _groups(run_b, idx_b, exclude)

    def read(values) -> frozenset:
        return frozenset(c for c, v in zip(names, values) if v is not None and c not in skip)

    patterns_b: dict = {}  # the parameters B's settings read -> those settings
    for gb in groups_b:
        patterns_b.setdefault(read(gb), []).append(gb)
    index: dict = {}  # (pattern of B, parameters matched on) -> {their values: B settings}

    def candidates(pattern, common, values_a):
        table = index.get((pattern, common))
        if table is None:
            table = index[(pattern, common)] = {}
            for gb in patterns_b[pattern]:
                vb = dict(zip(names, gb))
                table.setdefault(tuple(vb[c] for c in common), []).append(gb)
        return table.get(tuple(values_a[c] for c in common), [])

    settings, key, only_a, only_b = [], set(), set(), set()
    for ga, rows_a in groups_a.items():
        values_a, read_a = dict(zip(names, ga)), read(ga)
        for pattern in patterns_b:
            common = tuple(c for c in names if c in read_a and c in pattern)
            for gb in candidates(pattern, common, values_a):
                rows_b = groups_b[gb]
                both = (rows_a >= 0) & (rows_b >= 0)
                if not both.any():
                    continue
                values_b = dict(zip(names, gb))
                setting = {"group": len(settings)}
                for c in names:
                    if c in skip:
                        setting[f"{c}_a"], setting[f"{c}_b"] = values_a[c], values_b[c]
                    else:
                        setting[c] = values_a[c] if values_a[c] is not None else values_b[c]
                setting["_only_a"] = read_a - pattern
                setting["_only_b"] = pattern - read_a
                setting["_rows_a"] = np.where(both, rows_a, -1)
                setting["_rows_b"] = np.where(both, rows_b, -1)
                settings.append(setting)
                key.update(common)
                only_a.update(setting["_only_a"])
                only_b.update(setting["_only_b"])
    columns = []
    for c in names:
        if c in skip:
            columns += [f"{c}_a", f"{c}_b"]
        elif any(s[c] is not None for s in settings):
            columns.append(c)
    order = {c: i for i, c in enumerate(ALL_PARAMS)}
    return ([c for c in names if c in key], sorted(only_a, key=order.get), sorted(only_b, key=order.get), columns, settings)



def split_scenes(sources: list, present: np.ndarray, seed: int) -> np.ndarray:
    """(S,) bool, True for the scenes that choose the best settings, False for those that
    compare them (and for scenes no run ran). Per source (in order of first appearance)
    the present scenes are shuffled by one ``numpy.random.default_rng(seed)`` stream and
    the first half (rounded down) chooses: the halves keep every source's share."""
    rng = np.random.default_rng(seed)
    choose = np.zeros(len(sources), dtype=bool)
    for label in dict.fromkeys(sources):
        scenes = np.array([s for s, src in enumerate(sources) if src == label and present[s]], dtype=np.int64)
        if scenes.size:
            choose[rng.permutation(scenes)[: scenes.size // 2]] = True
    return choose



def _score(run: Run, rows: np.ndarray, measure: str, scenes: np.ndarray) -> float:
    """A setting's score on ``scenes`` (S,) bool: the rate of an outcome, the median of a metric."""
    v = scene_values(run, np.where(scenes, rows, -1), measure)
    v = v[np.isfinite(v)]
    if not v.size:
        return math.nan
    return float(v.mean()) if is_outcome(measure) else float(np.median(v))



def choose_best(run: Run, idx: list, exclude, measure: str, scenes: np.ndarray) -> tuple:
    """(parameters, rows (S,), score) of the best setting of ``idx`` by ``measure`` on ``scenes``
    (ties: the first setting by grid index)."""
    names = [c for c in ALL_PARAMS if c not in exclude]
    sign = 1.0 if higher_is_better(measure) else -1.0
    best = None
    for key, rows in _groups(run, idx, exclude).items():
        score = _score(run, rows, measure, scenes)
        if math.isfinite(score) and (best is None or sign * score > sign * best[2]):
            best = (dict(zip(names, key)), rows, score)
    return best

