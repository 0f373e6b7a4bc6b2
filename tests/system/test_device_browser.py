"""The browser as a device (``static/device.html`` + ``static/device.js``, written from
``docs/device-protocol.md`` alone) in headless Chromium against a real site.

The pointer on the pad is the hand: the site's HIP must follow it in the VE frame (right
is +x, up is +y); pushing into the box must bring a force back, drawn as an arrow at the
hand pointing out of the box; a wrong token is refused with the documented close and not
retried. Headless Chromium has no gamepads, so the gamepad test gives the page a scripted
one (its stick set by the test, its rumble actuator recording what it is asked to play):
what is tested is the page's mapping and its rumble, not a browser's gamepad driver.
"""

from __future__ import annotations

import math
import time

import pytest

from cohaptic.engine import load_session
from site_helpers import TOKEN, site_process
from test_device_site_ws import poll
from viewer_browser import browser_page

pytestmark = pytest.mark.timeout(180)


def _pad_to_page(page, px: float, py: float) -> tuple[float, float]:
    box = page.locator("#pad").bounding_box()
    w = page.evaluate("document.getElementById('pad').width")
    return box["x"] + px * box["width"] / w, box["y"] + py * box["height"] / w


def _move(page, p_m, steps: int = 25) -> None:
    px, py = page.evaluate("(p) => window.cohapticPage.toPixel(p)", list(p_m))
    x, y = _pad_to_page(page, px, py)
    page.mouse.move(x, y, steps=steps)


def _red_pixels(page) -> int:
    return page.evaluate("""() => { const c = document.getElementById('pad');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i] > 180 && d[i+1] < 80 && d[i+2] < 80) n++;
        return n; }""")


def test_browser_device_moves_the_hip_and_shows_the_force(tmp_path):
    # site 2 of the two-user preset pushes on the box's top face, toward the wall below
    session = load_session("two-user-prediction")
    with site_process(tmp_path, session=session.name, site=2, device="ws") as site, \
            browser_page(1000, 760) as page:
        requests: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        page.goto(site.base_url + f"/device.html#token={TOKEN}")
        page.wait_for_function("() => document.getElementById('status').textContent === 'connected'")
        state = site.get("/api/state")
        centre = page.evaluate("window.cohapticPage.centre")
        assert centre[:2] == pytest.approx(state["hip_pos"][:2], abs=1e-3)

        # the HIP follows the pointer, in the VE frame (right = +x, up = +y on the pad)
        for dx, dy in ((0.03, 0.0), (-0.02, 0.025), (0.0, -0.03)):
            target = (centre[0] + dx, centre[1] + dy, 0.0)
            _move(page, target)
            assert poll(lambda: math.dist(site.get("/api/state")["hip_pos"][:2], target[:2]) < 2e-3), \
                (site.get("/api/state")["hip_pos"], target)
        assert site.get("/api/state")["device"]["attached"]

        # push the box onto the wall and into it: a force comes back, up out of the box,
        # drawn as an arrow
        _move(page, (centre[0], centre[1], 0.0))
        box = site.get("/api/state")["box_pos"]
        hip = site.get("/api/state")["hip_pos"]
        top_on_wall = session.wall.surface_y_m + 2 * session.box.half_extents_m[1]
        into = (box[0], top_on_wall - 0.005, 0.0)
        start = (centre[0], centre[1], 0.0)
        for k in range(1, 41):           # slowly (about 4 cm/s): the hand pushes the box ahead
            _move(page, tuple(a + (b - a) * k / 40 for a, b in zip(start, into)), steps=2)
            time.sleep(0.04)
        forces: list = []

        def pushed() -> bool:
            f = page.evaluate("window.cohapticPage.renderedForce")
            forces.append(f)
            return math.hypot(*f) > 0.3
        assert poll(pushed), (forces[-3:], site.get("/api/state"))
        f = forces[-1]
        out = (hip[0] - box[0], hip[1] - box[1])            # from the box toward the hand
        assert f[0] * out[0] + f[1] * out[1] > 0, (f, out)
        assert math.hypot(*f) <= page.evaluate("window.cohapticPage.device.welcome.max_force_n") + 1e-9
        assert poll(lambda: _red_pixels(page) > 40)
        assert "N" in page.locator("#force").inner_text()
        assert page.evaluate("window.cohapticPage.device.roundTripS") > 0

        # leave the box: no force, no arrow
        _move(page, (centre[0], centre[1], 0.0))
        assert poll(lambda: math.hypot(*page.evaluate("window.cohapticPage.renderedForce")) < 0.05)
        assert poll(lambda: _red_pixels(page) == 0)
        assert all(r.startswith(site.base_url) or r.startswith(site.base_url.replace("http", "ws"))
                   for r in requests), requests


