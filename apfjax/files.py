"""Writing files atomically: a reader (or a resumed run) never sees half a file under
its final name."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator


def temporary(path: Path) -> Path:
    """The hidden temporary name beside ``path`` that its content is written under
    first: ``.NAME.tmp.SUFFIX``, keeping the suffix for writers that read it (matplotlib)."""
    path = Path(path)
    return path.with_name(f".{path.stem}.tmp{path.suffix}")


@contextlib.contextmanager
def atomic_write(path: Path) -> Iterator[Path]:
    """Yields the temporary path to write; renames it to ``path`` when the block ends
    without an exception (an exception leaves ``path`` as it was)."""
    tmp = temporary(path)
    yield tmp
    os.replace(tmp, path)
