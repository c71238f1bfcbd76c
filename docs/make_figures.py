"""Regenerate the README's figures: run the bundled paper sweep and copy its two heatmaps
at lambda 0.1, kappa 0.5 (reset and gradual) into docs/.

    python docs/make_figures.py
"""

import shutil
import tempfile
from pathlib import Path

from apfjax.sweep import bundled_sweep, load_sweep, run_sweep

FIGURES = {
    "paper_reset_lam0.1.png": "success_variant=adaptive_restore=reset_kappa=0.5_lam=0.1.png",
    "paper_gradual_lam0.1.png": "success_variant=adaptive_restore=gradual_kappa=0.5_lam=0.1.png",
}


def main() -> None:
    docs = Path(__file__).resolve().parent
    with tempfile.TemporaryDirectory() as tmp:
        outcome = run_sweep(load_sweep(bundled_sweep("paper")), Path(tmp) / "paper", progress=False)
        for target, source in FIGURES.items():
            shutil.copyfile(outcome.out / "heatmaps" / source, docs / target)
            print(f"docs/{target} <- heatmaps/{source}")


if __name__ == "__main__":
    main()
