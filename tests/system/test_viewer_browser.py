"""The viewer in real headless Chromium, against a real ``cohaptic site`` with a websocket device.

The page must receive the GUI over viser's websocket, draw the 3-D scene (a screenshot
of the canvas is not blank), show the avatar moving while a device moves the hand (two
screenshots differ while ``GET /api/state`` reports the HIP moved), and the browser-hand gizmo, when
dragged (once the tab is unlocked with the session token), must become this site's hand:
the API then reports the browser hand in charge and a drag of the gizmo moves the HIP by
the distance dragged on the screen. Once the device has left, nothing else moves the hand
or the box, so where the gizmo is grabbed does not depend on how long start-up took (a
lone simulated user used to push the box away without end, and the grab missed).
"""

from __future__ import annotations

import math
import time

import json

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from site_helpers import TOKEN, free_port, site_process, wait_until
from viewer_browser import TOP_CAMERA, browser_page, camera_query, image, project

pytestmark = pytest.mark.timeout(480)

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


def _serves(port: int) -> bool:
    try:
        return httpx.get(f"http://127.0.0.1:{port}/", timeout=5.0).status_code == 200
    except httpx.HTTPError:
        return False


def _hip(site) -> np.ndarray:
    return np.asarray(site.get("/api/state")["hip_pos"])


def _scene(page) -> np.ndarray:
    # software WebGL on a busy machine can take long to composite a frame
    return image(page.screenshot(timeout=120_000))[:, SCENE_COLS]


def _move_the_hand_with_a_device(site, dx_m: float, seconds: float = 2.0) -> None:
    """A websocket device takes the hand from where it rests, moves it ``dx_m`` along x at
    100 Hz (along the box's face, never into it), then leaves: the hand is held there."""
    start = _hip(site)
    with connect(site.ws_url("/ws/device"), open_timeout=30) as ws:
        ws.send(json.dumps({"type": "hello", "token": TOKEN, "name": "test hand", "dof": 3,
                            "workspace_m": [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]],
                            "max_force_n": 5.0, "rate_hz": 100}))
        assert json.loads(ws.recv(timeout=30))["type"] == "welcome"
        n = int(seconds * 100)
        for k in range(n + 1):
            u = 0.5 - 0.5 * math.cos(math.pi * k / n)             # a smooth move out
            pos = [float(start[0] + dx_m * u), float(start[1]), float(start[2])]
            ws.send(json.dumps({"type": "sample", "seq": k + 1, "t_s": k * 0.01, "position_m": pos}))
            time.sleep(0.01)


def test_viewer_draws_moves_and_takes_the_browser_hand(tmp_path):
    viewer_port = free_port()
    t0 = time.monotonic()

    def mark(what: str) -> None:
        print(f"{time.monotonic() - t0:6.1f} s  {what}")

    with site_process(tmp_path, session="two-user-prediction", site=1, device="ws",
                      viewer=True, extra_args=["--viewer-port", str(viewer_port)]) as site, \
            browser_page(WIDTH, HEIGHT) as page:
        mark("site and browser up")
        wait_until(lambda: _serves(viewer_port), 180, "the viewer process never served its page")
        mark("viewer serving")
        url = f"http://127.0.0.1:{viewer_port}/" + camera_query(TOP_CAMERA)

        def open_viewer() -> None:
            page.goto(url)
            # the GUI arrives over the websocket (the viewer process may still be importing
            # on a loaded machine: its own start, not the page, sets this wait)
            page.get_by_text("copy position y (mm)").first.wait_for(timeout=150_000)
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
        # the avatar moves: a device moves the HIP, and the picture changes with it
        hip_a = _hip(site)
        _move_the_hand_with_a_device(site, 0.04)
        moved = False
        deadline = time.monotonic() + 25.0
        while time.monotonic() < deadline and not moved:
            shot = _scene(page)
            changed = float((np.abs(shot - first) > 25).mean())
            moved = np.linalg.norm(_hip(site) - hip_a) > 2e-3 and changed > 2e-4
            time.sleep(0.2)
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

        # 1. grab the gizmo: it becomes this site's hand (the API says so). The device has
        # left, so the hand is held where it stopped; grab the y arrow and pull it a little
        # toward −y (away from the box).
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
