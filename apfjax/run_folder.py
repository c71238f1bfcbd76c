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
import errno
import json
import os
import re
import stat
from pathlib import Path

from apfjax.errors import InputError, OutputError
from apfjax.files import VerifiedFile, atomic_write, read_regular, sha256_bytes, temporary_target
from apfjax.manifest import CHUNK_PATTERN, FILE, FORMAT, ChunkEntry, Manifest

MANIFEST = FILE
LOCK = ".apfjax.lock"
FOLDERS = ("chunks", "heatmaps")  # folders apfjax makes; removed by --force only when empty
_PID = re.compile(r"(\d{1,20}\n?)?")  # what apfjax writes into its lock file: its PID, or nothing yet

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
            raw = read_regular(self.manifest_path)
        except (FileNotFoundError, NotADirectoryError):
            return None
        except OSError as exc:
            raise InputError(f"cannot be read ({exc.strerror or exc})", source=str(self.manifest_path)) from None
        return Manifest.from_bytes(raw, self.manifest_path)

    def claims(self) -> bool:
        """Whether the folder holds a manifest that says it is apfjax's (damaged or not)."""
        try:
            data = json.loads(read_regular(self.manifest_path).decode("utf-8"))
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

    def verified(self, manifest: Manifest, name: str) -> VerifiedFile:
        """The bytes of ``path/name``, a finished sweep's file, which must exist and match
        the SHA-256 ``manifest`` records for it (read once: what is parsed is what was
        checked). A file of a complete manifest without a recorded checksum is damaged,
        not trusted. InputError naming the file otherwise."""
        path = self.path / name
        recorded = manifest.recorded_sha256(name)
        if not recorded:
            raise InputError(f"is damaged (no SHA-256 recorded for {name}, so it cannot be verified); run the sweep again "
                             "(apfjax sweep SWEEP.toml --out DIR --force)", source=str(self.manifest_path))
        try:
            data = read_regular(path) if self.through_folders(name) else None
        except FileNotFoundError:
            data = None
        except OSError as exc:
            raise InputError(f"cannot be read ({exc.strerror or exc})", source=str(path)) from None
        if data is None:
            raise InputError("is missing (a finished apfjax sweep folder holds it)", source=str(path))
        if sha256_bytes(data) != recorded:
            raise InputError("changed since the sweep wrote it (its SHA-256 is not the one in manifest.json); run the sweep "
                             "again (apfjax sweep SWEEP.toml --out DIR --resume writes it anew)", source=str(path))
        return VerifiedFile(path, data)

    def intact(self, manifest: Manifest, name: str) -> bool:
        """Whether ``name`` exists and matches the SHA-256 the manifest records (False when
        none is recorded)."""
        recorded = manifest.recorded_sha256(name)
        if not recorded or not self.through_folders(name):
            return False
        try:
            return sha256_bytes(read_regular(self.path / name)) == recorded
        except OSError:
            return False

    def verify_chunk(self, entry: ChunkEntry) -> bytes | None:
        """The bytes of ``entry``'s chunk file if their SHA-256 is the recorded one."""
        if not self.through_folders(entry.file):
            return None
        try:
            data = read_regular(self.path / entry.file)
        except OSError:
            return None
        return data if sha256_bytes(data) == entry.sha256 else None

    def confirm_same(self, read: Manifest, command: str) -> Manifest:
        """The manifest on disk now (this process holding the lock), when it is still that
        of the sweep ``read`` was (the same fingerprint, start and results checksum): a
        command that read the folder without the lock writes into it only then.
        InputError ("changed while apfjax COMMAND ran") otherwise."""
        self._need_lock()
        try:
            now = self.read()
        except InputError:
            now = None
        if now is None or not now.complete or now.identity != read.identity:
            raise InputError(f"changed while apfjax {command} ran (another sweep was run into it); run apfjax {command} again",
                             source=str(self.path))
        return now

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
        dropped at once); nothing when there is no lock file. Anything but a regular file
        at the lock's name (a link, a FIFO, a folder) is refused, never opened through nor
        waited on."""
        import fcntl

        path = self.path / LOCK
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
        except FileNotFoundError:
            return
        except OSError as exc:
            if exc.errno in (errno.ELOOP, errno.EISDIR, errno.ENXIO):
                raise self._not_a_lock(path) from None
            return
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise self._not_a_lock(path)
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise self._in_use(fd) from None
        except InputError:
            raise
        except OSError:
            pass
        finally:
            os.close(fd)

    def owned_files(self, manifest: Manifest) -> list[str]:
        """Every file ``manifest`` claims that may be here: its ``files``, and the chunk
        files found in ``chunks/`` (listed, not enumerated: a damaged ``chunks.total``
        cannot make this slow)."""
        chunks = self.path / "chunks"
        found = []
        if chunks.is_dir() and not chunks.is_symlink():
            try:
                found = sorted(f"chunks/{e.name}" for e in os.scandir(chunks) if manifest.owns(f"chunks/{e.name}"))
            except OSError:
                found = []
        return list(dict.fromkeys([*manifest.files, *found]))

    # ------------------------------------------------------------------ holding

    @property
    def held(self) -> bool:
        return self._fd is not None

    def lock(self) -> RunFolder:
        """Take the folder's exclusive lock (``.apfjax.lock``, which holds the PID) for this
        process; it is released by :meth:`release`, at the end of a ``with`` block, or when
        the process ends, however it ends. Another process holding it: InputError at once.

        The lock file is opened without following a link and without blocking, and must be
        a regular file of one name (not a hard link to a file elsewhere) that apfjax made:
        empty or holding a PID. Anything else is refused and left as it is: apfjax never
        truncates a file it did not create."""
        import fcntl

        if self._fd is not None:
            return self
        path = self.path / LOCK
        flags = os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        try:
            try:
                fd, made = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o644), True
            except FileExistsError:
                fd, made = os.open(path, flags), False
        except OSError as exc:
            if exc.errno in (errno.ELOOP, errno.EISDIR, errno.ENXIO, errno.EEXIST):
                raise self._not_a_lock(path) from None
            raise OutputError(path, exc, action="cannot create the lock file") from None
        try:
            info = os.fstat(fd)
            if not made and (not stat.S_ISREG(info.st_mode) or info.st_nlink != 1
                             or not _PID.fullmatch(os.pread(fd, 64, 0).decode("ascii", "replace"))):
                raise self._not_a_lock(path)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            error = self._in_use(fd)
            os.close(fd)
            raise error from None
        except InputError:
            os.close(fd)
            raise
        except OSError as exc:
            os.close(fd)
            raise OutputError(path, exc, action="cannot lock") from None
        try:
            os.ftruncate(fd, 0)  # a file apfjax made (checked above): its own PID only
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
        return InputError(f"is in use by another apfjax process (PID {holder}); wait for it to finish or stop it, then run "
                          "the command again", source=str(self.path), field="out")

    def _not_a_lock(self, path: Path) -> InputError:
        return InputError(f"{LOCK} there is not apfjax's lock file (a link, a folder, a pipe, a hard link or a file of other "
                          "content); apfjax neither opens nor changes it: move it away, then run the command again",
                          source=str(self.path), field=LOCK)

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
        names = [n for n in self.owned_files(manifest) if n not in (MANIFEST, LOCK) and self.through_folders(n)]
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
        for name in self.owned_files(manifest):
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
