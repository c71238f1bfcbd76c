"""The page's scripts: Vega, Vega-Lite and Vega-Embed as one JavaScript bundle, inlined
into every report so that it opens offline.

The bundle comes from ``vl-convert-python`` (the Vega project's converter, which carries
the three libraries and bundles them with their dependencies). Bundling takes 2 to 3 s
of one core, so the result is kept on disk beside the compile cache
(:func:`apfjax.compile_cache.configured_root`, ``report-assets/``), named by
vl-convert's version and checked against the SHA-256 recorded beside it; a folder the
compile cache would refuse (someone else's, writable by others) is not used, and with
``APFJAX_COMPILE_CACHE=off`` the bundle is made again in each process.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from apfjax.errors import OutputError
from apfjax.files import atomic_write, sha256_bytes

FOLDER = "report-assets"
_memo: dict[str, str] = {}


def versions() -> dict:
    """{"vl-convert": ..., "vega": ..., "vega-lite": ..., "vega-embed": ...}"""
    from importlib.metadata import version

    import vl_convert as vlc

    return {"vl-convert": version("vl-convert-python"), "vega": vlc.get_vega_version(),
            "vega-lite": vlc.get_vegalite_versions()[-1],
            "vega-embed": vlc.get_vega_embed_version()}


def _folder() -> Path | None:
    from apfjax import compile_cache

    try:
        root = compile_cache.configured_root()
    except ValueError:
        return None
    if root is None:
        return None
    folder = root / FOLDER
    return None if compile_cache.make_private_folder(root, folder) else folder  # refused as the compile cache refuses


def _read(path: Path, sums: Path) -> str | None:
    try:
        data = path.read_bytes()
        recorded = json.loads(sums.read_text(encoding="utf-8")).get("sha256")
    except (OSError, ValueError, AttributeError):
        return None
    if recorded != sha256_bytes(data):
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _key() -> str:
    from importlib.metadata import version

    return f"vega-bundle-vl-convert-{version('vl-convert-python')}"


def make_in_background():
    """When the bundle is not cached yet (and can be), start a process that makes and
    caches it (``subprocess.Popen``, ended on an interrupt with this process), so that a
    sweep's report need not wait the 2 to 3 s it takes; None when there is nothing to do."""
    import subprocess
    import sys

    from apfjax import interrupts

    key = _key()
    if key in _memo:
        return None
    folder = _folder()
    if folder is None:
        return None
    text = _read(folder / f"{key}.js", folder / f"{key}.json")
    if text is not None:  # read and verified once: the report takes it from here
        _memo[key] = text
        return None
    proc = subprocess.Popen([sys.executable, "-c", "from apfjax.report.assets import vega_bundle; vega_bundle()"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    interrupts.add_child(proc)
    return proc


def finish_background(proc, timeout_s: float = 120.0) -> None:
    """Wait for :func:`make_in_background`'s process (None: nothing to wait for); one that
    does not end in time is ended (:func:`vega_bundle` then makes the bundle itself)."""
    import subprocess

    from apfjax import interrupts

    if proc is None:
        return
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    finally:
        interrupts.remove_child(proc)


def vega_bundle() -> str:
    """The JavaScript that defines ``vegaEmbed``, ``vegaLite`` and ``vega`` on ``window``
    (about 0.9 MB), from the disk cache when it holds a verified copy."""
    import vl_convert as vlc

    key = _key()
    if key in _memo:
        return _memo[key]
    folder = _folder()
    text = _read(folder / f"{key}.js", folder / f"{key}.json") if folder else None
    if text is None:
        text = vlc.javascript_bundle()
        if folder is not None:
            data = text.encode("utf-8")
            try:
                with atomic_write(folder / f"{key}.js") as tmp:
                    tmp.write_bytes(data)
                    os.chmod(tmp, 0o600)
                with atomic_write(folder / f"{key}.json") as tmp:
                    tmp.write_text(json.dumps({"sha256": sha256_bytes(data)}))
            except (OSError, OutputError):
                pass  # a cache that cannot be written is only slower
    _memo[key] = text
    return text
