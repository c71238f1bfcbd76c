"""Regenerate the README's figures: run the bundled paper sweep, copy its two heatmaps
at lambda 0.1, kappa 0.5 (reset and gradual) into docs/, compare the restore rules
(``apfjax compare DIR --axis restore``) and copy that comparison's difference heatmap at
lambda 0.1, kappa 0.5; print the comparison's pooled line, which the README quotes.

    python docs/make_figures.py
"""

import shutil
import tempfile
from pathlib import Path

from apfjax import compare
from apfjax.sweep import bundled_sweep, load_sweep, run_sweep

FIGURES = {
    "paper_reset_lam0.1.png": "heatmaps/success_rate_variant=adaptive_restore=reset_kappa=0.5_lam=0.1.png",
    "paper_gradual_lam0.1.png": "heatmaps/success_rate_variant=adaptive_restore=gradual_kappa=0.5_lam=0.1.png",
    "paper_reset_vs_gradual_lam0.1.png": "compare/restore/difference_lam=0.1_kappa=0.5.png",
}


def main() -> None:
    docs = Path(__file__).resolve().parent
    with tempfile.TemporaryDirectory() as tmp:
        outcome = run_sweep(load_sweep(bundled_sweep("paper")), Path(tmp) / "paper", progress=False)
        comparison = compare.compare([outcome.out], axis="restore")
        written = compare.write(comparison)
        for target, source in FIGURES.items():
            shutil.copyfile(outcome.out / source, docs / target)
            print(f"docs/{target} <- {source}")
        print(compare.format_report(comparison, written).splitlines()[-2])


if __name__ == "__main__":
    main()
