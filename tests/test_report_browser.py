"""report.html in a real browser: Debian's Chromium, driven by Playwright for Python
(``.ci/run`` installs both; elsewhere these tests skip, saying what is missing).

The page is opened from ``file://`` as a user opens it: no console error, no request
beyond the file itself, every section there, every heatmap drawn with a size (the values
of one categorical axis side by side, each map at least 300 px wide), a hover that shows a
cell's value, selectors that switch maps, one colour rule, anchors below the sticky bar, a
table that sorts and filters, the gallery's drawings, a screenshot that is not blank, and
no console message on a sweep where nothing succeeds."""

import json
import re

import numpy as np
import pytest

from apfjax.report import browser as report_browser
from tests.test_report import _expected_gallery, page_data, reported  # noqa: F401  (the fixture)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def browser():
    why = report_browser.missing()
    if why:
        pytest.skip(why)
    with report_browser.launched() as b:
        yield b


@pytest.fixture()
def opened(browser, reported):  # noqa: F811
    """(page, folder, console messages and page errors, requests) with the report loaded."""
    _, out = reported
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    problems, requests = [], []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("request", lambda r: requests.append(r.url))
    url = (out / "report.html").as_uri()
    page.goto(url)
    page.wait_for_selector("body[data-ready]", timeout=30_000)
    assert page.get_attribute("body", "data-ready") == "1", problems
    yield page, out, problems, requests, url
    page.close()


def test_loads_offline_without_errors(opened):
    page, out, problems, requests, url = opened
    assert problems == []
    assert requests == [url], "the page asked for something besides itself"
    for section in ("overview", "heatmaps", "table", "distributions", "gallery", "comparisons", "further"):
        box = page.locator(f"section#{section}").bounding_box()
        assert box and box["height"] > 40, section


def test_every_heatmap_panel_is_drawn_and_hover_shows_the_value(opened):
    page, out, problems, _, _ = opened
    data, _ = page_data(out / "report.html")
    panels = data["heatmaps"]["panels"] + [p for c in data["comparisons"] for p in c["panels"]]
    assert len(panels) == 5  # adaptive, traditional, one difference layout per outcome
    for p in panels:
        facet = facet_of(p)
        svgs = page.locator(f"#{p['id']} .chart svg")
        assert svgs.count() == (len(p["selectors"][facet]["values"]) if facet >= 0 else 1), p["id"]  # small multiples
        for i in range(svgs.count()):
            box = svgs.nth(i).bounding_box()
            assert box and box["width"] >= 300 and box["height"] > 30, p["id"]
        cells = page.locator(f"#{p['id']} .chart g.mark-rect.role-mark path")
        first = [c for c in p["cells"] if all(c[k] == 0 for k in range(len(p["selectors"])) if k != facet)]
        assert cells.count() == len(first), p["id"]
    # hover the adaptive panel's cell at the first x and the first y value (drawn at the bottom left)
    p = data["heatmaps"]["panels"][0]
    f = {name: i for i, name in enumerate(p["fields"])}
    cell = next(c for c in p["cells"] if all(c[k] == 0 for k in range(len(p["selectors"]))) and c[f["xi"]] == 0 and c[f["yi"]] == 0)
    rects = page.locator(f"#{p['id']} .chart g.mark-rect.role-mark path")
    boxes = [rects.nth(i).bounding_box() for i in range(rects.count())]
    target = min(range(len(boxes)), key=lambda i: (boxes[i]["x"], -boxes[i]["y"]))
    page.locator(f"#{p['id']}").scroll_into_view_if_needed()
    page.evaluate("window.scrollBy(0, -120)")  # clear of the sticky navigation bar
    box = rects.nth(target).bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)  # the cell's centre, over its text: both show the tooltip
    tip = page.locator("#vg-tooltip-element")
    tip.wait_for(state="visible", timeout=5000)
    text = tip.inner_text()
    assert f"{cell[f['value']]:.3f}" in text, text
    assert "95% Wilson interval" in text and f"[{cell[f['lo']]:.3f}, {cell[f['hi']]:.3f}]" in text
    assert re.search(rf"runs\s+{cell[f['runs']]}\b", text), text
    assert re.search(rf"sigma\s+{p['xs'][0]}\b", text) and re.search(rf"w2\s+{p['ys'][0]}\b", text), text
    assert problems == []


