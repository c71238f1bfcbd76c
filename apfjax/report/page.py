"""report.html as text: the static parts written here (overview, gallery, where the files
are), the interactive parts drawn in the browser by ``page.js`` from the data embedded
as JSON, Vega's scripts and the styles inlined, so that the file needs nothing else."""

from __future__ import annotations

import json
import re
from html import escape
from importlib import resources

from apfjax.compare.text import p_value
from apfjax.report.content import MAX_CELLS

SECTIONS = (("overview", "Overview"), ("heatmaps", "Heatmaps"), ("table", "Best and worst settings"),
            ("distributions", "Distributions"), ("gallery", "Failure gallery"), ("comparisons", "Comparisons"),
            ("further", "How to look further"))
OUTCOME_CSS = {"reached": "rgb(46,160,67)", "collided": "rgb(220,50,47)", "timeout": "rgb(255,153,0)"}


def _asset(name: str) -> str:
    return resources.files("apfjax.report").joinpath(name).read_text(encoding="utf-8")


def _script(text: str) -> str:
    """Script ``text`` as it is, checked safe inside a <script> element: nothing in it may
    end the element or switch the parser's state (``</script``, ``<!--``, ``<script``, in
    any case). ValueError otherwise: the page would break."""
    found = re.search(r"</script|<!--|<script", text, re.I)
    if found:
        raise ValueError(f"a script holds {found.group(0)!r} at {found.start()}, which would break report.html")
    return text


def _json(data) -> str:
    """``data`` as JSON that no HTML parser reads anything into: every ``<``, ``>`` and
    ``&`` (and the line separators JavaScript once refused) as ``\\uXXXX`` escapes."""
    text = json.dumps(data, separators=(",", ":"), allow_nan=False)
    for ch in "<>&\u2028\u2029":
        text = text.replace(ch, f"\\u{ord(ch):04x}")
    return text


def _kv(rows) -> str:
    return '<table class="kv">' + "".join(f"<tr><th>{escape(str(k))}</th><td>{escape(str(v))}</td></tr>" for k, v in rows) + "</table>"


def _seconds(s) -> str:
    return "-" if s is None else (f"{s:.2f} s" if s < 100 else f"{s / 60:.1f} min")


