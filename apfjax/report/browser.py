"""A headless Chromium for looking at reports: the tests, the README's screenshot
(``docs/make_figures.py``) and ``benchmarks/report_page.py`` open report.html with it.

Playwright for Python drives the system's Chromium (``executable_path``), never a browser
of its own download; both are optional (``pip install playwright``; Debian: ``apt-get
install chromium``), and :func:`missing` says which is absent.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from pathlib import Path

# What the browser needs on a machine without network (and as root, in CI): no sandbox, no
# GPU, none of its background connections (each would be refused, and logged).
ARGS = ("--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", "--disable-default-apps")


def chromium() -> str | None:
    """The Chromium binary: ``APFJAX_CHROMIUM``, else ``chromium`` or ``chromium-browser`` on the PATH."""
    return os.environ.get("APFJAX_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


def missing() -> str | None:
    """Why no page can be opened here (None when it can)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "Playwright for Python is not installed (pip install playwright)"
    if not chromium():
        return "no Chromium on this machine (Debian: apt-get install chromium; or set APFJAX_CHROMIUM to a Chromium binary)"
    return None


@contextlib.contextmanager
def launched():
    """A started headless Chromium (Playwright's Browser)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium(), args=list(ARGS))
        try:
            yield browser
        finally:
            browser.close()


def load(browser, path: Path, *, width: int = 1400, height: int = 1000, timeout_s: float = 60.0) -> tuple:
    """(page, seconds) for report ``path`` opened from ``file://`` until every chart is
    drawn (``body[data-ready]``); the caller closes the page. RuntimeError when the page
    reports a failed chart."""
    page = browser.new_page(viewport={"width": width, "height": height})
    t = time.perf_counter()
    page.goto(Path(path).resolve().as_uri())
    page.wait_for_selector("body[data-ready]", timeout=timeout_s * 1000)
    seconds = time.perf_counter() - t
    if page.get_attribute("body", "data-ready") != "1":
        raise RuntimeError(f"{path}: a chart failed to draw")
    return page, seconds