FACETS = ("restore", "source", "variant", "collision_check", "K")  # as page.js draws small multiples


def facet_of(panel) -> int:
    """The selector whose values page.js draws side by side (-1: none)."""
    for name in FACETS:
        for k, s in enumerate(panel["selectors"]):
            if k > 0 and s["name"] == name and 2 <= len(s["values"]) <= 4:
                return k
    return -1


def test_maps_side_by_side_and_selectors_switch_them(opened):
    page, out, problems, _, _ = opened
    data, _ = page_data(out / "report.html")
    p = data["heatmaps"]["panels"][0]
    f = {name: i for i, name in enumerate(p["fields"])}
    names = [s["name"] for s in p["selectors"]]
    assert names == ["metric", "source", "restore", "lam"]
    facet = names.index("restore")
    assert facet_of(p) == facet and page.locator(f"#{p['id']} select[name=restore]").count() == 0  # both rules drawn at once
    multiples = page.locator(f"#{p['id']} .multiple")
    assert [multiples.nth(i).locator("h4").inner_text() for i in range(multiples.count())] == ["restore = reset", "restore = gradual"]
    a, b = (multiples.nth(i).locator(".chart svg").bounding_box() for i in range(2))
    assert a["x"] + a["width"] <= b["x"] and abs(a["y"] - b["y"]) < 60  # side by side, not below
    texts = lambda i: sorted(multiples.nth(i).locator(".chart g.mark-text.role-mark text").all_text_contents())  # noqa: E731
    state = [0] * len(names)
    for name, index in (("metric", 1), ("source", 2), ("lam", 1)):  # each choice kept as the next is made
        page.select_option(f"#{p['id']} select[name={name}]", str(index))
        state[names.index(name)] = index
        for v in range(2):
            shown = state[:facet] + [v] + state[facet + 1:]
            expected = sorted(c[f["text"]] for c in p["cells"] if c[: len(names)] == shown)
            title = json.dumps(p["titles"][",".join(map(str, shown))])
            page.wait_for_function(f"document.querySelectorAll('#{p['id']} .multiple')[{v}].querySelector('pre.map-title').textContent === {title}")
            page.wait_for_function(f"document.querySelectorAll('#{p['id']} .multiple')[{v}].querySelectorAll('.chart g.mark-text.role-mark text')"
                                   f".length === {len(expected)}")
            assert texts(v) == expected, (name, v)
    assert problems == []


def test_one_colour_rule_and_anchors_below_the_bar(opened):
    page, out, problems, _, _ = opened
    data, _ = page_data(out / "report.html")
    legends = data["heatmaps"]["legends"]
    assert legends["success_rate"].endswith("(higher is better: yellow)") and "success_rate" not in data["heatmaps"]["lower_better"]
    for metric, legend in legends.items():  # failures: lower is better, and their scale is reversed
        if metric.startswith(("collision", "timeout")):
            assert legend.endswith("(lower is better: yellow)") and metric in data["heatmaps"]["lower_better"], metric
    panel = data["heatmaps"]["panels"][0]
    shown = page.locator(f"#{panel['id']} .chart svg").first.locator("text").all_text_contents()
    metric = panel["selectors"][0]["values"][int(page.input_value(f"#{panel['id']} select[name=metric]"))]
    name, rule = legends[metric].rsplit(" (", 1)
    assert name + f"({rule}" in shown, shown  # the colour bar's title, whole, on two lines (two tspans)
    assert not any(t.endswith("\u2026") for t in shown), shown  # nothing cut short
    bar = page.locator("nav").bounding_box()
    for link in ("heatmaps", "table", "gallery", "comparisons"):
        page.locator(f"nav a[href='#{link}']").click()
        page.wait_for_timeout(200)
        top = page.locator(f"section#{link}").bounding_box()["y"]
        assert top >= bar["height"] - 1, (link, top, bar)  # its heading is not under the sticky bar
        heading = page.locator(f"section#{link} h2").first.bounding_box()
        hit = page.evaluate("([x, y]) => { const e = document.elementFromPoint(x, y); return e ? e.closest('nav') === null : false; }",
                            [heading["x"] + 5, heading["y"] + heading["height"] / 2])
        assert hit, link  # what is under the heading's first letters is the heading, not the bar
    table = page.locator("#summary .scroll").bounding_box()
    assert table["x"] + table["width"] <= 1400  # the table scrolls inside its section instead of running off the page
    assert problems == []