def _overview(o: dict) -> str:
    n = o["runs"]
    cards = [("runs", f"{n:,}", ""), ("grid points", f"{o['grid_points']:,}", ""), ("scenarios", f"{o['scenarios']:,}", "")]
    for name, count in o["counts"].items():
        cards.append((f"{name} ({count / max(n, 1):.1%})", f"{count:,}", name))
    out = ['<div class="cards">' + "".join(f'<div class="card {cls}"><div class="v">{escape(v)}</div><div class="k">{escape(k)}</div></div>'
                                           for k, v, cls in cards) + "</div>"]
    if o["description"]:
        out.append(f"<p>{escape(o['description'])}</p>")
    grid = [(a["name"], ", ".join(a["values"])) for a in o["grid"]] or [("(none)", "no swept axis")]
    fixed = [(k, f"{v} ({why})") for k, v, why in o["in_use"]] or [("(none)", "every parameter is swept")]
    sources = "".join(f"<tr><td>{escape(s['label'])}</td><td>{escape(s['what'])}</td>"
                      f"<td class=args>{escape(', '.join(f'{k}={v}' for k, v in s['args'].items()))}</td></tr>" for s in o["sources"])
    totals = "".join(f"<tr><td>{escape(t['source'])}</td><td class=n>{t['runs']:,}</td><td class=n>{t['success']:.3f}</td><td class=n>{t['collided']:.3f}</td>"
                     f"<td class=n>{t['timeout']:.3f}</td><td class=n>{t['feasible']:.3f}</td></tr>" for t in o["totals"])
    total = o["total_s"] or sum(s for _, s in o["timings"]) or 1.0
    phases = "".join(f'<tr><td>{escape(k[:-2].replace("_", " "))}</td><td class=n>{_seconds(s)}</td>'
                     f'<td><span class="bar" style="width:{max(1, 240 * s / total):.0f}px"></span></td></tr>' for k, s in o["timings"])
    out.append('<div class="columns">')
    run = [("variants", ", ".join(o["variants"])), ("dtype", o["dtype"]), ("max_steps", f"{o['max_steps']:,}"),
           ("chunk size", f"{o['chunk_size']:,}"), ("started", o["started"]), ("finished", o["finished"]), ("sessions", o["sessions"])]
    out.append(f"<div><h3>Swept axes</h3>{_kv(grid)}<h3>Parameters not swept</h3>{_kv(fixed)}<h3>Run</h3>{_kv(run)}</div>")
    out.append("<div><h3>Scenario sources</h3><table><tr><th>label</th><th>from</th><th>arguments</th></tr>" + sources + "</table>"
               "<h3>Outcomes per source (share of runs over the whole grid)</h3><table><tr><th>source</th><th>runs</th><th>reached</th>"
               "<th>collided</th><th>timeout</th><th>feasible</th></tr>" + totals + "</table></div>")
    versions = [(k, v) for k, v in o["versions"].items()]
    execution = ", ".join(f"{k} {v}" for k, v in o["execution"].items() if isinstance(v, (str, int, float)))
    out.append(f"<div><h3>Wall time by phase (total {_seconds(o['total_s'])})</h3><table>{phases}</table>"
               "<p class=note>Phases overlap (the reference is computed while the first chunk compiles, the heatmaps are drawn while "
               "the recording is written), so they can add up to more than the total.</p>"
               f"<h3>Versions</h3>{_kv(versions)}<h3>Devices</h3><p>{escape(', '.join(o['devices']) or '-')}"
               f"{('; ' + escape(execution)) if execution else ''}</p></div>")
    out.append("</div>")
    moved = (f'<p class="warning">The scenario file{"s" if len(o["moved"]) > 1 else ""} {escape(", ".join(o["moved"]))} named in '
             "sweep.toml is no longer where the sweep read it: put it back (or edit the path in sweep.toml) to run this again.</p>"
             if o["moved"] else "")
    out.append("<h3>Reproduce</h3><p class=note>From the folder that holds this run folder (its <code>sweep.toml</code> is the resolved "
               "sweep, scenario files named by absolute path); the same chunk size and device count on the same kind of machine give "
               "the same table bit for bit:</p>"
               f"<pre class=command>{escape(o['command'])}</pre>{moved}")
    return "".join(out)


def _gallery(g: dict) -> str:
    legend = ('<p class="legend">' + "".join(f'<span><i class="swatch" style="background:{c}"></i>{n}</span>' for n, c in OUTCOME_CSS.items())
              + '<span><i class="swatch" style="background:rgb(150,80,210)"></i>shortest free path (dashed)</span>'
              '<span>grey discs: obstacles; blue disc: start (robot radius); green circle: goal tolerance; ring: where the run ended</span></p>')
    if not g["settings"]:
        return f"<p class=note>{escape(g['note'])}</p>"
    out = [f"<p class=note>{escape(g['note'])}</p>", legend]
    for s in g["settings"]:
        out.append(f'<div class="gallery-setting" data-grid-index="{s["grid_index"]}"><h3>{escape(s["title"])}</h3><div class="drawings">')
        for d in s["drawings"]:
            out.append(f'<figure class="run" data-status="{d["status"]}">{d["svg"]}<figcaption>{escape(d["caption"])}</figcaption></figure>')
        out.append("</div></div>")
    return "".join(out)


def _comparisons(comparisons: list) -> str:
    if not comparisons:
        return ("<p class=note>No comparison in this folder. <code>apfjax compare DIR --axis AXIS</code> compares the runs at two "
                "values of an axis, scene by scene; then <code>apfjax report DIR</code> adds it here.</p>")
    out = []
    for k, c in enumerate(comparisons):
        out.append(f'<div class="comparison" id="comparison-{k}"><h3>{escape(c["name"])}: A = {escape(c["a"])}, B = {escape(c["b"])}</h3>')
        if c.get("error"):
            out.append(f'<p class="warning">{escape(c["error"])}</p></div>')
            continue
        out.append(f"<p>{c['settings']} matched setting{'s' if c['settings'] != 1 else ''}. Blue: A better, red: B better "
                   "(the scale is reversed for collisions, timeouts and metrics where lower is better); hover a cell for its "
                   "counts and test.</p>")
        if c["pooled"]:
            out.append(_pooled_table(c["pooled"]))
        out.append('<div class="maps"></div><h3>Settings by Holm-adjusted p</h3><div class="rows"></div></div>')
    return "".join(out)


