"""Sweeps: TOML sweep files, chunked resumable execution, results, summary, heatmaps."""

from pathlib import Path

from apfjax.sweep.spec import SweepSpec, load_sweep

BUNDLED = ("paper", "random", "traps")


def bundled_sweep(name: str = "paper") -> Path:
    """Path of a sweep file shipped with apfjax (``paper``, ``random``, ``traps``)."""
    here = Path(__file__).resolve().parent.parent
    for folder in (here / "_bundled_sweeps", here.parent / "sweeps"):
        path = folder / f"{name}.toml"
        if path.is_file():
            return path
    raise FileNotFoundError(f"no bundled sweep {name!r}")


def __getattr__(name: str):
    if name in ("SweepError", "SweepOutcome", "run_sweep"):
        from apfjax.sweep import runner

        return getattr(runner, name)
    raise AttributeError(name)


__all__ = ["BUNDLED", "SweepError", "SweepOutcome", "SweepSpec", "bundled_sweep", "load_sweep", "run_sweep"]
