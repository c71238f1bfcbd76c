"""Heatmap figures read back from disk (PNG, SVG, PDF), and their names in a recording."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from apfjax import plots

SVG = "{http://www.w3.org/2000/svg}"
SIGMA = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0)  # the paper sweep's: neither linear nor log


def spec_values(values):
    """Axis values as a sweep file's ranges give them (rounded to 12 significant digits)."""
    return tuple(float(f"{v:.12g}") for v in values)


def grid(axes, seed=0):
    """Summary rows (success_rate, runs) for every point of ``axes``."""
    import itertools

    rng = np.random.default_rng(seed)
    names = [n for n, _ in axes]
    return [{**dict(zip(names, combo)), "success_rate": float(rng.integers(0, 21)) / 20, "runs": 20}
            for combo in itertools.product(*(v for _, v in axes))]


def maps(axes, x, y, metrics=("success_rate",)):
    """The maps of a sweep over ``axes`` (per variant when variant is one of them)."""
    values = dict(axes)
    others = [(n, v) for n, v in axes if n != "variant"]
    groups = [(v, {"variant": v}, others) for v in values["variant"]] if "variant" in values else [("adaptive", {}, others)]
    return plots.choose_maps(groups, x, y, metrics)


def draw(folder, rows, axes, x, y, params, title, **kw):
    return plots.write_heatmaps(folder, rows, maps(axes, x, y), params, title, **kw)


def svg_texts(path, within=None):
    """The text of every <text> element of an SVG (under the group with id ``within``)."""
    root = ET.parse(path).getroot()
    if within is not None:
        root = next(g for g in root.iter(f"{SVG}g") if g.get("id") == within)
    return ["".join(t.itertext()) for t in root.iter(f"{SVG}text")]


LOG_W2 = spec_values(np.geomspace(50, 800, 5))
ODD_W2 = spec_values(np.geomspace(50, 1000, 6))  # 91.0282..., 165.72..., 301.71..., 549.28...
AXES = [("variant", ("adaptive", "traditional")), ("lam", (0.1, 0.2)), ("w2", ODD_W2), ("sigma", SIGMA)]
PARAMS = {"eta": 10.0, "rho0": 2.0, "kappa": 0.5}


@pytest.fixture(scope="module")
def svgs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("svg")
    paths = draw(folder, grid(AXES), AXES, "sigma", "w2", PARAMS, "paper", fmt="svg")
    return {p.name: p for p in paths}


def test_png_size_follows_dpi(tmp_path):
    from matplotlib.image import imread

    axes = [("w2", LOG_W2), ("sigma", SIGMA)]
    rows = grid(axes)
    assert plots.HEATMAP_DPI == 200
    default = draw(tmp_path / "default", rows, axes, "w2", "sigma", {}, "t")
    high = draw(tmp_path / "200", rows, axes, "w2", "sigma", {}, "t", fmt="png", dpi=200)
    low = draw(tmp_path / "100", rows, axes, "w2", "sigma", {}, "t", dpi=100)
    a, b, c = (imread(p[0]) for p in (default, high, low))
    assert a.shape == b.shape
    assert abs(a.shape[0] - 2 * c.shape[0]) <= 1 and abs(a.shape[1] - 2 * c.shape[1]) <= 1
    assert a.shape[1] >= 4 * 200 and a.shape[0] >= 2 * 200  # inches times dots per inch
    assert a.shape[2] in (3, 4)


def test_svg_has_colour_bar_label_ticks_and_cells(svgs):
    texts = svg_texts(next(iter(svgs.values())))
    assert "success rate (higher is better: yellow)" in texts  # the colour bar's label
    assert {"50", "91.03", "165.7", "301.7", "549.3", "1000"} <= set(texts)  # w2, as the terminal table prints it
    assert "91.0282" not in " ".join(texts)
    assert {"0.5", "0.75", "1", "1.5", "2", "3"} <= set(texts)
    assert "sigma (uneven spacing)" in texts and "w2 (log-spaced)" in texts
    assert any(t in texts for t in ("0.00", "0.05", "0.50", "1.00"))  # the rate in each cell
    rates = [t for t in texts if len(t) == 4 and t[1] == "." and t.replace(".", "").isdigit()]
    assert len(rates) >= len(ODD_W2) * len(SIGMA)


