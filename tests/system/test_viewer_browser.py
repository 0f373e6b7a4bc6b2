"""The viewer in real headless Chromium, against a real ``cohaptic site --device sim``.

The page must receive the GUI over viser's websocket, draw the 3-D scene (a screenshot
of the canvas is not blank), show the simulated user's avatar moving (two screenshots
differ while ``GET /api/state`` reports the HIP moved), and the browser-hand gizmo, when
dragged (once the tab is unlocked with the session token), must become this site's hand: the API then reports the browser hand in charge
and a drag of the gizmo moves the HIP by the distance dragged on the screen.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from site_helpers import TOKEN, free_port, site_process
from viewer_browser import TOP_CAMERA, browser_page, camera_query, image, project

pytestmark = pytest.mark.timeout(240)

WIDTH, HEIGHT = 1100, 520      # wide: the GUI panel keeps to the right, off the box
TOKEN_INPUT = "xpath=//*[text()='Token or key']/ancestor::*[.//input][1]//input"
SCENE_COLS = slice(0, 440)          # left of the GUI panel
SCENE_CANVAS_JS = """() => {            // the 3-D canvas: the largest (uPlot draws on canvases too)
    let best = null, area = 0;
    for (const c of document.querySelectorAll('canvas')) {
        const r = c.getBoundingClientRect();
        if (r.width * r.height > area) { area = r.width * r.height; best = r; }
    }
    return {x: best.x, y: best.y, width: best.width, height: best.height};
}"""


def _hip(site) -> np.ndarray:
    return np.asarray(site.get("/api/state")["hip_pos"])


def _scene(page) -> np.ndarray:
    # software WebGL on a busy machine can take long to composite a frame
    return image(page.screenshot(timeout=120_000))[:, SCENE_COLS]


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
            # the tab is read-only (no hand gizmo) until unlocked with the session token
            page.locator(TOKEN_INPUT).first.fill(TOKEN)
            page.get_by_role("button", name="Unlock").click()
            page.get_by_text("Unlocked").first.wait_for()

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

        def drag(axis: int, px: float) -> None:
            """Grab the browser hand's arrow along ``axis`` (0: x, right on the screen in
            the top view; 1: y, up) and drag it ``px`` along that screen direction."""
            canvas = page.evaluate(SCENE_CANVAS_JS)
            grab = _hip(site)
            grab[axis] += 0.025      # mid-arrow (scale 0.05 m): most room for a lagging gizmo
            gx, gy = project(grab, TOP_CAMERA, canvas["width"], canvas["height"])
            x0, y0 = canvas["x"] + gx, canvas["y"] + gy
            dx, dy = (px, 0.0) if axis == 0 else (0.0, -px)
            page.mouse.move(x0, y0)
            page.mouse.down()
            page.mouse.move(x0 + dx / 3, y0 + dy / 3, steps=2)
            page.mouse.move(x0 + dx, y0 + dy, steps=3)
            page.mouse.up()

        def settled() -> np.ndarray:
            """The HIP once it has stopped moving (held by the browser hand)."""
            prev = _hip(site)
            for _ in range(40):
                time.sleep(0.4)
                now = _hip(site)
                if np.linalg.norm(now - prev) < 3e-4:
                    return now
                prev = now
            return prev

        # 1. grab the gizmo: it becomes this site's hand (the API says so). The gizmo rides
        # on the moving avatar, so grab the y arrow (the push axis: motion along it does
        # not make the grab miss) and pull it a little toward −y.
        engaged = False
        for attempt in range(3):
            if attempt:                  # a missed grab orbits the camera: start afresh
                open_viewer()
                time.sleep(1.0)
            drag(1, -15.0)
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and not engaged:
                engaged = bool(site.get("/api/state")["device"]["browser_hand"])
                time.sleep(0.3)
            if engaged:
                break
        mark("browser hand engaged")
        assert engaged, "dragging the gizmo did not make it this site's hand"

        # 2. now the gizmo stays where it was dropped and the HIP sits still on it: a drag
        # of the x arrow by 60 px (~40 mm at this camera; along the box's faces, never
        # into the wall) must move the HIP by about that much along x. The drag goes
        # toward the middle of the canvas, away from the GUI panel on its right: a hand
        # dropped right of the box would otherwise be dragged under the panel.
        px_per_m = HEIGHT / (2 * TOP_CAMERA["position"][2] * math.tan(TOP_CAMERA["fov_rad"] / 2))
        expected_dx = 60.0 / px_per_m
        dx = 0.0
        for attempt in range(3):
            if attempt:
                open_viewer()
                time.sleep(1.0)
            before = settled()
            canvas = page.evaluate(SCENE_CANVAS_JS)
            gx, _ = project(before + np.array([0.025, 0.0, 0.0]), TOP_CAMERA, canvas["width"],
                            canvas["height"])
            sign = 1.0 if gx < canvas["width"] / 2 else -1.0
            drag(0, sign * 60.0)
            after = settled()
            dx = sign * (after[0] - before[0])
            if 0.5 * expected_dx < dx < 1.5 * expected_dx:
                break
        mark("HIP dragged")
        assert 0.5 * expected_dx < dx < 1.5 * expected_dx, \
            f"HIP moved {dx * 1e3:.1f} mm along x, expected about {expected_dx * 1e3:.0f} mm"
