"""Writing files atomically: a reader (or a resumed run) never sees half a file under
its final name, and a failed write leaves no temporary file behind.

Temporary names are ``.NAME.tmp-PID.SUFFIX`` beside the final name: unique per
process, hidden, and recognisably apfjax's (so a later run may remove stale ones of the
files it owns). Any ``OSError`` while writing (a full disk, a read-only folder) becomes
an :class:`~apfjax.errors.OutputError` naming the final path.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import re
import threading
from pathlib import Path
from typing import Iterator

from apfjax.errors import InputError, OutputError

_LIVE: set[Path] = set()  # temporaries being written now (removed on an interrupt)
# Held while a temporary is synced and renamed, so that an interrupt (which takes it
# before removing the live temporaries) never races a rename half-way.
REPLACING = threading.RLock()


def temporary(path: Path) -> Path:
    """The hidden temporary name beside ``path`` that its content is written under
    first: ``.NAME.tmp-PID.SUFFIX``, keeping the suffix for writers that read it (matplotlib)."""
    path = Path(path)
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")


def is_temporary_of(candidate: str, name: str) -> bool:
    """True when file name ``candidate`` is a temporary of final name ``name`` (any PID)."""
    p = Path(name)
    return re.fullmatch(rf"\.{re.escape(p.stem)}\.tmp-\d+{re.escape(p.suffix)}", candidate) is not None


def temporary_target(candidate: str) -> str | None:
    """The final name a temporary named ``candidate`` stands for (None: not a temporary);
    ``is_temporary_of(candidate, name)`` exactly when it returns ``name``."""
    m = re.fullmatch(r"\.(.*)\.tmp-\d+(\.[^./]*)?", candidate)
    if not m:
        return None
    name = m.group(1) + (m.group(2) or "")
    return name if is_temporary_of(candidate, name) else None


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path: Path) -> Iterator[Path]:
    """Yields the temporary path to write; when the block ends without an exception the
    content is synced and renamed to ``path``. An exception leaves ``path`` as it was and
    removes the temporary; an ``OSError`` is raised as :class:`OutputError`."""
    path = Path(path)
    tmp = temporary(path)
    _LIVE.add(tmp)
    try:
        yield tmp
        with REPLACING:
            _fsync(tmp)
            os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise OutputError(path, exc) from None
        raise
    finally:
        _LIVE.discard(tmp)


def write_bytes(path: Path, data: bytes) -> None:
    """``path`` holds ``data``, written atomically."""
    with atomic_write(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def live_temporaries() -> set[Path]:
    """The temporaries of this process's writes in progress."""
    return set(_LIVE)


def remove_live_temporaries() -> None:
    """Remove the temporaries of writes in progress (called when interrupted)."""
    for tmp in list(_LIVE):
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    """SHA-256 of a file, read in 1 MiB blocks (a large table never sits in memory whole)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclasses.dataclass(frozen=True, repr=False)
class VerifiedFile:
    """The bytes of file ``path`` as they were when their checksum was verified.

    Readers parse ``data`` (or :meth:`arrow`), never the path again: a file replaced
    between the check and the parse is not the file that was checked. ``str()`` is the
    path, for messages."""

    path: Path
    data: bytes

    def __str__(self) -> str:
        return str(self.path)

    def __repr__(self) -> str:
        return f"VerifiedFile({str(self.path)!r}, {len(self.data):,} bytes)"

    @property
    def name(self) -> str:
        return self.path.name

    def text(self) -> str:
        """The bytes as UTF-8 text; InputError naming the file when they are not."""
        try:
            return self.data.decode("utf-8")
        except UnicodeDecodeError:
            raise InputError("is not UTF-8 text", source=str(self.path)) from None

    def arrow(self):
        """A random-access pyarrow reader over the bytes (for ``pyarrow.parquet``)."""
        import pyarrow as pa

        return pa.BufferReader(self.data)


def arrow_source(source):
    """What ``pyarrow.parquet`` reads for ``source``: the verified bytes of a
    :class:`VerifiedFile`, anything else (a path, a buffer) as it is."""
    return source.arrow() if isinstance(source, VerifiedFile) else source


def read_regular(path: Path, flags: int = 0) -> bytes:
    """The bytes of regular file ``path``, read through one descriptor opened without
    following a final link and without blocking (a FIFO or a device at ``path`` is refused
    with ``OSError(EINVAL)``, never waited on)."""
    import errno
    import stat

    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC | flags)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        with os.fdopen(os.dup(fd), "rb") as fh:
            return fh.read()
    finally:
        os.close(fd)


def make_folder(path: Path, what: str = "out") -> None:
    """Create folder ``path`` (and its parents). An existing file there is an
    :class:`InputError`; a folder that cannot be made, an :class:`OutputError`."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError("exists and is not a folder", source=str(path), field=what)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(path, exc, action="cannot create folder") from None
