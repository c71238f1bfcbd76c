"""The parameter columns of matched settings (one dict per setting or row): a value as
printed, values in order, the columns that vary and those with one value throughout."""

from __future__ import annotations

from apfjax.limits import is_number
from apfjax.tables import format_value


def value_text(value) -> str:
    return format_value(value) if value is not None else ""



def ordered(values) -> tuple:
    values = list(dict.fromkeys(values))
    return tuple(sorted(values)) if all(is_number(v) for v in values) else tuple(values)



def varying_columns(rows: list, columns: list) -> list:
    """The columns with more than one value (not counting null) over ``rows``."""
    return [c for c in columns if len({r[c] for r in rows if r[c] is not None}) > 1]



def constant_columns(rows: list, columns: list, named: set) -> dict:
    """Columns with one (non-null) value in every row that a sweep sweeps or fixes."""
    out = {}
    for c in columns:
        values = {r[c] for r in rows}
        if len(values) == 1 and rows[0][c] is not None and c in named:  # (not NAME_a, NAME_b: they name A and B)
            out[c] = rows[0][c]
    return out

