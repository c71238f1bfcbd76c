"""The persistent compilation cache: compiled programs kept on disk, so that a second
process (a second ``apfjax sweep``, a script that calls :func:`enable_compilation_cache`)
loads them instead of compiling them again.

It is JAX's own cache (``jax_compilation_cache_dir``), and beside it the sweep's kernels as
compiled executables, in a folder of the user's cache directory (``platformdirs``:
``$XDG_CACHE_HOME/apfjax/compile`` or ``~/.cache/apfjax/compile`` on Linux), one subfolder
per JAX version and processor (a program compiled for one CPU's instruction set must not
run on another that shares the folder). Every program is
kept, whatever its compile time; the folder is bounded (least recently used entries go
first), and JAX then guards every read and write with a file lock, so concurrent
processes share it safely. A cache entry is machine code that this process runs: the
folder must belong to the user and be writable by nobody else, or it is not used.

Every entry is checked against the name it is read by, so that one swapped, moved or
damaged (two executables exchanged, a truncated file) is compiled again and replaced, with
one line on standard error for the process, instead of a program that fails or computes
something else: a kept executable carries the SHA-256 of its name and bytes; a JAX entry
``KEY-cache`` has it in ``KEY-check`` beside it, written when this module's reader
(:class:`_CheckedCache`, put in JAX's place once JAX is imported and the cache on) writes
the entry and verified on every read. A process that imports JAX after
:func:`enable_compilation_cache` reads and writes JAX's entries through JAX's own reader
until :func:`listen` (the sweep's kernel calls it; a rollout from Python may never): the
checks of the entries it wrote are written at its exit, and for it the folder is scanned
when the cache is enabled: an entry whose file is not the one its check was written for
(another inode, size or change time: cheap to see) is hashed, and removed when it does
not match.

``APFJAX_COMPILE_CACHE`` in the environment: ``off`` (or ``0``, ``false``, ``no``)
switches it off; any other value is the root folder to use (its subfolder per JAX version
and processor holds the programs). ``APFJAX_COMPILE_CACHE_MB``: the bound of JAX's part,
in MB, at least 1 (default 2,048).
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import logging
import math
import os
import platform
import stat
import sys
import threading
import time
import warnings
from pathlib import Path

ENV = "APFJAX_COMPILE_CACHE"
ENV_SIZE = "APFJAX_COMPILE_CACHE_MB"
DEFAULT_MB = 2048
OFF_WORDS = ("off", "0", "false", "no")

_HITS = "/jax/compilation_cache/cache_hits"
_WRITES = "/jax/compilation_cache/cache_misses"  # JAX records it when it writes a new entry
_counts = {"hits": 0, "writes": 0, "replaced": 0}
_listening = False
_enabled_dir: Path | None = None
_sealing: set = set()  # the folders whose new entries get their checks at exit (_seal_fresh)


def _processor() -> str:
    """A short fingerprint of this machine's processor: its model and instruction-set flags."""
    text = platform.machine() + platform.processor()
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        text += "".join(sorted({ln.split(":", 1)[1].strip() for ln in lines if ln.startswith(("model name", "flags", "Features"))}))
    except OSError:
        pass
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _version_folder() -> str:
    """``jaxlib-VERSION-PROCESSOR``: the subfolder of a cache root that this process uses."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        jaxlib = version("jaxlib")
    except PackageNotFoundError:
        jaxlib = "unknown"
    return f"jaxlib-{jaxlib}-{_processor()}"


def default_root() -> Path:
    """The user's cache directory's ``apfjax/compile`` (platformdirs; no JAX import)."""
    import platformdirs

    return Path(platformdirs.user_cache_dir("apfjax", appauthor=False)) / "compile"


def configured_root() -> Path | None:
    """The cache root ``APFJAX_COMPILE_CACHE`` names (None when it says ``off``), else
    :func:`default_root`. Raises ValueError for a value that names no folder."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() in OFF_WORDS:
        return None
    if not value:
        return default_root()
    try:
        return Path(value).expanduser().resolve()
    except (RuntimeError, OSError) as exc:  # ~nosuchuser, a loop of links
        raise ValueError(f"{ENV}={_shown(value)!r} names no folder ({_reason(exc)})") from None