def test_browser_device_wrong_token_is_refused_and_not_retried(tmp_path):
    with site_process(tmp_path, session="two-user-prediction", site=1, device="ws") as site, \
            browser_page() as page:
        page.goto(site.base_url + "/device.html#token=not-the-token")
        page.wait_for_function("() => document.getElementById('status').textContent.startsWith('refused')")
        assert "1008 wrong token" in page.locator("#status").inner_text()
        time.sleep(1.0)                               # no reconnect storm
        assert page.evaluate("window.cohapticPage.device.state") == "refused"
        assert site.get("/api/metrics")["rejected"].get("device:token", 0) == 1


# A gamepad as the page sees one (headless Chromium has no gamepads): the left stick is
# set by the test, and the rumble actuator records what it is asked to play.
FAKE_GAMEPAD = """
window.__pad = {axes: [0, 0, 0, 0], effects: []};
const actuator = {type: 'dual-rumble',
                  playEffect: (kind, p) => { window.__pad.effects.push({kind, ...p}); return Promise.resolve('complete'); }};
navigator.getGamepads = () => [{id: 'test pad', index: 0, connected: true, mapping: 'standard',
                                axes: window.__pad.axes, buttons: [], timestamp: performance.now(),
                                vibrationActuator: actuator}];
"""


def test_gamepad_stick_drives_the_hip_and_rumbles_with_the_force(tmp_path):
    session = load_session("two-user-prediction")
    with site_process(tmp_path, session=session.name, site=2, device="ws") as site, \
            browser_page() as page:
        page.add_init_script(FAKE_GAMEPAD)
        page.goto(site.base_url + f"/device.html#token={TOKEN}")
        page.wait_for_function("() => document.getElementById('status').textContent === 'connected'")
        centre = page.evaluate("window.cohapticPage.centre")
        # stick half right: the hand half way to the pad's right edge (8 cm), VE +x
        page.evaluate("window.__pad.axes[0] = 0.5")
        want = (centre[0] + 0.04, centre[1])
        assert poll(lambda: math.dist(site.get("/api/state")["hip_pos"][:2], want) < 2e-3)
        assert page.locator("#input").inner_text() == "gamepad"
        assert page.evaluate("window.__pad.effects.length") == 0          # no force, no rumble
        # stick pushed down slowly to the stop (+1 is down on a gamepad): the hand presses
        # the box onto the wall, and 1 cm into it
        page.evaluate("window.__pad.axes[0] = 0")
        for k in range(1, 41):
            page.evaluate(f"window.__pad.axes[1] = {k / 40}")
            time.sleep(0.03)
        assert poll(lambda: page.evaluate("window.__pad.effects.length") > 3), (
            page.evaluate("[window.cohapticPage.renderedForce, window.cohapticPage.hand, window.cohapticPage.input]"),
            site.get("/api/state")["hip_pos"], site.get("/api/state")["box_pos"], site.get("/api/metrics")["rejected"])
        limit = page.evaluate("window.cohapticPage.device.welcome.max_force_n")
        effects = page.evaluate("window.__pad.effects")
        assert all(e["kind"] == "dual-rumble" and 0 < e["strongMagnitude"] <= 1 for e in effects)

        def rumble_follows_force() -> bool:
            # one snapshot of the force rendered and the newest rumble (played < 50 ms ago;
            # the page's 50 ms watchdog may zero the force on a stalled stream meanwhile)
            f, e = page.evaluate("[window.cohapticPage.renderedForce, window.__pad.effects.at(-1)]")
            n = math.hypot(*f)
            return n > 0.3 and abs(e["strongMagnitude"] - min(1.0, n / limit)) < 0.35
        assert poll(rumble_follows_force)
        # stick released: the pointer drives again
        page.evaluate("window.__pad.axes[1] = 0")
        assert poll(lambda: page.locator("#input").inner_text() == "pointer")
