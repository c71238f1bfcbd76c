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

``APFJAX_COMPILE_CACHE`` in the environment: ``off`` (or ``0``, ``false``, ``no``)
switches it off; any other value is the root folder to use (its subfolder per JAX version
and processor holds the programs). ``APFJAX_COMPILE_CACHE_MB``: the bound of JAX's part,
in MB, at least 1 (default 2,048).
"""

from __future__ import annotations

import contextlib
import hashlib
import math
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
        raise ValueError(f"{ENV}={value!r} names no folder ({exc})") from None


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


def _refuse(path: Path) -> str | None:
    """Why folder ``path`` must not hold this process's cache (None when it may)."""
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
    try:  # a folder the system will not let us write to (a read-only mount, /sys)
        probe = path / f".apfjax-probe-{os.getpid()}"
        with open(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "wb") as fh:
            fh.write(b"0")
        probe.unlink()
    except OSError as exc:
        return f"cannot write to it ({exc.strerror or exc})"
    return None


def make_private_folder(root: Path, folder: Path) -> str | None:
    """Make ``folder`` (inside cache root ``root``) for this user alone (0700), unless
    either is refused (:func:`_refuse`; the root before anything is made in it). Returns
    why it is refused (naming the folder), or None when it can be used."""
    for where in (root, folder):
        if where.exists() and not where.is_dir():
            return f"{where}: it is not a folder"
    if root.exists() and (why := _refuse(root)):  # before anything is made in it
        return f"{root}: {why}"
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot make {folder} ({exc.strerror or exc})"
    for where in (root, folder):
        why = _refuse(where)
        if why:
            return f"{where}: {why}"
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
    it sets JAX's configuration, for the programs compiled from then on."""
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
