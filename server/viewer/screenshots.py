"""Regenerate the documentation screenshots (``docs/img/``) with headless Chromium.

* ``viewer-push-together.png``: site 1's viewer while two users push the box back and
  forth (Fig 7.4's experiment) without prediction, so the peer's delayed copy is visibly
  behind the local one;
* ``viewer-push-to-wall.png``: the box pressed against the wall (Fig 7.5) under the
  predictive scheme;
* ``dashboard.png``: site 1's dashboard with site 2 connected (links emulating the
  session's 88 ms one-way delay).

The viewer shots run the whole session in the engine's simulator
(:class:`SimulatedRuntime`); the dashboard shot starts two real ``cohaptic site``
processes on free loopback ports. Needs Debian's ``chromium`` and ``playwright``::

    .venv/bin/python -m cohaptic.viewer.screenshots --out docs/img
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from ..engine import load_session
from .headless import launch_options
from .sim_runtime import SimulatedRuntime
from .viewer import SiteViewer

VIEW = ("?initialCameraPosition=0.1,0.17,0.12&initialCameraLookAt=0,-0.02,-0.01"
        "&initialCameraUp=0,0,1")
SHOTS = (  # file, session, scenario, simulated time window in which to shoot (s)
    ("viewer-push-together.png", "two-user-no-prediction", "push-together", (2.2, 2.8)),
    ("viewer-push-to-wall.png", "two-user-prediction", "push-to-wall", (6.5, 7.5)),
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _close_notifications(page) -> None:
    """Dismiss viser's toasts (e.g. "Software WebGL rendering detected")."""
    page.evaluate("""() => {
        for (const el of document.querySelectorAll('button')) {
            const box = el.closest('[role="alert"], [class*="Notification"]');
            if (box) el.click();
        }
    }""")


def viewer_shot(browser, out: Path, session_name: str, scenario: str,
                window: tuple[float, float]) -> None:
    runtime = SimulatedRuntime(load_session(session_name), 1, scenario=scenario)
    viewer = SiteViewer(runtime, port=_free_port())
    runtime.start()
    viewer.start()
    try:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(viewer.url + VIEW)
        page.get_by_text("copy position y (mm)").first.wait_for(timeout=90_000)
        time.sleep(3.0)
        _close_notifications(page)
        lo, hi = window
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            snap = runtime.latest_snapshot()
            if snap is not None and lo <= snap.time_s <= hi:
                break
            time.sleep(0.02)
        runtime.stop()                 # freeze the moment: the page goes idle, then shoot
        time.sleep(4.0)
        page.screenshot(path=str(out), timeout=180_000)
        page.close()
    finally:
        viewer.stop()
        runtime.stop()
    print(f"wrote {out}")


def dashboard_shot(browser, out: Path) -> None:
    ports = {1: _free_port(), 2: _free_port()}
    procs = []
    with tempfile.TemporaryDirectory() as tmp:
        token = Path(tmp) / "token"
        token.write_text("screenshot-token-0123456789\n")
        try:
            for site in (2, 1):
                cmd = [sys.executable, "-m", "cohaptic.cli", "site", "--session",
                       "two-user-prediction", "--site", str(site), "--device", "sim",
                       "--api-port", str(ports[site]), "--no-viewer", "--token-file", str(token),
                       "--emulate-links"]
                if site == 1:
                    cmd += ["--peer", f"2=ws://127.0.0.1:{ports[2]}"]
                procs.append(subprocess.Popen(cmd, cwd=tmp, stdout=subprocess.DEVNULL,
                                              stderr=subprocess.DEVNULL))
            base = f"http://127.0.0.1:{ports[1]}"
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:
                try:
                    urllib.request.urlopen(base + "/api/health", timeout=1).read()
                    break
                except OSError:
                    time.sleep(0.3)
            page = browser.new_page(viewport={"width": 1200, "height": 820})
            page.goto(base + "/")
            page.wait_for_function(
                """() => { const r = document.querySelector('#links-body tr[data-site="2"]');
                           return r && r.children[1].textContent === 'yes'; }""", timeout=60_000)
            time.sleep(3.0)
            page.screenshot(path=str(out), full_page=True, timeout=120_000)
            page.close()
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                p.wait(15)
    print(f"wrote {out}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/img", help="directory for the PNG files")
    ap.add_argument("--only", choices=("viewer", "dashboard"), default=None)
    args = ap.parse_args(argv)
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("screenshots need playwright: .venv/bin/pip install -e '.[test]'", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(**launch_options())
        try:
            if args.only in (None, "viewer"):
                for name, session, scenario, window in SHOTS:
                    viewer_shot(browser, out / name, session, scenario, window)
            if args.only in (None, "dashboard"):
                dashboard_shot(browser, out / "dashboard.png")
        finally:
            browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
