"""report.html: what it holds, computed again here from the run folder's files, and how
``apfjax report`` treats bad input. (tests/test_report_browser.py opens it in Chromium.)"""

import json
import math
import re
import xml.etree.ElementTree as ET

import numpy as np
import pyarrow.parquet as pq
import pytest

from apfjax import plots
from apfjax.recording import select_runs
from apfjax.report import gallery
from apfjax.stats import wilson_interval
from apfjax.sweep.outputs import summarise
from apfjax.sweep.spec import load_sweep
from tests.helpers import cli

# Two sources, both variants; the adaptive maps have two other axes (restore, lam), the
# traditional one is drawn over lam. 18 grid points x 9 scenarios; short runs, so that
# some fail.
REPORTED = """
name = "reported"
description = "a small sweep for the report's tests"
max_steps = 260
[[scenarios]]
generator = "paper"
[[scenarios]]
label = "clutter"
generator = "random"
count = 6
seed = 2
obstacles = [3, 8]
arena = [0, 0, 12, 12]
min_distance = 6.0
[grid]
variant = ["adaptive", "traditional"]
restore = ["reset", "gradual"]
sigma = [0.5, 2.0]
w2 = [100.0, 300.0]
lam = [0.2, 0.3]
[heatmap]
metrics = ["success_rate", "timeout_rate", "median_steps_success"]
"""
PER_POINT = 3


def page_data(path):
    """The JSON the page embeds (what page.js draws)."""
    text = path.read_text(encoding="utf-8")
    m = re.search(r'<script type="application/json" id="apfjax-data">(.*?)</script>', text, re.S)
    assert m, "no embedded data"
    return json.loads(m.group(1).replace("<\\/", "</")), text


@pytest.fixture(scope="module")
def reported(tmp_path_factory):
    """The sweep run from the command line (its report written at the end), then
    ``apfjax compare --axis restore`` and ``apfjax report``: (sweep file, folder)."""
    folder = tmp_path_factory.mktemp("reported")
    path = folder / "reported.toml"
    path.write_text(REPORTED)
    out = folder / "out"
    done = cli("sweep", str(path), "--out", str(out), "--trajectories", str(PER_POINT), "--quiet")
    assert done.returncode == 0, done.stderr
    assert (out / "report.html").is_file()
    (out / "report-of-the-sweep.html").write_bytes((out / "report.html").read_bytes())  # kept for a comparison below
    done = cli("compare", str(out), "--axis", "restore")
    assert done.returncode == 0, done.stderr
    assert f"apfjax report {out} adds this comparison" in done.stdout
    done = cli("report", str(out))
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"wrote {out / 'report.html'} (")
    return path, out


slow = pytest.mark.slow  # a sweep from the command line (the pure parts at the end run in the quick loop)


@slow
def test_heatmaps_are_the_sweeps_maps(reported):
    path, out = reported
    data, _ = page_data(out / "report.html")
    spec = load_sweep(out / "sweep.toml")
    rows = summarise(out / "results.parquet", spec)
    maps = spec.heatmaps()
    seen = 0
    for m in maps:
        panel = next(p for p in data["heatmaps"]["panels"] if p["variant"] == m.variant and p["x"] == m.x and p["y"] == m.y)
        sel = []
        for s in panel["selectors"]:
            want = m.metric if s["name"] == "metric" else (m.source or "all") if s["name"] == "source" else m.fixed[s["name"]]
            sel.append(s["values"].index(want))
        cells = [c for c in panel["cells"] if c[: len(sel)] == sel]
        grid, runs = plots.map_cells(rows, m)
        assert len(cells) == int((runs > 0).sum())
        f = {name: i for i, name in enumerate(panel["fields"])}
        for c in cells:
            i, j = c[f["yi"]], c[f["xi"]]
            assert c[f["runs"]] == runs[i, j]
            expected = grid[i, j]
            assert (c[f["value"]] is None) == (not math.isfinite(expected))
            if c[f["value"]] is not None:
                assert c[f["value"]] == pytest.approx(expected, abs=0)
            if m.metric in ("success_rate", "timeout_rate"):
                k = int(round(expected * runs[i, j]))
                assert (c[f["lo"]], c[f["hi"]]) == pytest.approx(wilson_interval(k, int(runs[i, j])), abs=1e-12)
        assert panel["titles"][",".join(map(str, sel))].startswith(f"reported: {plots.metric_label(m.metric)}")
        seen += 1
    assert seen == len(maps) == 3 * 3 * 4 + 3 * 3  # metrics x sources x (restore, lam combinations), and traditional over lam
    assert data["heatmaps"]["scales"]["success_rate"] == [0.0, 1.0]


