"""The printed summary of a comparison (:func:`format_report`) and how its numbers print."""

from __future__ import annotations

import math
import os
from pathlib import Path

from apfjax.compare.columns import value_text, varying_columns
from apfjax.compare.measures import higher_is_better, is_outcome
from apfjax.compare.statistics import Comparison
from apfjax.compare.writing import REPORTED_CSV, Written
from apfjax.tables import format_table, format_value

TOP = 10
ALPHA = 0.05  # a Holm-adjusted p below it is marked in the printed table


def p_value(p: float) -> str:
    """A p-value as printed: 3 significant digits; one that underflowed to 0 as ``< 1e-300``; nan as ``-``."""
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return "-"
    return "< 1e-300" if p == 0 else f"{p:.3g}"



def _num(v, rate: bool) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3f}" if rate else format_value(v)



def _signed(v, rate: bool) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:+.3f}" if rate else (f"{v:+.4g}" if v else "0")



def _interval(r: dict, rate: bool) -> str:
    return f"{_signed(r['difference'], rate)} [{_signed(r['diff_ci_low'], rate)}, {_signed(r['diff_ci_high'], rate)}]"


def _pooled_interval(r: dict, rate: bool) -> str:
    """A pooled row's mean difference and interval, or in words why there is none."""
    if r["n"] == 0:
        return "no scene has runs of both"
    if r["n"] == 1:
        return f"{_signed(r['difference'], rate)} (one scene: no interval)"
    return _interval(r, rate)



def _marked_p(p) -> str:
    return p_value(p) + ("*" if p is not None and not math.isnan(p) and p < ALPHA else "")



def _setting_cells(rows: list, measures, single: bool) -> dict:
    """The printed cells of one setting (``rows``: its row of each measure, in order;
    ``single``: the comparison's only setting, whose Holm p is its p)."""
    if len(measures) > 1:  # the outcomes side by side
        cells = {"n": rows[0]["n"]}
        for r in rows:
            m = r["measure"]
            cells[f"{m} A/B"] = f"{_num(r['value_a'], True)}/{_num(r['value_b'], True)}"
            cells[f"{m} only"] = f"{r['only_a']}/{r['only_b']}"
            cells[f"{m} p" if single else f"{m} p_holm"] = _marked_p(r["p_holm"])
        return cells
    (r,) = rows
    rate = is_outcome(r["measure"])
    head = ("A", "B", "A-B [95% CI]", "only_a", "only_b", "McNemar p") if rate else \
        ("median A", "median B", "median A-B [95% CI]", "A>B", "B>A", "Wilcoxon p")
    values = (_num(r["value_a"], rate), _num(r["value_b"], rate), _interval(r, rate), r["only_a"], r["only_b"], p_value(r["p"]))
    return {"n": r["n"], **dict(zip(head, values)), **({} if single else {"p_holm": _marked_p(r["p_holm"])})}



def _setting_order(rows: list) -> tuple:
    def finite(v, default):
        return default if v is None or math.isnan(v) else v

    return (min(finite(r["p_holm"], 1.0) for r in rows), -max(abs(finite(r["difference"], 0.0)) for r in rows), rows[0]["group"])



def _pooled_lines(comp: Comparison) -> list:
    if not comp.pooled:
        return []
    cells = []
    for r in comp.pooled:
        rate = is_outcome(r["measure"])
        cells.append({"measure": r["measure"], "scenes": r["n"], "A": _num(r["value_a"], rate), "B": _num(r["value_b"], rate),
                      "mean A-B [95% CI]": _pooled_interval(r, rate), "A higher": r["only_a"], "B higher": r["only_b"],
                      "sign p": p_value(r["p"])})
    head = ("pooled with the scene as the unit (per scene the mean A-B over its matched settings; A, B: the scenes' mean "
            f"{'rates' if is_outcome(comp.measures[0]) else 'values'}; interval: bootstrap over scenes; exact sign test over the "
            "scenes where A or B is higher):")
    return [head, format_table(cells, list(cells[0]))]



def _scenes(n: int) -> str:
    return f"{n:,} scene{'s' if n != 1 else ''}"