def _shown(path) -> str:
    """``path`` as a warning shows it: a very long one cut in the middle (one readable line)."""
    text = str(path)
    return text if len(text) <= 160 else f"{text[:70]}...{text[-70:]} ({len(text):,} characters)"


def _reason(exc: BaseException) -> str:
    """The reason an OSError gives, without the file name it repeats (a path may be very long)."""
    return (exc.strerror if isinstance(exc, OSError) else None) or str(exc)[:200]


def _max_mb(max_mb) -> float:
    value = os.environ.get(ENV_SIZE) if max_mb is None else max_mb
    if value is None:
        return DEFAULT_MB
    try:
        mb = float(value)
    except (TypeError, ValueError):
        mb = math.nan
    if not math.isfinite(mb) or mb < 1:
        raise ValueError(f"{ENV_SIZE} must be a number of MB, at least 1, got {value!r}")
    return mb


# A probe file's name as long as the longest this module and JAX write (``.jit_NAME-SHA256-check.tmp-PID``,
# about 110 characters): a folder whose path leaves no room for them (near PATH_MAX) is refused here, not at
# every write; 128, under eCryptfs's 143-character names.
_PROBE_CHARS = 128


def _refuse(path: Path) -> str | None:
    """Why folder ``path`` must not hold this process's cache (None when it may)."""
    try:
        info = path.stat()
    except OSError as exc:
        return f"cannot read it ({_reason(exc)})"
    if not stat.S_ISDIR(info.st_mode):
        return "it is not a folder"
    if hasattr(os, "getuid") and info.st_uid != os.getuid():
        return "it belongs to another user"
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return "others may write to it (a cache entry is code this process runs; chmod go-w it)"
    try:  # a folder the system will not let us write to (a read-only mount, /sys, no room in the path)
        probe = path / f".apfjax-probe-{os.getpid()}-".ljust(_PROBE_CHARS, "x")
        with open(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "wb") as fh:
            fh.write(b"0")
        probe.unlink()
    except OSError as exc:
        return f"cannot write to it ({_reason(exc)})"
    return None


def make_private_folder(root: Path, folder: Path) -> str | None:
    """Make ``folder`` (inside cache root ``root``) for this user alone (0700), unless
    either is refused (:func:`_refuse`; the root before anything is made in it). Returns
    why it is refused (naming the folder), or None when it can be used. Any path the
    system cannot use (too long, a loop of links, inside a file) is refused so, never raised."""
    try:
        for where in (root, folder):
            if where.exists() and not where.is_dir():
                return f"{_shown(where)}: it is not a folder"
        if root.exists() and (why := _refuse(root)):  # before anything is made in it
            return f"{_shown(root)}: {why}"
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    except (OSError, ValueError) as exc:  # ValueError: a NUL in a path given from Python
        return f"cannot make {_shown(folder)} ({_reason(exc)})"
    for where in (root, folder):
        why = _refuse(where)
        if why:
            return f"{_shown(where)}: {why}"
    return None


def listen() -> None:
    """Count this process's cache hits and writes (:func:`counts`), and read JAX's entries
    through :class:`_CheckedCache`; imports JAX. The sweep's kernel calls it when it
    starts; idempotent."""
    global _listening
    import jax

    if not _listening:
        def count(event: str, **_):
            if event == _HITS:
                _counts["hits"] += 1
            elif event == _WRITES:
                _counts["writes"] += 1

        jax.monitoring.register_event_listener(count)
        _listening = True
    if _enabled_dir is not None:
        _attach(_enabled_dir)