@slow
def test_table_and_distributions_from_the_results(reported):
    _, out = reported
    data, _ = page_data(out / "report.html")
    spec = load_sweep(out / "sweep.toml")
    rows = summarise(out / "results.parquet", spec)
    table = data["table"]
    assert table["total"] == table["kept"] == len(rows) == 18 * 3
    col = {c: i for i, c in enumerate(table["columns"])}
    for r, t in zip(rows, table["rows"]):
        assert t[col["grid_index"]] == r["grid_index"] and t[col["source"]] == r["source"]
        assert t[col["success_rate"]] == r["success_rate"] and t[col["runs"]] == r["runs"]
    results = pq.read_table(out / "results.parquet").to_pydict()
    dist = data["distributions"]
    assert dist["sources"] == ["all", "paper", "clutter"] and dist["variants"] == ["all", "adaptive", "traditional"]
    status = np.array(results["status"])
    for m in dist["metrics"]:
        values = np.array(results[m["name"]], dtype=float)
        for source in dist["sources"]:
            for variant in dist["variants"]:
                for outcome in dist["outcomes"]:
                    sel = status == outcome
                    if source != "all":
                        sel &= np.array(results["source"]) == source
                    if variant != "all":
                        sel &= np.array(results["variant"]) == variant
                    v = values[sel & np.isfinite(values)]
                    expected = np.histogram(v, bins=np.array(m["edges"]))[0]
                    np.testing.assert_array_equal(dist["counts"][f"{source}|{variant}|{m['name']}|{outcome}"], expected)
                    assert expected.sum() == v.size  # every finite value is in a bin
        if m["integer"]:
            assert all(float(e) - 0.5 == int(float(e) - 0.5) for e in m["edges"])


def _expected_gallery(out):
    """[(grid index, [(scenario index, status)])] the gallery must show, from
    results.parquet and the recording's selection rule, independently of the report."""
    import itertools

    t = pq.read_table(out / "results.parquet").to_pydict()
    g = np.array(t["grid_index"])
    s = np.array(t["scenario_index"])
    steps = np.array(t["steps"])
    code = {"reached": 0, "collided": 1, "timeout": 2}
    status = np.array([code[x] for x in t["status"]])
    logged = select_runs(g, s, status, PER_POINT)
    failures = sorted(((int(p), int((status[g == p] != 0).sum())) for p in np.unique(g)), key=lambda x: (-x[1], x[0]))
    out_, shown = [], set()
    for p, n in failures:
        if n == 0:
            break
        mine = [r for r in logged if g[r] == p]
        kinds = [sorted((r for r in mine if t["status"][r] == kind), key=lambda r: s[r]) for kind in ("collided", "timeout")]
        rows = [r for pair in itertools.zip_longest(*kinds) for r in pair if r is not None][: gallery.PER_SETTING]
        signature = tuple((int(s[r]), t["status"][r], int(steps[r])) for r in rows)
        if rows and signature not in shown:
            out_.append((p, [(int(s[r]), t["status"][r]) for r in rows]))
            shown.add(signature)
        if len(out_) == gallery.SETTINGS:
            break
    return out_