def _sensitivity(section: dict) -> str:
    """The static sensitivity section: a table per analysis (variant and the --by axes) and the chart."""
    if section.get("error"):
        return f'<p class="warning">{escape(section["error"])}</p>'
    if not section.get("rows"):
        return ("<p class=note>This sweep samples a design. <code>apfjax sensitivity DIR</code> computes the Sobol' or Morris "
                "indices of a metric (success rate by default) and adds them here.</p>")
    rows = section["rows"]
    first = rows[0]
    fixed = ("source", "metric", "design", "parameter", "index", "value", "conf", "scene_low", "scene_high", "points", "scenes")
    group_keys = [k for k in first if k not in fixed]
    out = [f"<p class=note>Indices of <code>{escape(first['metric'])}</code> (source {escape(first['source'])}) from a "
           f"{escape(first['design'])} design, computed by SALib: ± is its 95% interval over the design, [low, high] the 95% "
           "interval over resamples of the scenes (wide: too few scenes a point for stable indices).</p>"]
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple((k, r[k]) for k in group_keys if r[k] != ""), []).append(r)
    for key, members in groups.items():
        label = ", ".join(f"{k}={v}" for k, v in key)
        indices = list(dict.fromkeys(r["index"] for r in members))
        head = "".join(f"<th>{escape(i)}</th><th>±</th><th>over scenes</th>" for i in indices)
        body = []
        for p in dict.fromkeys(r["parameter"] for r in members):
            cells = []
            for i in indices:
                r = next(m for m in members if m["parameter"] == p and m["index"] == i)
                scene = f"[{float(r['scene_low']):.2f}, {float(r['scene_high']):.2f}]" if r["scene_low"] not in ("", "nan") else ""
                conf = "" if r["conf"] in ("", "nan") else f"{float(r['conf']):.3f}"
                cells.append(f"<td class=n>{float(r['value']):.3f}</td><td class=n>{conf}</td><td class=n>{scene}</td>")
            body.append(f"<tr><td>{escape(p)}</td>{''.join(cells)}</tr>")
        out.append(f"<h3>{escape(label)}: {int(members[0]['points']):,} points × {int(members[0]['scenes']):,} scenes</h3>"
                   f"<table class=pooled><tr><th>parameter</th>{head}</tr>{''.join(body)}</table>")
    out.append(f'<img class="sensitivity" alt="bar chart of the indices" src="data:image/png;base64,{section["png"]}">')
    return "".join(out)


def _signed(v, rate: bool) -> str:
    if v is None:
        return "\u2013"
    return f"{v:+.3f}" if rate else f"{v:+.4g}"


def _plain(v, rate: bool) -> str:
    if v is None:
        return "\u2013"
    return f"{v:.3f}" if rate else f"{v:.4g}"


def _pooled_table(pooled: list) -> str:
    """The pooled rows of one comparison: the scene as the unit."""
    rows = "".join(
        f"<tr><td>{escape(r['measure'])}</td><td class=n>{r['n']:,}</td><td class=n>{_plain(r['value_a'], r['rate'])}</td>"
        f"<td class=n>{_plain(r['value_b'], r['rate'])}</td><td class=n>{_signed(r['difference'], r['rate'])} "
        f"[{_signed(r['diff_ci_low'], r['rate'])}, {_signed(r['diff_ci_high'], r['rate'])}]</td><td class=n>{r['only_a']:,}</td>"
        f"<td class=n>{r['only_b']:,}</td><td class=n>{p_value(r['p'])}</td></tr>" for r in pooled)
    return ("<p class=note>Pooled with the scene as the unit: per scene the mean of A \u2212 B over its matched settings, so no run "
            "counts twice; the interval is a bootstrap over scenes, the p-value an exact sign test over the scenes where A or B is "
            "higher.</p><table class=pooled><tr><th>measure</th><th>scenes</th><th>A</th><th>B</th><th>mean A \u2212 B [95%]</th>"
            f"<th>A higher</th><th>B higher</th><th>sign p</th></tr>{rows}</table>")


def _files(files: list) -> str:
    rows = "".join(f"<tr><td><code>{escape(name)}</code></td><td class=n>{escape(size)}</td><td>{escape(what)}</td></tr>" for name, size, what in files)
    return f"<table><tr><th>file</th><th>size</th><th>what it holds</th></tr>{rows}</table>"


