"""The run folder: whose it is, who holds it, and what apfjax wrote there.

A folder is apfjax's only when its ``manifest.json`` says so (:mod:`apfjax.manifest`).
The manifest lists every file apfjax writes there *before* writing it (``files``, and the
chunk files by their pattern and count), so ``--force`` removes exactly those and never a
file apfjax did not write. Each finished chunk and output is recorded with its SHA-256 and
verified whenever it is read back.

One process at a time: :meth:`RunFolder.lock` holds an exclusive ``fcntl.flock`` on
``.apfjax.lock`` while a command writes; a second process is refused with the holder's
PID. Every command that reads or writes a run folder (the sweep, ``compare``, ``report``,
``export``) goes through :class:`RunFolder`; a manifest is changed only by saving a new
:class:`~apfjax.manifest.Manifest` under the lock.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

from apfjax.errors import InputError, OutputError
from apfjax.files import atomic_write, sha256_bytes, sha256_file, temporary_target
from apfjax.manifest import CHUNK_PATTERN, FILE, FORMAT, ChunkEntry, Manifest

MANIFEST = FILE
LOCK = ".apfjax.lock"
FOLDERS = ("chunks", "heatmaps")  # folders apfjax makes; removed by --force only when empty

__all__ = ["CHUNK_PATTERN", "FOLDERS", "LOCK", "MANIFEST", "RunFolder", "chunk_file", "owning_run_folder"]


def chunk_file(index: int) -> str:
    return CHUNK_PATTERN.format(index=index)


class RunFolder:
    """Run folder ``path``: its manifest, its lock, the files apfjax owns there.

    Reading (:meth:`read`, :meth:`inspect`, :meth:`finished`, :meth:`verified`,
    :meth:`verify_chunk`) needs no lock; writing (:meth:`save`, :meth:`remove_owned`,
    :meth:`remove_stale_temporaries`) only happens while this object holds the lock
    (``with folder.lock(): ...``)."""

    def __init__(self, path):
        self.path = Path(path)
        self._fd: int | None = None

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    @property
    def manifest_path(self) -> Path:
        return self.path / MANIFEST

    # ------------------------------------------------------------------ reading

    def read(self) -> Manifest | None:
        """The folder's validated manifest; None when there is none. InputError when the
        file is not an apfjax manifest or is damaged."""
        try:
            raw = self.manifest_path.read_bytes()
        except (FileNotFoundError, NotADirectoryError):
            return None
        except OSError as exc:
            raise InputError(f"cannot be read ({exc.strerror or exc})", source=str(self.manifest_path)) from None
        try:
            data = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError):
            data = None
        return Manifest.from_json(data, self.manifest_path)

    def claims(self) -> bool:
        """Whether the folder holds a manifest that says it is apfjax's (damaged or not)."""
        try:
            data = json.loads(self.manifest_path.read_bytes().decode("utf-8"))
        except (OSError, ValueError, RecursionError):
            return False
        return isinstance(data, dict) and data.get("format") == FORMAT

    def is_empty(self) -> bool:
        """True when the folder holds nothing, or only apfjax's lock file."""
        return all(p.name == LOCK for p in self.path.iterdir())

    def inspect(self) -> Manifest | None:
        """What a sweep finds before it writes: the manifest of the apfjax sweep there, or
        None for an empty or new folder. A folder that is not apfjax's is refused."""
        out = self.path
        if out.exists() and not out.is_dir():
            raise InputError("exists and is not a folder", source=str(out), field="out")
        if not out.exists() or self.is_empty():
            return None
        for name in FOLDERS:  # never write, nor remove, through a link to somewhere else
            sub = out / name
            if sub.is_symlink() or (sub.exists() and not sub.is_dir()):
                raise InputError(f"{name} is a symbolic link or not a folder; apfjax writes only into folders it made",
                                 source=str(out), field="out")
        manifest = self.read()
        if manifest is None:
            raise InputError("is not empty and holds no apfjax sweep; choose another out folder", source=str(out), field="out")
        return manifest

    def finished(self, *, unlocked: bool = True) -> Manifest:
        """The manifest of the finished sweep here, for a command that reads it (report,
        compare, export); InputError otherwise (with ``unlocked``: another process working
        here included), worded for a command that has no out folder."""
        if not self.path.exists():
            raise InputError("no such folder", source=str(self.path))
        if not self.path.is_dir():
            raise InputError("is not a folder", source=str(self.path))
        try:
            manifest = self.read()
            if manifest is not None and unlocked:
                self.check_unlocked()
        except InputError as exc:
            raise _for_reader(exc) from None
        if manifest is None:
            raise InputError(f"holds no {MANIFEST}, so it is not an apfjax sweep folder", source=str(self.path))
        if not manifest.complete:
            raise InputError("holds an unfinished sweep; finish it first (apfjax sweep SWEEP.toml --out DIR --resume)",
                             source=str(self.path))
        return manifest

    def verified(self, manifest: Manifest, name: str) -> Path:
        """``path/name``, a finished sweep's file, which must exist and match the SHA-256
        ``manifest`` records for it. InputError naming the file otherwise."""
        path = self.path / name
        if not path.is_file():
            raise InputError("is missing (a finished apfjax sweep folder holds it)", source=str(path))
        recorded = manifest.recorded_sha256(name)
        if recorded and sha256_file(path) != recorded:
            raise InputError("changed since the sweep wrote it (its SHA-256 is not the one in manifest.json); run the sweep "
                             "again (apfjax sweep SWEEP.toml --out DIR --resume writes it anew)", source=str(path))
        return path

    def intact(self, manifest: Manifest, name: str) -> bool:
        """Whether ``name`` exists and matches the SHA-256 the manifest records (False when
        none is recorded)."""
        recorded = manifest.recorded_sha256(name)
        path = self.path / name
        return bool(recorded) and path.is_file() and sha256_file(path) == recorded

    def verify_chunk(self, entry: ChunkEntry) -> bytes | None:
        """The bytes of ``entry``'s chunk file if their SHA-256 is the recorded one."""
        try:
            data = (self.path / entry.file).read_bytes()
        except OSError:
            return None
        return data if sha256_bytes(data) == entry.sha256 else None

    def through_folders(self, name: str) -> bool:
        """Whether listed file ``name`` lies in the folder through real folders (no link on the way)."""
        where = self.path
        for part in name.split("/")[:-1]:
            where = where / part
            if where.is_symlink() or not where.is_dir():
                return False
        return True

    def check_listed(self, manifest: Manifest, name: str, advice: str) -> None:
        """InputError when ``path/name`` exists and ``manifest`` does not list it: a file
        apfjax did not write, which it never replaces (``advice``: what the user can do)."""
        path = self.path / name
        if (path.exists() or path.is_symlink()) and name not in manifest.files:
            raise InputError(f"is not a file apfjax wrote (the folder's manifest.json does not list it), so it is not replaced; "
                             f"{advice}", source=str(path))

    def check_unlocked(self) -> None:
        """The InputError :meth:`lock` would raise when another process holds the lock,
        found without taking it or writing anything (a shared lock on the lock file,
        dropped at once); nothing when there is no lock file."""
        import fcntl

        try:
            fd = os.open(self.path / LOCK, os.O_RDONLY)
        except OSError:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise self._in_use(fd) from None
        except OSError:
            pass
        finally:
            os.close(fd)

    # ------------------------------------------------------------------ holding

    @property
    def held(self) -> bool:
        return self._fd is not None

    def lock(self) -> RunFolder:
        """Take the folder's exclusive lock (``.apfjax.lock``, which holds the PID) for this
        process; it is released by :meth:`release`, at the end of a ``with`` block, or when
        the process ends, however it ends. Another process holding it: InputError at once."""
        import fcntl

        if self._fd is not None:
            return self
        path = self.path / LOCK
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise OutputError(path, exc, action="cannot create the lock file") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            error = self._in_use(fd)
            os.close(fd)
            raise error from None
        except OSError as exc:
            os.close(fd)
            raise OutputError(path, exc, action="cannot lock") from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:
            pass  # the PID is informative only; the lock holds without it
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock
            self._fd = None

    def __enter__(self) -> RunFolder:
        return self.lock()

    def __exit__(self, *exc) -> bool:
        self.release()
        return False

    def _in_use(self, fd: int) -> InputError:
        holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        holder = holder if holder.isdigit() else "unknown"
        return InputError(f"is in use by another apfjax process (PID {holder}); wait for it to finish or stop it",
                          source=str(self.path), field="out")

    # ------------------------------------------------------------------ writing (under the lock)

    def _need_lock(self) -> None:
        if self._fd is None:
            raise RuntimeError(f"{self!r} is written only while this process holds its lock")

    def save(self, manifest: Manifest) -> Manifest:
        """Write ``manifest`` as the folder's manifest.json (atomically); returns it."""
        self._need_lock()
        with atomic_write(self.manifest_path) as tmp:
            tmp.write_text(json.dumps(manifest.to_json(), indent=1) + "\n")
        return manifest

    def remove_owned(self, manifest: Manifest) -> int:
        """Remove the files ``manifest`` lists (and stale temporaries of them, which only
        apfjax names so), then the folders apfjax made and the folders of the listed files
        (``compare/restore/``, deepest first) if they are left empty. Files apfjax did not
        write are never touched, nor anything reached through a link. Returns the number
        of files removed; the manifest stays, so the folder stays apfjax's."""
        self._need_lock()
        removed = 0
        names = [n for n in manifest.owned_files() if n not in (MANIFEST, LOCK) and self.through_folders(n)]
        by_folder: dict[Path, set[str]] = {}
        for name in names:
            path = self.path / name
            by_folder.setdefault(path.parent, set()).add(path.name)
            if path.is_file() and not path.is_symlink():
                _unlink(path)
                removed += 1
        _remove_temporaries(by_folder)
        parents = {"/".join(parts[:i]) for parts in (n.split("/") for n in names) for i in range(1, len(parts))}
        for name in [*sorted(parents, key=lambda p: -p.count("/")), *FOLDERS]:
            with contextlib.suppress(OSError):
                (self.path / name).rmdir()  # only if empty
        return removed

    def remove_stale_temporaries(self, manifest: Manifest) -> int:
        """Remove the temporaries of the files ``manifest`` lists that a process killed
        while writing them left (only apfjax names files so; the lock is held, so no other
        apfjax process is writing them). Returns how many were removed."""
        self._need_lock()
        by_folder: dict[Path, set[str]] = {}
        for name in manifest.owned_files():
            if name not in (MANIFEST, LOCK) and self.through_folders(name):
                by_folder.setdefault((self.path / name).parent, set()).add((self.path / name).name)
        by_folder.setdefault(self.path, set()).add(MANIFEST)
        return _remove_temporaries(by_folder)

    def remove_file(self, name: str) -> None:
        """Remove listed file ``name`` (a plain file reached through real folders only)."""
        self._need_lock()
        path = self.path / name
        if self.through_folders(name) and path.is_file() and not path.is_symlink():
            _unlink(path)