# Entries that do not belong to their names. One line says so, the first time in a process:
# every such entry is compiled again and replaced, so a later process finds none.
_log = logging.getLogger(__name__)  # unconfigured, Python's last-resort handler prints the bare line
_warned = threading.Event()


def _misplaced(folder: Path) -> None:
    _counts["replaced"] += 1
    if not _warned.is_set():
        _warned.set()
        _log.warning("apfjax: the compile cache in %s held entries that do not belong to their names (swapped, "
                     "moved or damaged); they are compiled again and replaced", _shown(folder))


_CACHE, _ATIME, _CHECK = "-cache", "-atime", "-check"  # JAX's two suffixes (jax._src.lru_cache), and ours


def _digest(kind: bytes, name: str, data: bytes) -> bytes:
    """SHA-256 of an entry's bytes keyed by the name it is stored under: an entry moved to
    another name (two swapped) no longer matches."""
    return hashlib.sha256(kind + b"\0" + name.encode() + b"\0" + data).digest()


def _check_line(key: str, value: bytes, info: os.stat_result) -> str:
    """What ``KEY-check`` holds: the digest of ``KEY-cache``, and the identity of the file it
    was computed from (inode, size, modification and change times), so that a scan sees
    without reading it whether the file is still that one."""
    return f"{_digest(b'jax', key, value).hex()} {info.st_ino} {info.st_size} {info.st_mtime_ns} {info.st_ctime_ns}\n"


def _write_check(folder: Path, key: str, value: bytes) -> None:
    """Write ``KEY-check`` (under the folder's lock, which also keeps this process's threads apart)."""
    path = folder / f"{key}{_CHECK}"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        line = _check_line(key, value, (folder / f"{key}{_CACHE}").stat())
        with open(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), "w") as fh:
            fh.write(line)
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)


def _read_check(folder: Path, key: str) -> list[str] | None:
    try:
        fields = (folder / f"{key}{_CHECK}").read_text().split()
    except (OSError, UnicodeDecodeError):
        return None
    return fields if len(fields) == 5 else []


def _remove_entry(folder: Path, key: str) -> None:
    for suffix in (_CACHE, _ATIME, _CHECK):
        with contextlib.suppress(OSError):
            (folder / f"{key}{suffix}").unlink(missing_ok=True)


def _entry_lock(folder: Path):
    """JAX's lock of the folder (``.lockfile``, the one its LRU cache takes; timing out, it
    raises ``filelock.Timeout``, an OSError)."""
    import filelock

    return filelock.FileLock(folder / ".lockfile", timeout=10)


def _scan(folder: Path) -> None:
    """Remove every JAX entry of ``folder`` whose file is no longer the one its check was
    written for and whose bytes do not match it (a swap changes the inode at both names,
    a rewrite the change time; such a file is hashed, one that matches gets its check
    renewed), and every check left by an entry JAX evicted. Costs a ``stat`` per entry.
    When the lock cannot be had (another process holds it for 10 s) nothing is scanned."""
    with contextlib.suppress(OSError), _entry_lock(folder):
        for check in folder.glob(f"*{_CHECK}"):
            key = check.name[: -len(_CHECK)]
            cache = folder / f"{key}{_CACHE}"
            try:
                info = cache.stat()
                fields = _read_check(folder, key)
                if fields and fields[1:] == [str(info.st_ino), str(info.st_size), str(info.st_mtime_ns), str(info.st_ctime_ns)]:
                    continue
                value = cache.read_bytes()
            except FileNotFoundError:  # evicted by JAX, which knows nothing of checks
                _remove_entry(folder, key)
                continue
            except OSError:  # unreadable now: JAX's reader fails on it as it would
                continue
            if fields and fields[0] == _digest(b"jax", key, value).hex():
                _write_check(folder, key, value)
            else:
                _remove_entry(folder, key)
                _misplaced(folder)