def test_pdf(tmp_path):
    axes = [("w2", LOG_W2), ("sigma", SIGMA)]
    (path,) = draw(tmp_path, grid(axes), axes, "w2", "sigma", {}, "t", fmt="pdf")
    assert path.suffix == ".pdf"
    assert path.read_bytes().startswith(b"%PDF")


@pytest.mark.parametrize("fmt", plots.FORMATS)
def test_names_are_the_written_names(tmp_path, fmt):
    names = [m.name(fmt) for m in maps(AXES, "sigma", "w2")]
    paths = draw(tmp_path, grid(AXES), AXES, "sigma", "w2", PARAMS, "paper", fmt=fmt, dpi=50)
    assert [p.name for p in paths] == names and len(names) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)  # no temporaries left
    assert all(n.endswith(f".{fmt}") for n in names)


def test_bad_format_or_dpi(tmp_path):
    with pytest.raises(ValueError, match="png, svg, pdf"):
        maps(AXES, "sigma", "w2")[0].name("jpg")
    with pytest.raises(ValueError, match="png, svg, pdf"):
        draw(tmp_path, [], AXES, "sigma", "w2", {}, "t", fmt="eps")
    with pytest.raises(ValueError, match="dpi"):
        draw(tmp_path, [], AXES, "sigma", "w2", {}, "t", dpi=0)


def test_tick_labels_of_a_log_axis():
    assert plots.tick_labels(LOG_W2) == ["50", "100", "200", "400", "800"]
    assert plots.tick_labels(ODD_W2) == ["50", "91.03", "165.7", "301.7", "549.3", "1000"]
    assert plots.tick_labels([472.871, 12345.6, 0.000123456, 3, "reset"]) == ["472.9", "12346", "0.0001235", "3", "reset"]
    # more digits only where 4 would print two values alike
    assert plots.tick_labels([1.00001, 1.00002, 2.0]) == ["1.00001", "1.00002", "2"]


def test_axis_labels_say_the_spacing():
    assert plots.axis_label("w2", LOG_W2) == "w2 (log-spaced)"
    assert plots.axis_label("w2", ODD_W2) == "w2 (log-spaced)"
    assert plots.axis_label("sigma", SIGMA) == "sigma (uneven spacing)"
    assert plots.axis_label("lam", spec_values(np.linspace(0.05, 0.3, 6))) == "lam"
    assert plots.axis_label("K", (8, 16, 32)) == "K (log-spaced)"
    assert plots.axis_label("kappa", (0.5, 1.0)) == "kappa"  # two values: evenly spaced
    assert plots.axis_label("restore", ("reset", "gradual")) == "restore"
    assert plots.axis_label("w2", (100.0, 50.0, 200.0)) == "w2 (uneven spacing)"


def test_titles_leave_out_what_the_variant_does_not_read(svgs):
    trad = " ".join(svg_texts(svgs["success_rate_variant=traditional_lam=0.1.svg"]))
    adap = " ".join(svg_texts(svgs["success_rate_variant=adaptive_lam=0.1.svg"]))
    for unused in ("w2=", "sigma=", "kappa=", "restore="):
        assert unused not in trad
    assert "variant=traditional" in trad and "eta=10" in trad and "rho0=2" in trad and "lam=0.1" in trad
    assert "eta=" not in adap and "rho0=" not in adap
    assert "variant=adaptive" in adap and "kappa=0.5" in adap
    # the variant from the sweep's constant parameters, and "adaptive" when it is not given
    runs = np.full((1, 1), 20)
    t = plots.heatmap_title("s", {}, {"variant": "traditional", "w2": 5.0, "eta": 3.0}, "lam", None, runs)
    assert "w2=" not in t and "eta=3" in t
    t = plots.heatmap_title("s", {}, {"w2": 5.0, "eta": 3.0}, "lam", None, runs)
    assert "eta=" not in t and "w2=5" in t
    # both variants on one map: nothing is left out
    t = plots.heatmap_title("s", {}, {"w2": 5.0, "eta": 3.0}, "variant", None, runs)
    assert "w2=5" in t and "eta=3" in t


