"""docs/recording.png: a sweep's trajectories.rrd as Rerun's web viewer opens it, in
headless Chromium (software GL), with the layout apfjax gives it (the contact sheet of the
logged scenes beside the w2cur series, the heatmaps and the legend).

The sweep: the bundled traps sweep's U-traps and random scenes at a small grid
(``SWEEP`` below), four runs logged per grid point. Needs the test extra (Playwright)
and a system Chromium.

    python docs/recording_screenshot.py [--out docs/recording.png] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

HERE = Path(__file__).resolve().parent
SWEEP = """
name = "traps-look"
description = "U-traps and clutter at a small grid, for a look at the recording"
max_steps = 400
[[scenarios]]
generator = "trap"
count = 2
seed = 3
[[scenarios]]
generator = "random"
count = 8
seed = 3
obstacles = 10
[grid]
restore = ["reset", "gradual"]
sigma = [0.5, 1.0]
w2 = [100.0, 1000.0]
"""
# What the web viewer needs in a headless Chromium without a GPU: WebGL through SwiftShader.
GL_ARGS = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(url: str, seconds: float = 60.0) -> None:
    deadline = time.monotonic() + seconds
    while True:
        try:
            urllib.request.urlopen(url, timeout=1)
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.25)


def screenshot(rrd: Path, out: Path, *, width: int = 1600, height: int = 1000, settle_s: float = 25.0) -> Path:
    """``out``: the web viewer's picture of recording ``rrd``, once it has had ``settle_s``
    seconds to load and draw."""
    from playwright.sync_api import sync_playwright

    from apfjax.report import browser

    web, grpc = free_port(), free_port()
    server = subprocess.Popen([sys.executable, "-m", "rerun", "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web),
                               "--port", str(grpc), str(rrd)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)  # its own process group: `python -m rerun` runs the viewer binary as a child
    try:
        wait_for(f"http://127.0.0.1:{web}/")
        source = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        with sync_playwright() as p:
            args = [a for a in browser.ARGS if a != "--disable-gpu"] + list(GL_ARGS)
            b = p.chromium.launch(executable_path=browser.chromium(), args=args)
            try:
                page = b.new_page(viewport={"width": width, "height": height})
                page.goto(f"http://127.0.0.1:{web}/?url={source}")
                page.wait_for_selector("canvas", timeout=60_000)
                page.wait_for_timeout(settle_s * 1000)
                page.screenshot(path=str(out))
            finally:
                b.close()
    finally:
        stop(server)
    return out


def stop(server: subprocess.Popen, seconds: float = 10.0) -> None:
    """End the server and the viewer binary it started: SIGTERM to the whole process group,
    then SIGKILL to what is left of it after ``seconds``."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(server.pid, sig)
        except ProcessLookupError:
            break
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            server.poll()  # reap the leader, so that the group test below sees only live members
            try:
                os.killpg(server.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.2)
    server.poll()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(HERE / "recording.png"))
    ap.add_argument("--keep", default=None, metavar="DIR", help="run the sweep into DIR and keep it (default: a temporary folder)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(args.keep) if args.keep else Path(tmp) / "run"
        sweep = Path(tmp) / "look.toml"
        sweep.write_text(SWEEP)
        subprocess.run([sys.executable, "-m", "apfjax", "sweep", str(sweep), "--out", str(run), "--force", "--no-report",
                        "--trajectories", "4", "--quiet"], check=True)
        print(f"wrote {screenshot(run / 'trajectories.rrd', Path(args.out))}")


if __name__ == "__main__":
    main()