def test_table_sorts_and_filters(opened):
    page, out, problems, _, _ = opened
    data, _ = page_data(out / "report.html")
    table = data["table"]
    col = table["columns"].index("success_rate")
    header = page.locator("#summary th[data-column=success_rate]")

    def column():
        return [float(t) for t in page.locator(f"#summary tbody tr td:nth-child({col + 1})").all_text_contents()]

    source = table["columns"].index("source")
    assert page.input_value("#summary input[type=search]") == "source=all"  # several sources: the pooled rows first
    values = column()  # the page opens with the best first
    assert values == sorted(values, reverse=True) and len(values) == sum(r[source] == "all" for r in table["rows"])
    assert header.get_attribute("aria-sort") == "descending"
    header.click()
    assert column() == sorted(values) and header.get_attribute("aria-sort") == "ascending"
    page.locator("#summary th[data-column=grid_index]").click()
    grid = [int(t) for t in page.locator("#summary tbody tr td:nth-child(1)").all_text_contents()]
    assert grid == sorted(grid)
    header.click()  # a rate starts best first
    assert column() == sorted(values, reverse=True)
    page.fill("#summary input[type=search]", "source=clutter success_rate >= 0.5")
    expected = [r for r in table["rows"] if r[source] == "clutter" and r[col] >= 0.5]
    assert len(column()) == len(expected)
    assert page.locator("#summary .count").inner_text().startswith(f"{len(expected)} of {len(table['rows'])} rows")
    assert page.locator("#summary .problem").inner_text() == ""
    page.fill("#summary input[type=search]", "source!=all foo>1 w2<x")
    assert len(column()) == sum(r[source] != "all" for r in table["rows"])
    assert page.locator("#summary .problem").inner_text() == "not understood, left out: foo>1 (no column foo), w2<x (needs a number)"
    page.locator("#summary th[data-column=collision_rate]").click()  # a bad rate starts best (lowest) first
    collisions = [float(t) for t in page.locator(f"#summary tbody tr td:nth-child({table['columns'].index('collision_rate') + 1})").all_text_contents()]
    assert collisions == sorted(collisions)
    assert problems == []


def test_distributions_and_gallery(opened):
    page, out, problems, _, _ = opened
    data, _ = page_data(out / "report.html")
    for m in data["distributions"]["metrics"]:
        box = page.locator(f"#distribution-{m['name']} svg").first.bounding_box()
        assert box and box["width"] > 100 and box["height"] > 100, m["name"]
    page.select_option("#distribution-charts select[name=show]", "1")  # ECDF
    page.wait_for_selector("#distribution-steps g.mark-line path")
    assert page.locator("#distribution-steps g.mark-line path").count() >= 1
    expected = _expected_gallery(out)
    figures = page.locator("#gallery figure.run")
    assert figures.count() == sum(len(runs) for _, runs in expected) > 0
    box = figures.first.locator("svg").bounding_box()
    assert box["width"] == box["height"] == 200
    assert problems == []


