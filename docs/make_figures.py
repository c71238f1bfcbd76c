"""Regenerate the documentation's figures: run the bundled paper sweep, copy its two heatmaps
at lambda 0.1, kappa 0.5 (reset and gradual) into docs/, compare the restore rules
(``apfjax compare DIR --axis restore``) and copy that comparison's difference heatmap at
lambda 0.1, kappa 0.5; print the comparison's pooled line, which docs/comparing.md quotes. Then
write the folder's report.html again (with the comparison) and take ``docs/report.png``,
the top of the page with a cell's tooltip showing, in headless Chromium (Playwright; see
apfjax/report/browser.py).

    python docs/make_figures.py
"""

import shutil
import tempfile
from pathlib import Path

from apfjax import recording
from apfjax.compare.statistics import compare
from apfjax.compare.text import format_report
from apfjax.compare.writing import write
from apfjax.sweep.bundled import bundled_sweep
from apfjax.sweep.runner import run_sweep
from apfjax.sweep.spec import load_sweep

FIGURES = {
    "paper_reset_lam0.1.png": "heatmaps/success_rate_variant=adaptive_restore=reset_kappa=0.5_lam=0.1.png",
    "paper_gradual_lam0.1.png": "heatmaps/success_rate_variant=adaptive_restore=gradual_kappa=0.5_lam=0.1.png",
    "paper_reset_vs_gradual_lam0.1.png": "compare/restore/difference_reached_lam=0.1_kappa=0.5.png",
}


def main() -> None:
    docs = Path(__file__).resolve().parent
    with tempfile.TemporaryDirectory() as tmp:
        record = recording.sweep_recorder(20)  # as `apfjax sweep` records, for the report's gallery
        outcome = run_sweep(load_sweep(bundled_sweep("paper")), Path(tmp) / "paper", progress=False, recorder=record)
        comparison = compare([outcome.out], axis="restore")
        written = write(comparison)
        for target, source in FIGURES.items():
            shutil.copyfile(outcome.out / source, docs / target)
            print(f"docs/{target} <- {source}")
        print(format_report(comparison, written).splitlines()[-3])
        screenshot(outcome.out, docs / "report.png")


def screenshot(folder: Path, target: Path) -> None:
    """``target``: the top of ``folder``'s report, hovering a heatmap cell."""
    from apfjax.report import browser
    from apfjax.report.build import write_report

    path, info = write_report(folder)
    why = browser.missing()
    if why:
        raise SystemExit(f"docs/report.png not made: {why}")
    with browser.launched() as b:
        page, seconds = browser.load(b, path, width=1280, height=2000)
        cell = page.locator("#heatmap-0 .chart g.mark-rect.role-mark path").nth(8)
        box = cell.bounding_box()
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.locator("#vg-tooltip-element").wait_for(state="visible")
        page.screenshot(path=str(target), clip={"x": 0, "y": 0, "width": 1280, "height": 2000})
        page.close()
    print(f"docs/{target.name} <- {path.name} ({info['bytes'] / 1e6:.2f} MB, drawn in {seconds:.2f} s)")


if __name__ == "__main__":
    main()
