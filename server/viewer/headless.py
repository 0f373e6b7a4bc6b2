"""Headless Chromium for the viewer's tests, benchmark and screenshots: one home for how
it is launched (Debian's ``/usr/bin/chromium``; WebGL through SwiftShader, since the
machines that run these have no GPU; no background network traffic of its own).
"""

from __future__ import annotations

__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "launch_options"]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ("--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run", "--disable-sync",
                 "--use-gl=swiftshader", "--enable-unsafe-swiftshader", "--mute-audio")


def launch_options() -> dict:
    """Keyword arguments for Playwright's ``chromium.launch``."""
    return {"executable_path": CHROMIUM, "args": list(CHROMIUM_ARGS)}