def _best_lines(comp: Comparison) -> list:
    b = comp.best
    if b is None:
        return []
    rate = is_outcome(b["metric"])
    how = f"{'rate' if rate else 'median'} of {b['metric']}, {'highest' if higher_is_better(b['metric']) else 'lowest'}"
    lines = [f"best by {how}: chosen on {_scenes(b['chosen_on'])}, compared on {b['compared_on']:,} others (split seed "
             f"{b['seed']}, by source)"]
    for side in ("a", "b"):
        shown = {c: v for c, v in b[side].items() if c in b["swept"]} or b[side]
        params = ", ".join(f"{c}={value_text(v)}" for c, v in shown.items())
        lines.append(f"  {side.upper()} chose {params} ({b['metric']} {_num(b['score_' + side], rate)} on the choosing scenes)")
    return lines



def _shown_in_report(written: Written) -> bool:
    """Whether the run folder's report shows this comparison (it reads compare/NAME/compare.csv)."""
    try:
        rel = Path(os.path.abspath(written.csv)).relative_to(os.path.abspath(written.owner)).as_posix()
    except ValueError:
        return False
    return REPORTED_CSV.fullmatch(rel) is not None



def format_report(comp: Comparison, written: Written | None = None, top: int = TOP) -> str:
    """The printed summary: what A and B are and what was matched, the settings where
    they differ most (by Holm-adjusted p), the pooled rows, and where the files are."""
    settings = comp.settings
    varying = varying_columns(settings, comp.columns)
    by_setting: dict = {}
    for r in comp.rows:
        by_setting.setdefault(r["group"], []).append(r)
    per = sorted({rows[0]["n"] for rows in by_setting.values()})
    scenes = f"{per[0]}" if len(per) == 1 else f"{per[0]}-{per[-1]}"
    matched_on = [c for c in comp.key if c in varying]
    what = "outcomes" if len(comp.measures) > 1 else comp.measures[0]
    lines = [f"{comp.title}: A = {comp.label_a}, B = {comp.label_b}",
             f"{len(settings)} matched setting{'s' if len(settings) != 1 else ''}, {scenes} paired scenes "
             f"{'each' if len(settings) > 1 else ''}".rstrip() + f"; comparing {what}"
             + (f"; matched on the scene and {', '.join(matched_on)}" if matched_on else "")
             + (f"; A alone reads {', '.join(comp.only_a)}" if comp.only_a else "")
             + (f"; B alone reads {', '.join(comp.only_b)}" if comp.only_b else "")]
    lines += _best_lines(comp)
    if comp.constants and comp.best is None:
        lines.append("the same in every setting: " + ", ".join(f"{c}={value_text(v)}" for c, v in comp.constants.items()))
    shown = sorted(by_setting.values(), key=_setting_order)[:top]
    test = "exact McNemar" if is_outcome(comp.measures[0]) else "Wilcoxon signed-rank"
    if len(settings) > 1:
        lines.append(f"settings where A and B differ most ({len(shown)} of {len(settings)}, by Holm-adjusted p over the "
                     f"{len(settings)} settings; {test} test; * p_holm < {ALPHA}):")
    else:
        lines.append(f"the matched setting ({test} test; * p < {ALPHA}):")
    cells = [{**{c: "-" if settings[rows[0]["group"]][c] is None else settings[rows[0]["group"]][c] for c in varying},
              **_setting_cells(rows, comp.measures, len(settings) == 1)} for rows in shown]
    lines.append(format_table(cells, list(cells[0])))
    lines += _pooled_lines(comp)
    if written is not None:
        figs = len(written.figures)
        lines.append(f"wrote {written.csv} and {figs} difference heatmap{'s' if figs != 1 else ''}"
                     + (f" in {written.folder}" if figs else ""))
        if written.owner is not None and _shown_in_report(written):
            lines.append(f"apfjax report {written.owner} adds this comparison to {written.owner / 'report.html'}")
        if written.left:
            lines.append(f"note: {written.folder} also holds {len(written.left)} file(s) this compare did not write "
                         f"({', '.join(written.left[:3])}{', ...' if len(written.left) > 3 else ''}), left as they are")
    return "\n".join(lines)

