"""docs/plannerarena.png: the bundled paper sweep exported as an OMPL benchmark database
(``apfjax export DIR --ompl FILE.db``) and opened in Planner Arena (the ``plannerarena``
package's Shiny app, served locally), in headless Chromium, with the ``status`` attribute
shown. Needs the test extra (plannerarena, playwright) and a system Chromium.

    python docs/plannerarena_screenshot.py
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

HERE = Path(__file__).resolve().parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    from apfjax.report import browser

    with tempfile.TemporaryDirectory() as tmp:
        run, db = Path(tmp) / "paper", Path(tmp) / "paper.db"
        subprocess.run([sys.executable, "-m", "apfjax", "sweep", "--out", str(run), "--no-report", "--trajectories", "none"],
                       check=True, capture_output=True)
        subprocess.run([sys.executable, "-m", "apfjax", "export", str(run), "--ompl", str(db)], check=True)
        port = free_port()
        server = subprocess.Popen([sys.executable, "-m", "shiny", "run", "--port", str(port), "plannerarena.app:app"],
                                  env={**os.environ, "DATABASE": str(db)}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            url = f"http://127.0.0.1:{port}/"
            for _ in range(120):
                try:
                    urllib.request.urlopen(url, timeout=1)
                    break
                except OSError:
                    time.sleep(0.25)
            with browser.launched() as b:
                page = b.new_page(viewport={"width": 1400, "height": 900})
                page.goto(url, wait_until="networkidle")
                page.wait_for_selector("#performance-attribute", state="attached", timeout=60_000)
                page.select_option("#performance-attribute", "status")
                page.wait_for_timeout(15000)  # Shiny redraws the plot some seconds after the choice (longer on a loaded machine)
                page.wait_for_load_state("networkidle")
                out = HERE / "plannerarena.png"
                page.screenshot(path=str(out))
                print(f"wrote {out}")
        finally:
            server.terminate()
            server.wait(timeout=10)


if __name__ == "__main__":
    main()
