"""Headless Chromium for the viewer and dashboard tests (Debian's chromium, SwiftShader
WebGL), and screen-space helpers: projecting a world point with a known camera, and
judging whether a screenshot shows a drawn scene.
"""

from __future__ import annotations

import contextlib
import io
import math
from typing import Iterator, Sequence

import numpy as np
from PIL import Image

from cohaptic.viewer.headless import launch_options

__all__ = ["browser_page", "project", "image", "camera_query", "TOP_CAMERA"]

# A camera straight above the origin (a hair toward −y so "up" on screen is +y).
TOP_CAMERA = {"position": (0.0, -0.001, 0.4), "look_at": (0.0, 0.0, 0.0),
              "up": (0.0, 0.0, 1.0), "fov_rad": math.radians(50.0)}


def camera_query(cam: dict) -> str:
    def v(t: Sequence[float]) -> str:
        return ",".join(f"{c:g}" for c in t)

    return (f"?initialCameraPosition={v(cam['position'])}&initialCameraLookAt={v(cam['look_at'])}"
            f"&initialCameraUp={v(cam['up'])}&initialCameraFov={cam['fov_rad']:.6f}")


@contextlib.contextmanager
def browser_page(width: int = 960, height: int = 640) -> Iterator:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(**launch_options())
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.set_default_timeout(45_000)
            yield page
        finally:
            browser.close()


def project(point: Sequence[float], cam: dict, width: float, height: float) -> tuple[float, float]:
    """Pixel (x, y) of a world point for a pinhole camera (vertical fov) on a canvas."""
    c = np.asarray(cam["position"], float)
    f = np.asarray(cam["look_at"], float) - c
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(cam["up"], float))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = np.asarray(point, float) - c
    zc = float(d @ f)
    t = math.tan(cam["fov_rad"] / 2.0)
    x, y = float(d @ r) / (zc * t), float(d @ u) / (zc * t)
    return width / 2.0 + x * height / 2.0, height / 2.0 - y * height / 2.0


def image(png: bytes) -> np.ndarray:
    """Greyscale float array of a PNG screenshot."""
    return np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float)
