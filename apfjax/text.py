"""Words for messages: counts with their noun."""

from __future__ import annotations


def plural(n: int, noun: str, many: str | None = None) -> str:
    """``1 chunk``, ``3 chunks``, ``1,024 scenes``: ``n`` (with thousands separators) and
    ``noun``, or ``many`` (default ``noun + "s"``) when ``n != 1``."""
    return f"{n:,} {noun if n == 1 else (many or noun + 's')}"