def _seal_fresh(folder: Path, since_ns: int) -> None:
    """Write the check of every JAX entry of ``folder`` that has none and was written since
    ``since_ns`` (by JAX's own reader, in this process before :func:`_attach` or without
    it, or by a process beside it): at exit, so that the next process can tell when one
    was swapped, moved or damaged. An entry older than that is left unchecked; a checked
    reader replaces it."""
    if "jax" not in sys.modules:  # nothing compiled
        return
    with contextlib.suppress(OSError), _entry_lock(folder):
        for cache in folder.glob(f"*{_CACHE}"):
            key = cache.name[: -len(_CACHE)]
            with contextlib.suppress(OSError):
                if not (folder / f"{key}{_CHECK}").exists() and cache.stat().st_ctime_ns >= since_ns:
                    _write_check(folder, key, cache.read_bytes())


def _attach(folder: Path) -> None:
    """Put :class:`_CheckedCache` in the place of JAX's persistent cache (JAX's private
    ``jax._src.compilation_cache._cache``; left as it is where that is not found)."""
    try:
        from jax._src import compilation_cache as jax_cache
        from jax._src import config
        from jax._src.lru_cache import LRUCache

        with jax_cache._cache_initialized_mutex:
            current = jax_cache._cache
            if isinstance(current, _CheckedCache) and current.folder == folder:
                return
            base = LRUCache(str(folder), max_size=config.compilation_cache_max_size.value)
            jax_cache._cache = _CheckedCache(base, folder)
            jax_cache._cache_initialized = True
    except (ImportError, AttributeError, RuntimeError, OSError):
        pass


class _CheckedCache:
    """JAX's LRU cache of ``folder`` (``base``), each entry written with its check and
    verified against it when read: one that does not match, or has none (written by JAX's
    own reader), is removed, and JAX compiles the program again and writes it anew. It
    has what JAX asks of its cache (``jax._src.compilation_cache_interface``: ``get``,
    ``put``, ``_path``)."""

    def __init__(self, base, folder: Path):
        self._base, self.folder, self._path = base, folder, base._path
        self._lock = base.lock if getattr(base, "eviction_enabled", False) else contextlib.nullcontext()

    def get(self, key: str) -> bytes | None:
        try:
            with self._lock:  # reentrant: the base takes it again
                value = self._base.get(key)
                if value is None:
                    return None
                fields = _read_check(self.folder, key)
                if fields and fields[0] == _digest(b"jax", key, value).hex():
                    return value
                _remove_entry(self.folder, key)
        except Exception:  # noqa: BLE001 (the lock timed out, the folder went: compiled in this process)
            return None
        if fields is not None:  # a check that does not match (none: an unchecked entry, replaced quietly)
            _misplaced(self.folder)
        return None

    def put(self, key: str, value: bytes) -> None:
        with contextlib.suppress(Exception), self._lock:
            cache = self.folder / f"{key}{_CACHE}"
            if cache.exists():  # another process wrote it since our read
                fields = _read_check(self.folder, key)
                if fields and fields[0] == _digest(b"jax", key, cache.read_bytes()).hex():
                    return
                _remove_entry(self.folder, key)
            self._base.put(key, value)
            if cache.exists():  # not when JAX refused it (larger than the bound)
                _write_check(self.folder, key, value)


def _settings(folder: Path, max_mb: float) -> dict:
    return {
        "jax_compilation_cache_dir": str(folder),
        "jax_persistent_cache_min_compile_time_secs": 0.0,  # every program, however quick to compile
        "jax_persistent_cache_min_entry_size_bytes": -1,  # and however small
        "jax_compilation_cache_max_size": int(max_mb * 2**20),  # bounded: JAX evicts, under a file lock
    }


