"""The sweep files shipped with apfjax (``paper``, ``random``, ``traps``, ``sensitivity``, ``barn``)."""

from pathlib import Path

BUNDLED = ("paper", "random", "traps", "sensitivity", "barn")


def bundled_sweep(name: str = "paper") -> Path:
    """Path of a sweep file shipped with apfjax (``paper``, ``random``, ``traps``, ``sensitivity``, ``barn``)."""
    here = Path(__file__).resolve().parent.parent
    for folder in (here / "_bundled_sweeps", here.parent / "sweeps"):
        path = folder / f"{name}.toml"
        if path.is_file():
            return path
    raise FileNotFoundError(f"no bundled sweep {name!r}")