def test_screenshot_is_not_blank(opened, tmp_path):
    page, *_ = opened
    path = tmp_path / "report.png"
    page.screenshot(path=str(path), full_page=True)
    from matplotlib import image

    pixels = image.imread(path)[..., :3]
    assert pixels.shape[0] > 2000 and pixels.shape[1] == 1400
    assert pixels.std() > 0.05  # a blank or one-colour page has none
    assert len(np.unique((pixels[::7, ::7] * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 50


def test_a_comparison_named_to_break_the_page_does_not(browser, reported, tmp_path):  # noqa: F811
    """A compare folder whose name would end the data's <script> element (found by a helper)."""
    import shutil

    from apfjax.report import browser as rb
    from tests.helpers import cli

    _, out = reported
    copy = shutil.copytree(out, tmp_path / "copy")
    done = cli("compare", str(copy), "--axis", "restore", "--out", str(copy / "compare" / "<!--<script>"))
    assert done.returncode == 0, done.stderr
    assert cli("report", str(copy)).returncode == 0
    page, _ = rb.load(browser, copy / "report.html")
    try:
        assert page.locator("#comparisons h3").first.inner_text().startswith("compare/")
        assert page.locator("#comparisons .panel").count() >= 2
    finally:
        page.close()


NOTHING_SUCCEEDS = """
name = "stuck"
max_steps = 60
[[scenarios]]
generator = "trap"
count = 4
seed = 2
[grid]
restore = ["reset", "gradual"]
sigma = [0.5, 2.0]
"""


def drawn_without_a_message(browser, report, check=None) -> list[str]:
    """The console messages and page errors of ``report`` opened in Chromium (it must finish
    drawing, every heatmap at least 300 px wide; ``check(page)``: more, before it closes)."""
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    messages = []
    page.on("console", lambda m: messages.append(f"{m.type}: {m.text}"))
    page.on("pageerror", lambda e: messages.append(f"page error: {e}"))
    try:
        page.goto(report.as_uri())
        page.wait_for_selector("body[data-ready]", timeout=60_000)
        assert page.get_attribute("body", "data-ready") == "1", messages
        widths = page.evaluate("Array.from(document.querySelectorAll('#heatmaps .chart svg')).map(e => e.getBoundingClientRect().width)")
        assert widths and min(widths) >= 300, widths
        if check is not None:
            check(page)
    finally:
        page.close()
    return messages


@pytest.mark.parametrize("name", ["paper", "traps", "random", "sensitivity"])
def test_no_console_message_on_a_bundled_sweep(browser, tmp_path, name, shared_cli):
    from apfjax.sweep.bundled import bundled_sweep
    from tests.helpers import SENSITIVITY_RUN, TRAPS_RUN, cli

    if name == "sensitivity":  # as the README runs it (tests/test_docs.py), once a session
        out, done = shared_cli(*SENSITIVITY_RUN)
    elif name == "traps":  # once a session (tests/test_sweep.py compares its variants)
        out, done = shared_cli(*TRAPS_RUN)
    else:
        out = tmp_path / name
        done = cli("sweep", str(bundled_sweep(name)), "--out", str(out), "--trajectories", "1", "--quiet")
    assert done.returncode == 0, done.stderr
    assert drawn_without_a_message(browser, out / "report.html") == []
    if name == "sensitivity":  # the design's binned maps above; its indices added to the page by apfjax sensitivity
        done = cli("sensitivity", str(out))
        assert done.returncode == 0, done.stderr

        def indices_shown(page):
            section = page.locator("#sensitivity")
            text = section.inner_text()
            assert "variant=adaptive, restore=gradual: 384 points" in text and "variant=traditional: 320 points" in text
            box = section.locator("img.sensitivity").bounding_box()
            assert box and box["width"] >= 600 and page.evaluate("document.querySelector('img.sensitivity').naturalWidth") > 0

        assert drawn_without_a_message(browser, out / "report.html", indices_shown) == []


def test_no_console_message_when_nothing_succeeds(browser, tmp_path):
    """A sweep in which no run reaches its goal (U-traps, a short budget): empty success
    maps and an empty optimality histogram, drawn without a console message."""
    from tests.helpers import cli

    path = tmp_path / "stuck.toml"
    path.write_text(NOTHING_SUCCEEDS)
    out = tmp_path / "out"
    done = cli("sweep", str(path), "--out", str(out), "--trajectories", "1", "--quiet")
    assert done.returncode == 0, done.stderr
    import pyarrow.parquet as pq

    assert "reached" not in set(pq.read_table(out / "results.parquet").column("status").to_pylist())

    def one_note(page):
        assert page.locator("#distribution-optimality").inner_text().count("no runs in this selection") == 1

    assert drawn_without_a_message(browser, out / "report.html", one_note) == []