@slow
def test_gallery_draws_the_worst_settings_failures(reported):
    _, out = reported
    _, text = page_data(out / "report.html")
    expected = _expected_gallery(out)
    assert expected, "the sweep was chosen to have failures"
    found = re.findall(r'<div class="gallery-setting" data-grid-index="(\d+)">(.*?)</div></div>', text, re.S)
    assert [int(g) for g, _ in found] == [g for g, _ in expected]
    names = pq.read_table(out / "results.parquet", columns=["scenario"]).column("scenario").to_pylist()
    for (_, body), (_, runs) in zip(found, expected):
        captions = re.findall(r"<figcaption>(.*?)</figcaption>", body)
        assert [c.split(":")[0] for c in captions] == [f"{names[s]} #{s}" for s, _ in runs]
        assert [re.search(r"data-status=\"(\w+)\"", f).group(1) for f in re.findall(r"<figure[^>]*>", body)] == [st for _, st in runs]
        for svg in re.findall(r"<svg.*?</svg>", body, re.S):
            root = ET.fromstring(svg)  # well-formed
            assert root.get("width") == str(gallery.SIZE)
            assert root.find("{http://www.w3.org/2000/svg}g/{http://www.w3.org/2000/svg}polyline[@class='path']") is not None


@slow
def test_page_is_self_contained(reported):
    _, out = reported
    data, text = page_data(out / "report.html")
    markup = re.sub(r"<script\b[^>]*>.*?</script>", "<script></script>", text, flags=re.S)  # the HTML, scripts' text left out
    assert not re.search(r"""<(script|link|img|iframe|object|embed)\b[^>]*\b(src|href|data)\s*=""", markup, re.I), "an external resource"
    assert not re.search(r"""\b(src|href)\s*=\s*["']?(https?:)?//""", markup, re.I)
    assert markup.count("<script></script>") == 3  # the data, Vega's bundle, page.js: all inline (the browser test sees no request)
    payload = re.search(r'<script type="application/json" id="apfjax-data">(.*?)</script>', text, re.S).group(1)
    assert "<" not in payload and ">" not in payload and "&" not in payload  # escaped: nothing in the data can end the element
    assert "vegaEmbed" in text and len(text) < 10e6
    assert str(out.parent) not in text  # the page, sent to a colleague, says nothing of where the folder lay
    for section in ("overview", "heatmaps", "table", "distributions", "gallery", "comparisons", "further"):
        assert f'<section id="{section}">' in text
    assert len(data["comparisons"]) == 1
    comp = data["comparisons"][0]
    pngs = sorted(p.name for p in (out / "compare" / "restore").glob("difference_*.png"))
    assert sum(1 for p in comp["panels"] for _ in {tuple(c[: len(p["selectors"])]) for c in p["cells"]}) == len(pngs)
    csv_rows = (out / "compare" / "restore" / "compare.csv").read_text().splitlines()
    assert comp["table"]["total"] == len(csv_rows) - 4  # header, a pooled row per outcome
    manifest = json.loads((out / "manifest.json").read_text())
    assert "report.html" in manifest["files"] and manifest["report"]["bytes"] == (out / "report.html").stat().st_size


@slow
def test_report_command_rebuilds_the_sweeps_page(reported, tmp_path):
    """What the sweep wrote and what apfjax report writes differ only by the comparison made
    in between and the time written in the header."""
    _, out = reported
    before, text_before = page_data(out / "report-of-the-sweep.html")
    after, text_after = page_data(out / "report.html")
    assert before["heatmaps"] == after["heatmaps"] and before["table"] == after["table"]
    assert before["distributions"] == after["distributions"]
    assert before["comparisons"] == [] and len(after["comparisons"]) == 1
    gallery_of = lambda t: re.search(r'<section id="gallery">.*?</section>', t, re.S).group(0)
    assert gallery_of(text_before) == gallery_of(text_after)


