"""The viewer in real headless Chromium, against a real ``cohaptic site --device sim``.

The page must receive the GUI over viser's websocket, draw the 3-D scene (a screenshot
of the canvas is not blank), show the simulated user's avatar moving (two screenshots
differ while ``GET /api/state`` reports the HIP moved), and the browser-hand gizmo, when
dragged, must become this site's hand: the API then reports the browser hand in charge
and the HIP where it was dragged.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from tests.site_helpers import free_port, site_process
from tests.viewer_browser import TOP_CAMERA, browser_page, camera_query, image, project

pytestmark = pytest.mark.timeout(240)

WIDTH, HEIGHT = 800, 520
SCENE_COLS = slice(0, 440)          # left of the GUI panel
MIN_DRAG_MOVE_M = 0.005


def _hip(site) -> np.ndarray:
    return np.asarray(site.get("/api/state")["hip_pos"])


def _scene(page) -> np.ndarray:
    return image(page.screenshot())[:, SCENE_COLS]


def test_viewer_draws_moves_and_takes_the_browser_hand(tmp_path):
    viewer_port = free_port()
    t0 = time.monotonic()

    def mark(what: str) -> None:
        print(f"{time.monotonic() - t0:6.1f} s  {what}")

    with site_process(tmp_path, session="two-user-prediction", site=1, device="sim",
                      viewer=True, extra_args=["--viewer-port", str(viewer_port)]) as site, \
            browser_page(WIDTH, HEIGHT) as page:
        mark("site and browser up")
        url = f"http://127.0.0.1:{viewer_port}/" + camera_query(TOP_CAMERA)

        def open_viewer() -> None:
            page.goto(url)
            # the GUI arrives over the websocket
            page.get_by_text("copy position y (mm)").first.wait_for()
            page.get_by_text("Links", exact=True).first.wait_for()

        open_viewer()

        mark("GUI arrived")
        # the canvas is drawn: the floor grid, wall and box give a screenshot real contrast
        deadline = time.monotonic() + 30.0
        while True:
            first = _scene(page)
            if first.std() > 6.0 or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert first.std() > 6.0, f"the 3-D canvas looks blank (pixel std {first.std():.2f})"

        mark("canvas drawn")
        # the avatar moves: the simulated user's HIP changes and so does the picture
        hip_a = _hip(site)
        moved = False
        deadline = time.monotonic() + 25.0
        while time.monotonic() < deadline and not moved:
            time.sleep(0.5)
            shot = _scene(page)
            hip_b = _hip(site)
            changed = float((np.abs(shot - first) > 25).mean())
            moved = np.linalg.norm(hip_b - hip_a) > 2e-3 and changed > 2e-4
        assert moved, "the avatar did not move between screenshots"

        mark("avatar moved")
        # drag the browser hand's y arrow toward −y (down on the screen in the top view)
        engaged = False
        for attempt in range(3):
            if attempt:                  # a missed grab orbits the camera: start afresh
                open_viewer()
                time.sleep(1.0)
            canvas = page.locator("canvas").first.bounding_box()
            hip = _hip(site)
            grab = hip + np.array([0.0, 0.035, 0.0])           # on the y arrow (scale 0.05 m)
            gx, gy = project(grab, TOP_CAMERA, canvas["width"], canvas["height"])
            x0, y0 = canvas["x"] + gx, canvas["y"] + gy
            page.mouse.move(x0, y0)
            page.mouse.down()
            page.mouse.move(x0, y0 + 20, steps=2)
            page.mouse.move(x0, y0 + 60, steps=3)
            page.mouse.up()
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                state = site.get("/api/state")
                if state["device"]["browser_hand"]:
                    engaged = True
                    break
                time.sleep(0.3)
            if engaged:
                break
        mark("browser hand engaged")
        assert engaged, "dragging the gizmo did not make it this site's hand"
        # 60 px at this camera is ~40 mm along −y; the HIP follows the dragged target (the
        # gizmo on a slow client may lag the avatar, so only a clear move along −y is asked)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            dy = _hip(site)[1] - hip[1]
            if dy < -MIN_DRAG_MOVE_M:
                break
            time.sleep(0.3)
        assert dy < -MIN_DRAG_MOVE_M, f"HIP moved {dy * 1e3:.1f} mm along y after the drag"
