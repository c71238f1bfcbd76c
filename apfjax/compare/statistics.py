""":func:`compare`: the :class:`Comparison` of two settings, with the paired statistics
of every matched pair of settings and the pooled rows.

**Measures.** By default the three outcomes (``reached``, ``collided``, ``timeout``), each
a 0/1 per run; ``measures=("collided",)`` picks one, ``measures=("steps",)`` a per-run
metric of the results table (over the pairs where both runs have a value).

**Statistics** (:mod:`apfjax.stats`), per matched pair of settings and measure: n paired
scenes; for an outcome the rates of A and B, their difference A - B with Newcombe's 95%
interval for paired proportions, the discordant counts ``only_a`` (A had the outcome, B
not) and ``only_b`` and the exact McNemar p; for a metric the medians of A and B, the
median paired difference with its distribution-free 95% interval, the pairs where A's
(``only_a``) or B's (``only_b``) value is the larger and the Wilcoxon signed-rank p.
``p_holm`` is Holm's adjustment over the settings of one measure. The **pooled row** of
a measure takes the scene as its unit (:func:`apfjax.stats.pooled_by_scene`): per scene
the mean over the matched settings of (A - B), so no run counts twice; its p is the
exact sign test over scenes, its interval a seeded bootstrap over scenes.

**Best against best** (``best=METRIC``): each side's best setting by METRIC is chosen on
one half of the scenes (a seeded split, stratified by source) and the two chosen
settings are compared on the other half, so that the side with more settings gains
nothing from choosing the luckiest one.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from apfjax.compare.columns import constant_columns
from apfjax.compare.matching import SPLIT_SEED, Sides, axis_sides, choose_best, folder_sides, match, split_scenes
from apfjax.compare.measures import METRICS, OUTCOMES, is_outcome
from apfjax.compare.reading import RESULTS, Run, scene_values
from apfjax.errors import InputError, short
from apfjax.stats import holm, paired_comparison, paired_counts, paired_values, pooled_by_scene
from apfjax.sweep.spec import ALL_PARAMS

POOLED = "pooled"
TESTS = {"outcome": "mcnemar", "metric": "wilcoxon", "pooled": "sign"}


@dataclasses.dataclass
class Comparison:
    """What :func:`compare` found: the matched pairs of settings and their statistics."""

    title: str  # the sweep's name (or both)
    label_a: str  # "restore=reset", or the folder (and what it changes)
    label_b: str
    key: list  # the parameters matched on
    only_a: list  # parameters only A's runs have (B's leave them null)
    only_b: list
    columns: list  # the parameter columns of a row
    settings: list  # one per matched pair of settings: the columns, "_only_a" and "_only_b" (parameters one side alone reads)
    measures: tuple  # what is compared: outcomes (OUTCOMES) or one metric
    rows: list  # one per setting and measure: "group" (the setting's index), "measure", "test", the columns, STAT_COLUMNS
    pooled: list  # one row per measure, the scene as the unit (empty with a single setting)
    named: set  # the parameters the sweeps sweep or fix (shown in titles where constant)
    heatmap: tuple  # (x, y) preferred axes
    folder: Path | None  # where the files go by default (None: --out is needed)
    best: dict | None = None  # --best: {"metric", "seed", "chosen_on", "compared_on", "a", "b"} (the chosen settings)
    sources: tuple = ()  # the folders compared (a comparison is written into one of them, or outside every run folder)
    manifests: tuple = ()  # the manifest each of ``sources`` had when it was read (written into only while it still has it)

    @property
    def constants(self) -> dict:
        """Columns with one value in every row that the sweep sweeps or fixes."""
        return constant_columns(self.settings, self.columns, self.named)

    def rows_of(self, measure: str) -> list:
        return [r for r in self.rows if r["measure"] == measure]



def _measures(outcome, metric) -> tuple:
    """The measures the command line asks for (checked before any folder is read)."""
    if outcome is not None and metric is not None:
        raise InputError("give --outcome or --metric, not both", source="command line", field="--metric")
    if outcome is not None:
        if outcome not in OUTCOMES:
            raise InputError(f"{short(outcome)} is not an outcome (one of {', '.join(OUTCOMES)})", source="command line",
                             field="--outcome")
        return (outcome,)
    if metric is not None:
        if metric not in METRICS:
            raise InputError(f"{short(metric)} is not a per-run metric (one of {', '.join(METRICS)}; for the outcomes use "
                             "--outcome)", source="command line", field="--metric")
        return (metric,)
    return OUTCOMES



def _check_best(best, split_seed) -> None:
    if best is not None and best not in (*OUTCOMES, *METRICS):
        raise InputError(f"{short(best)} is neither an outcome ({', '.join(OUTCOMES)}) nor a per-run metric ({', '.join(METRICS)})",
                         source="command line", field="--best")
    if isinstance(split_seed, bool) or not isinstance(split_seed, (int, np.integer)) or not 0 <= split_seed < 2**63:
        raise InputError(f"must be an integer >= 0, got {short(split_seed)}", source="command line", field="--split-seed")



def _check_columns(run: Run, measures, best) -> None:
    for what, field in [*((m, "--metric") for m in measures), (best, "--best")]:
        if what is not None and not is_outcome(what) and what not in run.metric_columns:
            raise InputError(f"{what} is not a column of this sweep's results table (it has {', '.join(run.metric_columns)})",
                             source=str(run.folder / RESULTS), field=field)



def compare(dirs, *, axis: str | None = None, values=None, outcome: str | None = None, metric: str | None = None,
            best: str | None = None, split_seed: int = SPLIT_SEED) -> Comparison:
    """Compare two settings of one finished sweep or two finished sweeps.

    Args:
      dirs (list[str | Path]): [DIR] (with ``axis``) or [DIR_A, DIR_B].
      axis: the swept parameter whose values are A and B (one folder).
      values (tuple | None): (A, B), two values of ``axis``; needed when it has more than two.
      outcome: compare one outcome ("reached", "collided" or "timeout"); default all three.
      metric: compare a per-run metric of results.parquet instead (one of :data:`METRICS`).
      best: compare each side's best setting by this outcome or metric, chosen on one half of
        the scenes and compared on the other (see the module docstring).
      split_seed: the seed of that split.

    InputError (one line) for any bad input, before anything is written; see
    :mod:`apfjax.compare.matching` for what is matched and this module's docstring for what
    is computed."""
    dirs = [Path(d) for d in dirs]
    if not 1 <= len(dirs) <= 2:
        raise InputError(f"give one sweep folder (with --axis) or two, got {len(dirs)}", source="command line", field="DIR")
    if len(dirs) == 1 and axis is None:
        raise InputError("with one sweep folder, say which swept parameter to compare (--axis AXIS)", source="command line",
                         field="--axis")
    if len(dirs) == 2 and axis is not None:
        raise InputError("compares two settings of one sweep folder; with two folders (A and B) leave it out",
                         source="command line", field="--axis")
    if values is not None and axis is None:
        raise InputError("needs --axis (the values are two of its values)", source="command line", field="--values")
    measures = _measures(outcome, metric)
    _check_best(best, split_seed)
    sides = axis_sides(dirs[0], axis, values) if axis is not None else folder_sides(dirs[0], dirs[1])
    for run in {id(sides.run_a): sides.run_a, id(sides.run_b): sides.run_b}.values():
        _check_columns(run, measures, best)
    if sides.folder is not None:  # the default output folder: compare/AXIS, with what else was asked
        suffix = (f"_best_{best}" if best is not None else "") + ("" if measures == OUTCOMES else f"_{measures[0]}")
        sides.folder = sides.folder.with_name(sides.folder.name + suffix)
    if best is not None:
        return _compare_best(sides, measures, best, int(split_seed))
    key, only_a, only_b, columns, settings = match(sides.run_a, sides.idx_a, sides.run_b, sides.idx_b, exclude=sides.exclude,
                                                   differing=sides.differing)
    if not settings:
        raise sides.no_match()
    rows, pooled = measure_rows(sides.run_a, sides.run_b, settings, columns, measures)
    return Comparison(sides.title, sides.label_a, sides.label_b, key, only_a, only_b, columns, settings, measures, rows, pooled,
                      _named([sides.run_a, sides.run_b]), sides.run_a.heatmap, sides.folder, None,
                      (sides.run_a.folder, sides.run_b.folder), (sides.run_a.manifest, sides.run_b.manifest))



def _compare_best(sides: Sides, measures, best: str, seed: int) -> Comparison:
    run_a, run_b = sides.run_a, sides.run_b
    present = run_a.present[sides.idx_a].any(axis=0) | run_b.present[sides.idx_b].any(axis=0)
    choose = split_scenes(run_a.sources, present, seed)
    compare_on = present & ~choose
    if not choose.any() or not compare_on.any():
        raise InputError(f"needs at least two scenes to choose on one half and compare on the other, got {int(present.sum())}",
                         source=str(run_a.folder / RESULTS), field="--best")
    chosen = []
    for run, idx, label in ((run_a, sides.idx_a, sides.label_a), (run_b, sides.idx_b, sides.label_b)):
        pick = choose_best(run, idx, sides.exclude, best, choose)
        if pick is None:
            raise InputError(f"no setting of {label} has a value of {best} on the {int(choose.sum())} choosing scenes",
                             source=str(run.folder / RESULTS), field="--best")
        chosen.append(pick)
    (pa, rows_a, score_a), (pb, rows_b, score_b) = chosen
    names = [c for c in ALL_PARAMS if c not in sides.exclude]
    differing = [c for c in names if pa[c] != pb[c]]
    setting = {"group": 0}
    columns = []
    for c in names:
        if c in differing:
            setting[f"{c}_a"], setting[f"{c}_b"] = pa[c], pb[c]
            columns += [f"{c}_a", f"{c}_b"]
        elif pa[c] is not None:
            setting[c] = pa[c]
            columns.append(c)
    both = compare_on & (rows_a >= 0) & (rows_b >= 0)
    setting.update(_only_a=frozenset(), _only_b=frozenset(), _rows_a=np.where(both, rows_a, -1), _rows_b=np.where(both, rows_b, -1))
    rows, pooled = measure_rows(run_a, run_b, [setting], columns, measures)
    info = {"metric": best, "seed": seed, "chosen_on": int(choose.sum()), "compared_on": int(both.sum()),
            "a": {c: v for c, v in pa.items() if v is not None}, "b": {c: v for c, v in pb.items() if v is not None},
            "score_a": score_a, "score_b": score_b, "swept": sorted({*run_a.grid, *run_b.grid})}
    return Comparison(sides.title, f"{sides.label_a}, best by {best}", f"{sides.label_b}, best by {best}", [], [], [], columns,
                      [setting], measures, rows, pooled, _named([run_a, run_b]), run_a.heatmap, sides.folder, info,
                      (run_a.folder, run_b.folder), (run_a.manifest, run_b.manifest))



def measure_rows(run_a: Run, run_b: Run, settings: list, columns: list, measures) -> tuple[list, list]:
    """(rows, pooled): the statistics of every matched setting for every measure (with
    Holm's p over the settings of each measure), and per measure the pooled row with the
    scene as the unit (none with a single setting)."""
    rows, pooled = [], []
    S = run_a.status.shape[1]
    for measure in measures:
        outcome = is_outcome(measure)
        sums = np.zeros((4, S))  # per scene: sum of A - B, count of pairs, sum of A, sum of B
        mine = []
        for setting in settings:
            a, b = scene_values(run_a, setting["_rows_a"], measure), scene_values(run_b, setting["_rows_b"], measure)
            both = np.isfinite(a) & np.isfinite(b)
            a, b = a[both], b[both]
            if outcome:
                c = paired_counts(a > 0.5, b > 0.5)
                s = paired_comparison(*c)
                stats = {"n": s["n"], "value_a": s["success_a"], "value_b": s["success_b"], "difference": s["difference"],
                         "diff_ci_low": s["diff_ci_low"], "diff_ci_high": s["diff_ci_high"], "only_a": s["only_a"],
                         "only_b": s["only_b"], "p": s["mcnemar_p"] if s["n"] else math.nan}
            else:
                stats = paired_values(a, b)
            at = np.flatnonzero(both)
            sums[0, at] += a - b
            sums[1, at] += 1
            sums[2, at] += a
            sums[3, at] += b
            mine.append({"group": setting["group"], "measure": measure, "test": TESTS["outcome" if outcome else "metric"],
                         **{c: setting[c] for c in columns}, "_only_a": setting["_only_a"], "_only_b": setting["_only_b"], **stats})
        for r, p in zip(mine, holm([r["p"] for r in mine])):
            r["p_holm"] = p
        rows += mine
        if len(settings) > 1:
            pooled.append({"group": POOLED, "measure": measure, "test": TESTS["pooled"], **pooled_by_scene(*sums), "p_holm": math.nan})
    return rows, pooled



def _named(runs) -> set:
    """The parameters the sweeps sweep or fix (their values are shown in the titles)."""
    return {n for run in runs for n in (*run.grid, *run.params)}

