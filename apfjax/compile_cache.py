"""The persistent compilation cache: compiled programs kept on disk, so that a second
process (a second ``apfjax sweep``, a script that calls :func:`enable_compilation_cache`)
loads them instead of compiling them again.

It is JAX's own cache (``jax_compilation_cache_dir``) in a folder of the user's cache
directory (``platformdirs``: ``$XDG_CACHE_HOME/apfjax`` or ``~/.cache/apfjax`` on Linux),
one subfolder per JAX version and processor (a program compiled for one CPU's
instruction set must not run on another that shares the home folder). Every program is
kept, whatever its compile time; the folder is bounded (least recently used entries go
first), and JAX then guards every read and write with a file lock, so concurrent
processes share it safely. A cache entry is machine code that this process runs: the
folder must belong to the user and be writable by nobody else, or it is not used.

``APFJAX_COMPILE_CACHE`` in the environment: ``off`` (or ``0``, ``false``, ``no``)
switches it off; any other value is the folder to use. ``APFJAX_COMPILE_CACHE_MB``:
the bound, in MB (default 2,048).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import stat
import sys
import warnings
from pathlib import Path

ENV = "APFJAX_COMPILE_CACHE"
ENV_SIZE = "APFJAX_COMPILE_CACHE_MB"
DEFAULT_MB = 2048
OFF_WORDS = ("off", "0", "false", "no")

_HITS = "/jax/compilation_cache/cache_hits"
_WRITES = "/jax/compilation_cache/cache_misses"  # JAX records it when it writes a new entry
_counts = {"hits": 0, "writes": 0}
_listening = False
_enabled_dir: Path | None = None


def _processor() -> str:
    """A short fingerprint of this machine's processor: its model and instruction-set flags."""
    text = platform.machine() + platform.processor()
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        text += "".join(sorted({ln.split(":", 1)[1].strip() for ln in lines if ln.startswith(("model name", "flags", "Features"))}))
    except OSError:
        pass
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def default_dir() -> Path:
    """The cache folder this process would use: the user's cache directory's
    ``apfjax/compile/jax-VERSION-PROCESSOR`` (no JAX import)."""
    from importlib.metadata import PackageNotFoundError, version

    import platformdirs

    try:
        jaxlib = version("jaxlib")
    except PackageNotFoundError:
        jaxlib = "unknown"
    return Path(platformdirs.user_cache_dir("apfjax", appauthor=False)) / "compile" / f"jaxlib-{jaxlib}-{_processor()}"


def configured_dir() -> Path | None:
    """The folder ``APFJAX_COMPILE_CACHE`` names (None when it says ``off``), else :func:`default_dir`."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() in OFF_WORDS:
        return None
    return Path(value).expanduser() if value else default_dir()


def _refuse(path: Path) -> str | None:
    """Why ``path`` must not hold this process's cache (None when it may)."""
    try:
        info = path.stat()
    except OSError as exc:
        return f"cannot read it ({exc.strerror or exc})"
    if not stat.S_ISDIR(info.st_mode):
        return "it is not a folder"
    if hasattr(os, "getuid") and info.st_uid != os.getuid():
        return "it belongs to another user"
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return "others may write to it (a cache entry is code this process runs; chmod go-w it)"
    return None


def listen() -> None:
    """Count this process's cache hits and writes (:func:`counts`); imports JAX. The
    sweep's kernel calls it when it starts; idempotent."""
    global _listening
    if _listening:
        return
    import jax

    def count(event: str, **_):
        if event == _HITS:
            _counts["hits"] += 1
        elif event == _WRITES:
            _counts["writes"] += 1

    jax.monitoring.register_event_listener(count)
    _listening = True


def _settings(folder: Path, max_mb: float) -> dict:
    return {
        "jax_compilation_cache_dir": str(folder),
        "jax_persistent_cache_min_compile_time_secs": 0.0,  # every program, however quick to compile
        "jax_persistent_cache_min_entry_size_bytes": -1,  # and however small
        "jax_compilation_cache_max_size": int(max_mb * 2**20),  # bounded: JAX evicts, under a file lock
    }