@slow
def test_bad_input_is_one_line_and_writes_nothing(reported, tmp_path):
    _, out = reported
    for args, needle in [((str(tmp_path / "nope"),), "no such folder"), ((str(tmp_path),), "not an apfjax sweep folder")]:
        done = cli("report", *args)
        assert done.returncode == 2 and needle in done.stderr and done.stderr.count("\n") == 1, done.stderr
    assert list(tmp_path.iterdir()) == []
    # a copy of the folder with a changed results table, then an unfinished one
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "report.html").unlink()
    with open(copy / "results.parquet", "r+b") as fh:
        fh.seek(100)
        byte = fh.read(1)
        fh.seek(100)
        fh.write(bytes([byte[0] ^ 1]))
    done = cli("report", str(copy))
    assert done.returncode == 2 and "results.parquet" in done.stderr and "SHA-256" in done.stderr and done.stderr.count("\n") == 1
    assert not (copy / "report.html").exists() and not list(copy.glob(".report.html.tmp*"))
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["complete"] = False
    (copy / "manifest.json").write_text(json.dumps(manifest))
    done = cli("report", str(copy))
    assert done.returncode == 2 and "unfinished" in done.stderr and not (copy / "report.html").exists()


@slow
@slow
def test_a_report_html_apfjax_did_not_write_is_never_replaced(reported, tmp_path):
    import shutil

    _, out = reported
    copy = shutil.copytree(out, tmp_path / "mine")
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["files"].remove("report.html")
    manifest.pop("report")
    (copy / "manifest.json").write_text(json.dumps(manifest))
    (copy / "report.html").write_text("<h1>my own notes</h1>")
    path = tmp_path / "reported.toml"
    path.write_text(REPORTED)
    for args in (("report", str(copy)), ("sweep", str(path), "--out", str(copy), "--resume", "--quiet"),
                 ("sweep", str(path), "--out", str(copy), "--force", "--quiet")):
        done = cli(*args)
        assert done.returncode == 2, (args, done.stderr)
        assert "report.html: is not a file apfjax wrote" in done.stderr and done.stderr.count("\n") == 1, done.stderr
        assert (copy / "report.html").read_text() == "<h1>my own notes</h1>"
    assert "--no-report" in done.stderr
    done = cli("sweep", str(path), "--out", str(copy), "--resume", "--quiet", "--no-report")  # leaves it be
    assert done.returncode == 0, done.stderr
    assert (copy / "report.html").read_text() == "<h1>my own notes</h1>"


@slow
def test_damaged_manifest_values_and_names_needing_quotes(reported, tmp_path):
    import shlex
    import shutil

    from apfjax.report.build import gather

    _, out = reported
    copy = shutil.copytree(out, tmp_path / "my run;x")
    o = gather(copy)["overview"]
    words = shlex.split(o["command"])
    assert words[:5] == ["apfjax", "sweep", "my run;x/sweep.toml", "--out", "my run;x-again"]  # from the folder holding it
    dash = shutil.copytree(out, tmp_path / "-dash")
    assert shlex.split(gather(dash)["overview"]["command"])[2:5] == ["./-dash/sweep.toml", "--out", "./-dash-again"]
    for key, value in (("scenarios", "9"), ("scenarios", 0), ("grid_points", None)):
        manifest = json.loads((out / "manifest.json").read_text())
        manifest[key] = value
        (copy / "manifest.json").write_text(json.dumps(manifest))
        done = cli("report", str(copy))
        assert done.returncode == 2 and f"({key}: must be a positive integer" in done.stderr and done.stderr.count("\n") == 1, done.stderr