def enable_compilation_cache(path: str | os.PathLike | None = None, *, max_mb: float | None = None) -> Path | None:
    """Keep compiled programs under the cache root ``path`` (default
    :func:`configured_root`), in its subfolder for this JAX version and processor, and
    load them from there in later processes. Returns the folder in use, or None when the
    cache is off: ``APFJAX_COMPILE_CACHE=off``, or a folder refused (one that is not a
    folder, belongs to someone else, others may write to, or cannot be written: a warning
    says why, and a cache this process had on is switched off). ``max_mb``: the bound of
    JAX's part (default ``APFJAX_COMPILE_CACHE_MB`` or 2,048).

    Before JAX is imported this sets JAX's own ``JAX_COMPILATION_CACHE_DIR`` (and the
    other cache settings) in this process's environment, which JAX reads when it is
    imported, so calling it costs no JAX start-up; child processes inherit it. After,
    it sets JAX's configuration, for the programs compiled from then on, and reads JAX's
    entries through :class:`_CheckedCache` (before, :func:`listen` does). Either way the
    folder's JAX entries are scanned first (:func:`_scan`)."""
    global _enabled_dir

    def off(why: str) -> None:
        warnings.warn(f"apfjax: the compile cache is off: {why}", stacklevel=3)
        disable_compilation_cache()

    try:
        root = Path(path).expanduser().resolve() if path is not None else configured_root()
        mb = _max_mb(max_mb)
    except (ValueError, RuntimeError, OSError) as exc:
        return off(str(exc))
    if root is None:
        return None
    folder = root / _version_folder()
    why = make_private_folder(root, folder)
    if why:
        return off(why)
    settings = _settings(folder, mb)
    _scan(folder)
    if folder not in _sealing:
        _sealing.add(folder)  # a second of margin: a file's times come from a coarser clock
        atexit.register(_seal_fresh, folder, time.time_ns() - 10**9)
    if "jax" not in sys.modules:
        for name, value in settings.items():
            os.environ[name.upper()] = str(value)
        _enabled_dir = folder
    else:
        import jax

        try:  # JAX fixes its cache at the first compile: start it again on this folder
            from jax._src import compilation_cache as jax_cache

            jax_cache.reset_cache()
        except (ImportError, AttributeError):
            pass
        for name, value in settings.items():
            jax.config.update(name, value)
        _enabled_dir = folder
        _attach(folder)
    return folder


def disable_compilation_cache() -> None:
    """Stop using the persistent cache in this process (programs compiled from now on)."""
    global _enabled_dir
    if _enabled_dir is None:
        return
    for name in _settings(_enabled_dir, DEFAULT_MB):
        os.environ.pop(name.upper(), None)
    _enabled_dir = None
    if "jax" in sys.modules:
        import jax
        from jax._src import compilation_cache as jax_cache

        jax.config.update("jax_compilation_cache_dir", None)
        jax_cache.reset_cache()


def enabled_dir() -> Path | None:
    """The folder in use, None when the cache is off in this process."""
    return _enabled_dir


def counts() -> dict:
    """{"hits": programs loaded from the cache (by JAX, or as kept executables), "writes":
    programs compiled and written to it, "replaced": entries found not to belong to their
    names and removed} in this process so far (all 0 while it is off)."""
    return dict(_counts)


EXECUTABLES_MB = 256  # the compiled executables apfjax keeps itself (below), least recently used removed first
_source_hash: str | None = None


def _apfjax_source() -> str:
    """SHA-256 of every Python file of the installed apfjax package: a program is traced
    from them, so a kept executable is used only by the code that compiled it."""
    global _source_hash
    if _source_hash is None:
        h = hashlib.sha256()
        root = Path(__file__).resolve().parent
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
        _source_hash = h.hexdigest()
    return _source_hash


def _executable_path(key) -> Path | None:
    if _enabled_dir is None:
        return None
    from importlib.metadata import version

    import jax

    devices = [(d.platform, d.device_kind, d.id) for d in jax.devices()]
    text = repr((_apfjax_source(), jax.__version__, version("jaxlib"), devices, bool(jax.config.jax_enable_x64), key))
    return _enabled_dir / f"apfjax-executable-{hashlib.sha256(text.encode()).hexdigest()}.bin"


