"""The run folder: whose it is, who holds it, and what apfjax wrote there.

A folder is apfjax's only when its ``manifest.json`` says so: a JSON object with
``"format": "apfjax-sweep"`` and a ``format_version`` this apfjax reads, whose fields
pass :func:`validate_manifest`. The manifest lists every file apfjax writes there
*before* writing it (``files``, and the chunk files by their pattern and count), so
``--force`` removes exactly those and never a file apfjax did not write. Each finished
chunk is recorded with its SHA-256, row count and grid / scenario range, and verified
whenever it is read back.

One process at a time: :class:`FolderLock` holds an exclusive ``fcntl.flock`` on
``.apfjax.lock`` for the whole run; a second process is refused with the holder's PID.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from pathlib import Path

from apfjax.errors import InputError, OutputError, short
from apfjax.files import atomic_write, sha256_bytes, temporary_target

FORMAT = "apfjax-sweep"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
LOCK = ".apfjax.lock"
CHUNK_PATTERN = "chunks/chunk-{index:06d}.parquet"
FOLDERS = ("chunks", "heatmaps")  # folders apfjax makes; removed by --force only when empty
_SHA = re.compile(r"[0-9a-f]{64}")


def chunk_file(index: int) -> str:
    return CHUNK_PATTERN.format(index=index)


# ----------------------------------------------------------------------------- manifest


def _damaged(out: Path, field: str, why: str) -> InputError:
    return InputError(f"is damaged ({field}: {why}); apfjax will not guess which files are its own: "
                      "remove the folder yourself or choose another out folder", source=str(out / MANIFEST))


def _int(value, lo: int = 0, hi: int | None = None) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= lo and (hi is None or value <= hi)


def _safe_relative(name) -> bool:
    """A path inside the folder: relative, no ``..``, no empty part."""
    if not isinstance(name, str) or not name or name.startswith("/") or "\\" in name or "\x00" in name:
        return False
    return all(part not in ("", ".", "..") for part in name.split("/"))


def validate_manifest(data, out: Path) -> dict:
    """``data`` (parsed manifest.json) if it is a valid apfjax manifest of this format.

    Raises InputError: *not an apfjax folder* when the format marker is missing, *damaged*
    (naming the field) when a field apfjax relies on is wrong.
    """
    source = str(out / MANIFEST)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError("is not an apfjax sweep manifest, so the folder is not apfjax's; choose another out folder",
                         source=source)
    version = data.get("format_version")
    if not _int(version, 1):
        raise _damaged(out, "format_version", f"must be a positive integer, got {short(version)}")
    if version > FORMAT_VERSION:
        raise InputError(f"was written by a newer apfjax (format {version}; this one reads {FORMAT_VERSION})", source=source)
    for key, kind in (("fingerprint", str), ("complete", bool), ("dtype", str), ("files", list), ("chunks", dict)):
        if not isinstance(data.get(key), kind):
            raise _damaged(out, key, "missing" if key not in data else f"must be a {kind.__name__}")
    for i, name in enumerate(data["files"]):
        if not _safe_relative(name):
            raise _damaged(out, f"files[{i}]", f"not a path inside the folder: {short(name)}")
    chunks = data["chunks"]
    if not _int(chunks.get("total"), 0) or not _int(chunks.get("chunk_size"), 1):
        raise _damaged(out, "chunks", "needs integer 'total' >= 0 and 'chunk_size' >= 1")
    if not isinstance(data.get("sessions", []), list) or not isinstance(data.get("outputs", {}), dict):
        raise _damaged(out, "sessions", "must be a list (and outputs a table)")
    ref = data.get("reference")
    if ref is not None and not (isinstance(ref, dict) and isinstance(ref.get("sha256"), str) and _SHA.fullmatch(ref["sha256"])
                                and _int(ref.get("rows"), 0)):
        raise _damaged(out, "reference", "must be a record {sha256, rows}")
    done = chunks.get("done")
    if not isinstance(done, list):
        raise _damaged(out, "chunks.done", "must be a list of chunk records")
    seen = set()
    for i, rec in enumerate(done):
        where = f"chunks.done[{i}]"
        if not isinstance(rec, dict):
            raise _damaged(out, where, f"must be a chunk record, got {short(rec)}")
        if not _int(rec.get("index"), 0, chunks["total"] - 1) or rec["index"] in seen:
            raise _damaged(out, f"{where}.index", f"must be a new chunk index below {chunks['total']}, got {short(rec.get('index'))}")
        seen.add(rec["index"])
        if not isinstance(rec.get("sha256"), str) or not _SHA.fullmatch(rec["sha256"]):
            raise _damaged(out, f"{where}.sha256", "must be 64 hex digits")
        if not _int(rec.get("rows"), 0):
            raise _damaged(out, f"{where}.rows", "must be an integer >= 0")
        for key in ("grid", "scenarios"):
            r = rec.get(key)
            if not (isinstance(r, list) and len(r) == 2 and all(_int(v, 0) for v in r) and r[0] <= r[1]):
                raise _damaged(out, f"{where}.{key}", "must be [first, end] indices")
    return data


def read_manifest(out: Path) -> dict | None:
    """The folder's validated manifest; None when there is none. InputError when the file
    is not an apfjax manifest or is damaged."""
    path = out / MANIFEST
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror or exc})", source=str(path)) from None
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        data = None
    return validate_manifest(data, out)


def verified_output(out: Path, name: str, manifest: dict) -> Path:
    """``out/name``, a finished sweep's output, which must exist and match the SHA-256 the
    manifest records for it (``outputs``; ``reference`` for reference.parquet). InputError
    naming the file otherwise."""
    from apfjax.files import sha256_file

    path = out / name
    if not path.is_file():
        raise InputError("is missing (a finished apfjax sweep folder holds it)", source=str(path))
    recorded = (manifest.get("reference") or {}).get("sha256") if name == "reference.parquet" else (manifest.get("outputs") or {}).get(name)
    if recorded and sha256_file(path) != recorded:
        raise InputError("changed since the sweep wrote it (its SHA-256 is not the one in manifest.json); run the sweep "
                         "again (apfjax sweep SWEEP.toml --out DIR --resume writes it anew)", source=str(path))
    return path


def write_manifest(out: Path, manifest: dict) -> None:
    with atomic_write(out / MANIFEST) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")


def owned_files(manifest: dict) -> list[str]:
    """Every file the manifest claims: its ``files`` and its chunk files."""
    total = manifest["chunks"]["total"]
    return list(dict.fromkeys([*manifest["files"], *(chunk_file(i) for i in range(total))]))


def is_empty_for_us(out: Path) -> bool:
    """True when ``out`` holds nothing, or only apfjax's lock file."""
    return all(p.name == LOCK for p in out.iterdir())