@pytest.mark.slow
def test_no_report_and_force(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(REPORTED.replace("count = 6", "count = 1").replace('restore = ["reset", "gradual"]\n', ""))
    out = tmp_path / "out"
    done = cli("sweep", str(path), "--out", str(out), "--trajectories", "none", "--no-report", "--quiet")
    assert done.returncode == 0, done.stderr
    assert not (out / "report.html").exists()
    assert "report.html" not in json.loads((out / "manifest.json").read_text())["files"]
    done = cli("report", str(out))  # an older folder gets its page later
    assert done.returncode == 0, done.stderr
    _, text = page_data(out / "report.html")
    assert "No drawings: no recording" in text
    (out / "mine.txt").write_text("not apfjax's")
    done = cli("sweep", str(path), "--out", str(out), "--force", "--no-report", "--quiet", "--trajectories", "none")
    assert done.returncode == 0, done.stderr
    assert not (out / "report.html").exists() and (out / "mine.txt").exists()


# ----------------------------------------------------------------------------- the pure parts (quick)


@pytest.mark.parametrize("name", ["plain", "odd #3: reached (x)", "#1: timeout", "a b"])
def test_scenario_of_a_label(name):
    names = ["x", "y", "z", name]
    s, status = gallery._scenario_of(f"{name} #3: collided (sigma=0.5)", names, "f.rrd")
    assert (s, status) == (3, "collided")
    with pytest.raises(Exception, match="names no scenario"):
        gallery._scenario_of(f"{name} #2: collided (sigma=0.5)", names, "f.rrd")


def test_pick_orders_settings_and_runs():
    path = np.zeros((3, 2))
    logged = {(g, s): gallery.LoggedRun(g, s, st, path) for g, s, st in
              [(0, 0, "timeout"), (0, 1, "collided"), (0, 2, "reached"), (0, 3, "timeout"), (0, 4, "collided"), (1, 0, "timeout"),
               (2, 5, "timeout"), (2, 1, "timeout"), (4, 5, "timeout")]}
    logged[2, 1].differs = True
    asked = []

    def runs_of(g):
        asked.append(g)
        return [r for (gg, _), r in logged.items() if gg == g]

    chosen, seen = gallery.pick([(2, 9), (4, 9), (3, 4), (0, 5), (1, 1)], runs_of, settings=2, per_setting=3)
    assert [(g, [(r.scenario_index, r.status) for r in runs]) for g, runs in chosen] == [
        (2, [(5, "timeout")]),  # the replay that differs is not drawn
        (0, [(1, "collided"), (0, "timeout"), (4, "collided")])]  # in turn; grid point 4 would repeat grid point 2's drawing
    assert asked == [2, 4, 3, 0]  # no further than needed
    assert (0, 2) in seen and (4, 5) in seen


def test_embedded_json_and_scripts_cannot_break_out():
    from apfjax.report.page import _json, _script

    tricky = {"name": "<!--<script></ScRipt><img onerror=x>&\u2028", "n": [1.5, None]}
    text = _json(tricky)
    assert not re.search(r"[<>&\u2028\u2029]", text) and json.loads(text) == tricky
    for bad in ("a</script>b", "x = '<!--';", "</SCRIPT", "<ScRiPt>"):
        with pytest.raises(ValueError, match="would break"):
            _script(bad)


def test_drawing_rounds_and_keeps_the_path():
    scene = gallery.Scene(np.array([[5.0, 5.0, 1.0]]), np.array([0.0, 0.0]), np.array([10.0, 10.0]), 0.2, 0.5, None)
    xy = np.c_[np.linspace(0, 9, 901), np.linspace(0, 9, 901)]
    xy = np.repeat(xy, 2, axis=0)  # every point twice: an oscillation in place
    svg = gallery.svg(scene, gallery.LoggedRun(0, 0, "timeout", xy), "t <&>")
    root = ET.fromstring(svg)
    ns = "{http://www.w3.org/2000/svg}"
    points = root.find(f"{ns}g/{ns}polyline[@class='path']").get("points").split()
    assert len(points) == 901  # repeats dropped, nothing else
    first, last = (tuple(map(float, p.split(","))) for p in (points[0], points[-1]))
    assert first == (0.0, 0.0) and last == (9.0, 9.0)
    assert root.find(f"{ns}title").text == "t <&>"


def test_a_p_value_that_underflowed_is_not_printed_as_zero():
    from apfjax.compare.text import p_value

    assert p_value(0.0) == "< 1e-300" and p_value(6.717643646e-31) == "6.72e-31" and p_value(1.0) == "1"
