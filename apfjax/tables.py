"""Plain-text tables for the terminal."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np


def format_value(value: Any) -> str:
    if isinstance(value, (float, np.floating)):
        if np.isinf(value):
            return "inf" if value > 0 else "-inf"
        return f"{value:.4g}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def format_table(rows: Sequence[dict], columns: Sequence[str]) -> str:
    """Rows of dicts as an aligned text table with a header line."""
    cells = [[format_value(row[c]) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[j]) for r in cells)) if cells else len(c) for j, c in enumerate(columns)]
    def line(values):
        return "  ".join(v.rjust(w) if j else v.ljust(w) for j, (v, w) in enumerate(zip(values, widths)))
    return "\n".join([line(columns), line(["-" * w for w in widths])] + [line(r) for r in cells])