def _through_folders(out: Path, name: str) -> bool:
    """Whether listed file ``name`` lies in ``out`` through real folders (no link on the way)."""
    where = out
    for part in name.split("/")[:-1]:
        where = where / part
        if where.is_symlink() or not where.is_dir():
            return False
    return True


def remove_owned(out: Path, manifest: dict) -> int:
    """Remove the files the manifest lists (and stale temporaries of them, which only
    apfjax names so), then the folders apfjax made and the folders of the listed files
    (``compare/restore/``, deepest first) if they are left empty. Files apfjax did not
    write are never touched, nor anything reached through a link. Returns the number of
    files removed."""
    removed = 0
    names = [n for n in owned_files(manifest) if n not in (MANIFEST, LOCK) and _through_folders(out, n)]
    by_folder: dict[Path, set[str]] = {}
    for name in names:
        path = out / name
        by_folder.setdefault(path.parent, set()).add(path.name)
        if path.is_file() and not path.is_symlink():
            _unlink(path)
            removed += 1
    _remove_temporaries(by_folder)
    parents = {"/".join(parts[:i]) for parts in (n.split("/") for n in names) for i in range(1, len(parts))}
    for name in [*sorted(parents, key=lambda p: -p.count("/")), *FOLDERS]:
        with contextlib.suppress(OSError):
            (out / name).rmdir()  # only if empty
    return removed  # the manifest stays until the next one replaces it: the folder stays ours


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


def remove_stale_temporaries(out: Path, manifest: dict) -> int:
    """Remove the temporaries of the files the manifest lists that a process killed while
    writing them left (only apfjax names files so; the caller holds the folder's lock, so
    no other apfjax process is writing them). Returns how many were removed."""
    by_folder: dict[Path, set[str]] = {}
    for name in owned_files(manifest):
        if name not in (MANIFEST, LOCK) and _through_folders(out, name):
            by_folder.setdefault((out / name).parent, set()).add((out / name).name)
    by_folder.setdefault(out, set()).add(MANIFEST)
    return _remove_temporaries(by_folder)


def _unlink(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError as exc:
        raise OutputError(path, exc, action="cannot remove") from None


def verify_chunk(out: Path, record: dict) -> bytes | None:
    """The bytes of the chunk file of ``record`` if their SHA-256 is the recorded one."""
    try:
        data = (out / chunk_file(record["index"])).read_bytes()
    except OSError:
        return None
    return data if sha256_bytes(data) == record["sha256"] else None


# ----------------------------------------------------------------------------- lock


def _in_use(out: Path, fd: int) -> InputError:
    """The refusal of a folder whose lock (open as ``fd``) another process holds."""
    holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    holder = holder if holder.isdigit() else "unknown"
    return InputError(f"is in use by another apfjax process (PID {holder}); wait for it to finish or stop it",
                      source=str(out), field="out")


def check_unlocked(out: Path) -> None:
    """The InputError :class:`FolderLock` would raise when another process holds
    ``out``'s lock, found without taking the lock or writing anything (a shared lock on
    the lock file, dropped at once); nothing when there is no lock file."""
    import fcntl

    try:
        fd = os.open(out / LOCK, os.O_RDONLY)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        raise _in_use(out, fd) from None
    except OSError:
        pass
    finally:
        os.close(fd)


class FolderLock:
    """An exclusive lock on run folder ``out`` for this process (``fcntl.flock`` on
    ``out/.apfjax.lock``, which holds the PID). Released when the process ends, however
    it ends; a second process is refused at once with the holder's PID."""

    def __init__(self, out: Path):
        import fcntl

        self.path = out / LOCK
        try:
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise OutputError(self.path, exc, action="cannot create the lock file") from None
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            error = _in_use(out, self.fd)
            os.close(self.fd)
            raise error from None
        except OSError as exc:
            os.close(self.fd)
            raise OutputError(self.path, exc, action="cannot lock") from None
        try:
            os.ftruncate(self.fd, 0)
            os.pwrite(self.fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:
            pass  # the PID is informative only; the lock holds without it

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing drops the flock
            self.fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()
        return False