def load_executable(key, args):
    """The compiled program kept for ``key`` (a repr-able description of the program
    and its arguments ``args``, whose shapes, dtypes and structure join the key), or
    None. A program loaded so skips tracing, lowering and compiling altogether (the
    sweep's kernels take about 0.5 s to trace and lower here, 0.06 s to load)."""
    path = _executable_path((key, _signature(args)))
    if path is None or not path.is_file():
        return None
    import pickle
    import zlib

    from jax.experimental import serialize_executable

    try:
        data = path.read_bytes()
    except OSError:
        return None
    payload = _opened(path.name, data)
    if payload is None:  # another program's (swapped, moved) or damaged: never unpickled
        with contextlib.suppress(OSError):
            path.unlink()
        _misplaced(path.parent)
        return None
    try:
        blob, in_tree, out_tree = pickle.loads(zlib.decompress(payload))
        compiled = serialize_executable.deserialize_and_load(blob, in_tree, out_tree)
    except Exception:  # noqa: BLE001 (a foreign entry, one this JAX cannot load: compiled again, and replaced)
        with contextlib.suppress(OSError):
            path.unlink()
        return None
    with contextlib.suppress(OSError):
        os.utime(path)  # recently used
    _counts["hits"] += 1
    return compiled


def has_executable(key, args) -> bool:
    """Whether a compiled program is kept for ``key`` and ``args`` (as :func:`load_executable`
    would find it; it may still fail to load)."""
    path = _executable_path((key, _signature(args)))
    return path is not None and path.is_file()


def forget_executable(key, args) -> None:
    """Remove the kept executable of ``key`` and ``args`` (one that failed to run)."""
    path = _executable_path((key, _signature(args)))
    if path is not None:
        with contextlib.suppress(OSError):
            path.unlink(missing_ok=True)


def store_executable(key, args, compiled) -> None:
    """Keep ``compiled`` for :func:`load_executable` (best effort: a failure is ignored)."""
    path = _executable_path((key, _signature(args)))
    if path is None:
        return
    import pickle
    import zlib

    from jax.experimental import serialize_executable

    try:
        data = _sealed(path.name, zlib.compress(pickle.dumps(serialize_executable.serialize(compiled)), 1))
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        with open(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
        _evict(EXECUTABLES_MB * 2**20)
    except Exception:  # noqa: BLE001
        with contextlib.suppress(OSError, UnboundLocalError):
            tmp.unlink(missing_ok=True)


_SEAL = b"apfjax-executable-1\n"  # then the digest of the file's name and payload, then the payload


def _sealed(name: str, payload: bytes) -> bytes:
    """A kept executable's file ``name``'s bytes: ``payload`` with the digest that ties it to ``name``."""
    return _SEAL + _digest(b"executable", name, payload) + payload


def _opened(name: str, data: bytes) -> bytes | None:
    """The payload of file ``name``'s bytes ``data``, None when they were not sealed for ``name``."""
    head = len(_SEAL) + hashlib.sha256().digest_size
    payload = data[head:]
    if data[: len(_SEAL)] != _SEAL or data[len(_SEAL): head] != _digest(b"executable", name, payload):
        return None
    return payload


def _signature(args) -> str:
    import jax

    leaves, tree = jax.tree.flatten(args)
    return repr((str(tree), [(getattr(x, "shape", ()), str(getattr(x, "dtype", type(x)))) for x in leaves]))


def _evict(limit: int) -> None:
    entries = sorted(_enabled_dir.glob("apfjax-executable-*.bin"), key=lambda p: p.stat().st_mtime)
    total = sum(p.stat().st_size for p in entries)
    while entries and total > limit:
        oldest = entries.pop(0)
        total -= oldest.stat().st_size
        with contextlib.suppress(OSError):
            oldest.unlink()
