"""report.html of the bundled sweeps: its size, the time to write it, and the time until
every chart is drawn in headless Chromium (opened from file://, median of 5 loads).

Also, for the choice of plotting library: the same single heatmap (the paper sweep's
success rate at one setting) as a page with Vega-Lite (the bundle apfjax inlines) and
with Plotly (plotly.js inlined, when plotly is installed), loaded the same way.

    python benchmarks/report_page.py [--sweeps paper random traps]

Needs Playwright for Python and a Chromium (see apfjax/report/browser.py). Budget (issue
#15): the paper sweep's report under 10 MB, drawn in under 3 s.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import common

LOADS = 5


def _load_times(browser, path: Path) -> list[float]:
    from apfjax.report import browser as rb

    times = []
    for _ in range(LOADS):
        page, seconds = rb.load(browser, path)
        page.close()
        times.append(seconds)
    return times


def _one_heatmap_pages(folder: Path, tmp: Path) -> dict:
    """{library: page} of one heatmap drawn by each library, the data inlined."""
    from apfjax.report.assets import vega_bundle
    from apfjax.sweep.outputs import summarise
    from apfjax.sweep.spec import load_sweep

    spec = load_sweep(folder / "sweep.toml")
    rows = [r for r in summarise(folder / "results.parquet", spec)
            if r["variant"] == "adaptive" and r["restore"] == "reset" and r["kappa"] == 0.5 and r["lam"] == 0.1]
    xs = sorted({r["sigma"] for r in rows})
    ys = sorted({r["w2"] for r in rows})
    z = [[next(r["success_rate"] for r in rows if r["sigma"] == x and r["w2"] == y) for x in xs] for y in ys]
    done = "document.body.setAttribute('data-ready','1')"
    pages = {}
    values = [{"sigma": str(r["sigma"]), "w2": str(r["w2"]), "rate": r["success_rate"]} for r in rows]
    spec_vl = {"data": {"values": values}, "mark": "rect", "width": 400, "height": 300,
               "encoding": {"x": {"field": "sigma", "type": "ordinal"}, "y": {"field": "w2", "type": "ordinal"},
                            "color": {"field": "rate", "type": "quantitative", "scale": {"domain": [0, 1]}}, "tooltip": [{"field": "rate"}]}}
    pages["vega-lite"] = (f"<!DOCTYPE html><html><head><meta charset='utf-8'></head><body><div id=h></div><script>{vega_bundle()}</script>"
                          f"<script>vegaEmbed('#h', {json.dumps(spec_vl)}, {{renderer: 'svg', actions: false}}).then(() => {done});</script></body></html>")
    try:
        import plotly.offline
    except ImportError:
        plotly = None
    if plotly is not None:
        data = [{"type": "heatmap", "x": [str(x) for x in xs], "y": [str(y) for y in ys], "z": z, "zmin": 0, "zmax": 1}]
        pages["plotly"] = (f"<!DOCTYPE html><html><head><meta charset='utf-8'></head><body><div id=h style='width:500px;height:380px'></div>"
                           f"<script>{plotly.offline.get_plotlyjs()}</script>"
                           f"<script>Plotly.newPlot('h', {json.dumps(data)}).then(() => {done});</script></body></html>")
    out = {}
    for name, text in pages.items():
        path = tmp / f"one-heatmap-{name}.html"
        path.write_text(text, encoding="utf-8")
        out[name] = path
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweeps", nargs="+", default=["paper", "random", "traps"])
    args = parser.parse_args()
    common.setup()
    from apfjax import recording
    from apfjax.report import browser as rb
    from apfjax.sweep.bundled import bundled_sweep
    from apfjax.sweep.runner import run_sweep
    from apfjax.sweep.spec import load_sweep

    why = rb.missing()
    if why:
        sys.exit(f"report_page: {why}")
    rows, alternatives = [], []
    with tempfile.TemporaryDirectory() as tmp, rb.launched() as browser:
        tmp = Path(tmp)
        for name in args.sweeps:
            record = recording.sweep_recorder(20, log=lambda _: None)  # as the command line records: 20 runs a grid point
            outcome = run_sweep(load_sweep(bundled_sweep(name)), tmp / name, progress=False, log=lambda _: None, recorder=record)
            info = outcome.manifest.report
            times = _load_times(browser, outcome.report)
            rows.append({"sweep": name, "runs": outcome.manifest.runs, "MB": round(info.bytes / 1e6, 2),
                         "write_s": info.seconds, "load_median_s": round(statistics.median(times), 3),
                         "load_max_s": round(max(times), 3)})
            if name == "paper":
                for lib, page in _one_heatmap_pages(outcome.out, tmp).items():
                    t = _load_times(browser, page)
                    alternatives.append({"library": lib, "MB": round(page.stat().st_size / 1e6, 2),
                                         "load_median_s": round(statistics.median(t), 3), "load_max_s": round(max(t), 3)})
    print("report.html of the bundled sweeps (load: until every chart is drawn, headless Chromium, file://)")
    print(common.table(rows, ["sweep", "runs", "MB", "write_s", "load_median_s", "load_max_s"]))
    if alternatives:
        print("one heatmap, each library inlined:")
        print(common.table(alternatives, ["library", "MB", "load_median_s", "load_max_s"]))
    print(f"written: {common.write('report_page', {'reports': rows, 'one_heatmap': alternatives})}")


if __name__ == "__main__":
    main()