def test_title_has_no_blank_line():
    runs = np.array([[20, 20]])
    assert plots.heatmap_title("s", {}, {}, "w2", None, runs) == "s: success rate\n20 runs per cell"
    assert "\n\n" not in plots.heatmap_title("", {}, {}, "w2", None, runs)
    long = plots.heatmap_title("s", {}, {f"p{i}": 1.5 for i in range(40)}, "w2", None, runs, width=60)
    assert all(0 < len(line) <= 60 for line in long.split("\n"))


def test_one_row_grid_has_no_y_tick(tmp_path):
    axes = [("w2", LOG_W2)]
    (path,) = draw(tmp_path, grid(axes), axes, "w2", None, {}, "one row", fmt="svg")
    root = ET.parse(path).getroot()
    main = next(g for g in root.iter(f"{SVG}g") if g.get("id") == "axes_1")
    ticks = [g.get("id") for g in main.iter(f"{SVG}g") if (g.get("id") or "").startswith(("xtick", "ytick"))]
    assert ticks and not [t for t in ticks if t.startswith("ytick")]
    texts = svg_texts(path, within="axes_1")
    assert "one row: success rate" in texts and "" not in texts
    assert {"50", "100", "200", "400", "800", "w2 (log-spaced)"} <= set(texts)


def test_written_figures_do_not_depend_on_when(tmp_path):
    axes = [("w2", LOG_W2), ("sigma", SIGMA)]
    for fmt in ("svg", "pdf"):
        a = draw(tmp_path / "a", grid(axes), axes, "w2", "sigma", {}, "t", fmt=fmt)[0]
        b = draw(tmp_path / "b", grid(axes), axes, "w2", "sigma", {}, "t", fmt=fmt)[0]
        assert a.read_bytes() == b.read_bytes(), fmt


def test_recording_entity_paths_are_readable(tmp_path):
    rr = pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    from apfjax.recording import Recorder

    rr.set_strict_mode(True)
    axes = [("variant", ("adaptive", "traditional")), ("lam", (0.1, 0.2)), ("sigma", (0.5, 1.0))]
    pngs = draw(tmp_path / "heatmaps", grid(axes), axes, "sigma", None, {}, "t", dpi=30)
    (svg,) = draw(tmp_path / "svg", grid(axes[2:]), axes[2:], "sigma", None, {}, "t", fmt="svg")
    out = tmp_path / "run" / "trajectories.rrd"
    out.parent.mkdir()
    with Recorder(out) as rec:
        for png in pngs:
            rec.heatmap(png)
        rec.heatmap(pngs[0])  # the same file again: a name of its own
        rec.heatmap(svg)  # the viewer shows no SVG: not logged
        rec.close("t")
    entities = {chunk.entity_path for chunk in RrdReader(str(out)).store().stream()}
    heatmaps = sorted(e for e in entities if e.startswith("/heatmaps/"))
    assert heatmaps == sorted(f"/{k}" for k in rec.heatmaps) and len(heatmaps) == len(pngs) + 1
    assert "/heatmaps/success_rate_variant-adaptive_lam-0.1" in heatmaps and "/heatmaps/success_rate_variant-adaptive_lam-0.1-2" in heatmaps
    for e in heatmaps:
        assert "\\" not in e and "=" not in e, e
        assert all(rr.escape_entity_path_part(part) == part for part in e.strip("/").split("/")), e