def owning_run_folder(path) -> tuple[RunFolder, str] | None:
    """(the apfjax run folder that ``path`` is in or is, ``path`` relative to it in POSIX
    form, "" for the folder itself), or None when it is in none."""
    path = Path(os.path.abspath(path))
    for folder in (path, *path.parents):
        if RunFolder(folder).claims():
            rel = path.relative_to(folder).as_posix()
            return RunFolder(folder), "" if rel == "." else rel
    return None


def _for_reader(exc: InputError) -> InputError:
    """A refusal worded for ``apfjax sweep`` (advice about its out folder) as one for a
    command that reads the folder and has no out folder."""
    head, _, tail = exc.detail.rpartition("; ")
    detail = head if head and "out folder" in tail else exc.detail
    return InputError(detail, source=exc.source)


def _remove_temporaries(by_folder: dict) -> int:
    """Remove the temporaries of the files ``by_folder`` ({folder: {file names}}) names."""
    n = 0
    for folder, finals in by_folder.items():
        if not folder.is_dir() or folder.is_symlink():
            continue
        for entry in folder.iterdir():
            if entry.is_file() and not entry.is_symlink() and temporary_target(entry.name) in finals:
                _unlink(entry)
                n += 1
    return n


def _unlink(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError as exc:
        raise OutputError(path, exc, action="cannot remove") from None