def enable_compilation_cache(path: str | os.PathLike | None = None, *, max_mb: float | None = None) -> Path | None:
    """Keep compiled programs in ``path`` (default :func:`configured_dir`) and load them
    from there in later processes. Returns the folder, or None when the cache is off
    (``APFJAX_COMPILE_CACHE=off``) or the folder is refused (it belongs to someone else
    or others may write to it: a warning says why).

    Before JAX is imported this sets JAX's own ``JAX_COMPILATION_CACHE_DIR`` (and the
    other cache settings) in this process's environment, which JAX reads when it is
    imported, so calling it costs no JAX start-up; child processes inherit it. After,
    it sets JAX's configuration, for the programs compiled from then on."""
    global _enabled_dir
    folder = Path(path).expanduser() if path is not None else configured_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        warnings.warn(f"apfjax: the compile cache is off: cannot make {folder} ({exc.strerror or exc})", stacklevel=2)
        return None
    why = _refuse(folder)
    if why:
        warnings.warn(f"apfjax: the compile cache is off: {folder}: {why}", stacklevel=2)
        return None
    if max_mb is None:
        try:
            max_mb = float(os.environ.get(ENV_SIZE, DEFAULT_MB))
        except ValueError:
            max_mb = DEFAULT_MB
    settings = _settings(folder, max_mb)
    if "jax" not in sys.modules:
        for name, value in settings.items():
            os.environ[name.upper()] = str(value)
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
    return folder


def disable_compilation_cache() -> None:
    """Stop using the persistent cache in this process (programs compiled from now on)."""
    global _enabled_dir
    if _enabled_dir is None:
        return
    for name in _settings(_enabled_dir, DEFAULT_MB):
        os.environ.pop(name.upper(), None)
    if "jax" in sys.modules:
        import jax
        from jax._src import compilation_cache as jax_cache

        jax.config.update("jax_compilation_cache_dir", None)
        jax_cache.reset_cache()
    _enabled_dir = None


def enabled_dir() -> Path | None:
    """The folder in use, None when the cache is off in this process."""
    return _enabled_dir


def counts() -> dict:
    """{"hits": programs loaded from the cache (by JAX, or as kept executables), "writes":
    programs compiled and written to it} in this process so far (both 0 while it is off)."""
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
        blob, in_tree, out_tree = pickle.loads(zlib.decompress(path.read_bytes()))
        compiled = serialize_executable.deserialize_and_load(blob, in_tree, out_tree)
    except Exception:  # noqa: BLE001 (a damaged or foreign entry: compiled again, and replaced)
        with contextlib.suppress(OSError):
            path.unlink()
        return None
    with contextlib.suppress(OSError):
        os.utime(path)  # recently used
    _counts["hits"] += 1
    return compiled


def store_executable(key, args, compiled) -> None:
    """Keep ``compiled`` for :func:`load_executable` (best effort: a failure is ignored)."""
    path = _executable_path((key, _signature(args)))
    if path is None:
        return
    import pickle
    import zlib

    from jax.experimental import serialize_executable

    try:
        data = zlib.compress(pickle.dumps(serialize_executable.serialize(compiled)), 1)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        with open(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
        _evict(EXECUTABLES_MB * 2**20)
    except Exception:  # noqa: BLE001
        with contextlib.suppress(OSError, UnboundLocalError):
            tmp.unlink(missing_ok=True)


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


def folder_size(folder: Path) -> tuple[int, int]:
    """(entries, bytes) in a cache folder."""
    entries = [p for p in Path(folder).iterdir() if p.is_file() and (p.name.endswith("-cache") or p.name.endswith(".bin"))]
    return len(entries), sum(p.stat().st_size for p in entries)