def render(report: dict) -> str:
    """The whole page. ``report``: what :func:`apfjax.report.build.gather` returns."""
    o = report["overview"]
    data = {"heatmaps": report["heatmaps"], "table": report["table"], "distributions": report["distributions"],
            "comparisons": [{"panels": c["panels"], "table": c["table"]} for c in report["comparisons"] if not c.get("error")]}
    # comparisons with an error have no element to draw into: keep the indices of page.js and the HTML the same
    shown = [c for c in report["comparisons"] if not c.get("error")] + [c for c in report["comparisons"] if c.get("error")]
    title = f"apfjax report: {o['name']}"
    sections = SECTIONS if report.get("sensitivity") is None else (*SECTIONS[:2], ("sensitivity", "Sensitivity"), *SECTIONS[2:])
    nav = "".join(f'<a href="#{k}">{escape(v)}</a>' for k, v in sections)
    heat_note = ("<p class=note>Every heatmap the sweep defines, one panel per variant: choose the metric"
                 + (", the scenario source" if len(o["sources"]) > 1 else "") + " and the values of the other axes; hover a cell for its "
                 "parameters, value, 95% Wilson interval (rates) and runs. Rates are on a fixed 0\u20131 scale, other metrics on one scale shared "
                 "by all of their maps, as in the PNG files.</p>")
    if report["heatmaps"]["truncated"]:
        heat_note += (f'<p class="warning">{report["heatmaps"]["truncated"]} maps are left out of this page (it holds at most '
                      f'{MAX_CELLS:,} cells); their PNG files are in heatmaps/.</p>')
    if report.get("sensitivity") is not None:
        heat_note += ("<p class=note>A design has no grid: each map bins two of the sampled parameters (six bins each, in the "
                      "logarithm for a log range) and a cell holds every run whose point falls in it, whatever the other "
                      "parameters; the cell's runs are in its tooltip.</p>")
    if not report["heatmaps"]["panels"]:
        heat_note = "<p class=note>This sweep sweeps no axis, so it has no heatmap.</p>"
    elif report["heatmaps"]["without"]:
        heat_note += (f"<p class=note>No panel for variant {escape(', '.join(report['heatmaps']['without']))}: the sweep sweeps no axis "
                      "that it reads, so it has one setting; its rates are in the table below (filter <code>variant=...</code>).</p>")
    further = report["further"]
    sensitivity = ("" if report.get("sensitivity") is None else
                   f'<section id="sensitivity"><h2>Sensitivity</h2>{_sensitivity(report["sensitivity"])}</section>\n')
    body = f"""
<header><h1>{escape(title)}</h1><p>{escape(report['generated'])}</p></header>
<nav>{nav}</nav>
<main>
<section id="overview"><h2>Overview</h2>{_overview(o)}</section>
<section id="heatmaps"><h2>Heatmaps</h2>{heat_note}<div id="heatmap-panels"></div></section>
{sensitivity}<section id="table"><h2>Best and worst settings</h2><p class=note>The summary, one row per grid point (source <code>all</code>) and per scenario
source, best success rate first: click a column to sort by it (a rate starts best first: success high, collision and timeout
low; click again for the other way), type in the box to filter (<code>source=all</code>, <code>success_rate&gt;=0.5</code>,
<code>restore!=reset</code>, <code>w2&lt;300</code>, or any words).</p><div id="summary-table"></div></section>
<section id="distributions"><h2>Distributions</h2><p class=note>Over every run of the sweep, by outcome, per scenario source and variant: histograms
(stacked by outcome) or the empirical cumulative distribution (at the bin edges: the fraction of an outcome's runs at or below x).</p>
<div id="distribution-charts"></div></section>
<section id="gallery"><h2>Failure gallery</h2>{_gallery(report['gallery'])}</section>
<section id="comparisons"><h2>Comparisons</h2>{_comparisons(shown)}</section>
<section id="further"><h2>How to look further</h2>{further}{_files(report['files'])}</section>
</main>"""
    payload = _json(data)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{escape(title)}</title><style>{_asset('page.css')}</style></head><body>{body}"
            f'<script type="application/json" id="apfjax-data">{payload}</script>'
            f"<script>{_script(report['bundle'])}</script><script>{_script(_asset('page.js'))}</script></body></html>\n")

