"""The viewer's lock: a browser tab (or any websocket) cannot change the session until it
is unlocked with the session token or the viewer's key.

The attack as it was measured: a websocket to the viewer's port (browsers apply no
same-origin rule to websockets) sends a camera message and then the GUI update the
Scheme dropdown sends, and the site's scheme changed. Here that same update is refused
while the client is locked (the session stays, the refusal is counted, the control goes
back to the session's value), a wrong secret leaves it locked, and after unlocking the
same update goes through. A websocket from another site's page (its ``Origin``) is
closed before it is sent anything. Against the offline runtime first, then against a
real ``cohaptic site``, and in headless Chromium for what a user sees.
"""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from cohaptic.engine import load_session
from cohaptic.viewer import SiteViewer
from cohaptic.viewer.access import viewer_key
from cohaptic.viewer.headless import RawGuiClient
from cohaptic.viewer.sim_runtime import SimulatedRuntime

pytestmark = pytest.mark.timeout(180)

TOKEN = "viewer-lock-token-0123456789"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _until(cond, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        await asyncio.sleep(0.05)
    return bool(cond())


@pytest.fixture()
def running():
    rt = SimulatedRuntime(load_session("two-user-prediction"), 1, scenario="push-together")
    viewer = SiteViewer(rt, port=_free_port(), token=TOKEN)
    rt.start()
    viewer.start()
    yield rt, viewer
    viewer.stop()
    rt.stop()


async def _unlock(c: RawGuiClient, secret: str) -> None:
    await c.update(await c.element("Token or key"), value=secret)
    await c.click(await c.element("Unlock"))


def test_a_locked_client_cannot_switch_the_scheme_and_an_unlocked_one_can(running):
    rt, viewer = running
    assert rt.session.scheme == "predictive"

    async def scenario() -> None:
        async with RawGuiClient(viewer.port) as c:
            scheme = await c.element("Scheme")
            assert c.props[scheme]["disabled"] is True
            assert "session token" in c.props[scheme]["hint"]
            # the attack: the very update the dropdown sends
            await c.update(scheme, value="ff-predictive")
            assert await _until(lambda: viewer.access.counts["viewer:locked"] >= 1)
            await asyncio.sleep(1.0)            # long enough for a change to have landed
            assert rt.session.scheme == "predictive"
            assert await _until(lambda: c.values[scheme] == "predictive")   # put back
            assert c.props[scheme]["disabled"] is True

            await _unlock(c, TOKEN[:-1] + "x")  # wrong: still locked
            assert await _until(lambda: viewer.access.counts["viewer:bad_secret"] == 1)
            await c.update(scheme, value="ff-predictive")
            await asyncio.sleep(1.0)
            assert rt.session.scheme == "predictive"

            await _unlock(c, TOKEN)
            assert await _until(lambda: c.props[scheme]["disabled"] is False)
            await c.update(scheme, value="ff-predictive")
            assert await _until(lambda: rt.session.scheme == "ff-predictive")

    asyncio.run(scenario())
    assert viewer.access.counts["viewer:locked"] >= 2


def test_locked_gains_force_and_hand_are_refused(running):
    rt, viewer = running
    before = rt.session.gains(1, 2).copy_stiffness_n_per_m

    async def scenario() -> None:
        async with RawGuiClient(viewer.port) as c:
            slider = await c.element("ko_12 copy 2 (N/m)")
            force = await c.element("Allow unstable (force)")
            await c.update(slider, value=5000.0)
            await c.update(force, value=True)
            await c.click(await c.element("Apply gains"))
            await c.click(await c.element("Release browser hand"))
            show = await c.element("Show transmitted copy")        # shared by every tab
            await c.update(show, value=False)
            assert await _until(lambda: viewer.access.counts["viewer:locked"] >= 5), viewer.access.counts
            assert await _until(lambda: c.values[show] is True)
            assert viewer.panel.show_predicted.value is True
            await asyncio.sleep(1.0)
            assert rt.session.gains(1, 2).copy_stiffness_n_per_m == before
            assert await _until(lambda: c.values[force] is False and c.values[slider] == before)
            assert viewer.hand.gizmos == {}           # a locked tab has no hand to drag

            await _unlock(c, viewer.key)             # the viewer key opens it too
            assert await _until(lambda: list(viewer.hand.gizmos) == [0])
            await c.update(slider, value=round(0.9 * before, 1))
            await c.click(await c.element("Apply gains"))
            # (the first change runs the linear model's analysis: slow on a loaded machine)
            assert await _until(lambda: rt.session.gains(1, 2).copy_stiffness_n_per_m
                                == pytest.approx(round(0.9 * before, 1)), 90.0), \
                viewer.panel.refusal.content

    asyncio.run(scenario())


def test_a_foreign_origin_is_closed_before_it_is_served(running):
    rt, viewer = running

    async def scenario() -> None:
        async with RawGuiClient(viewer.port, origin="http://attacker.example") as c:
            assert await _until(lambda: c.closed is not None)
            assert c.closed[0] == 1008 and "origin" in c.closed[1]
            assert c.elements == {}
        async with RawGuiClient(viewer.port, origin=f"http://127.0.0.1:{viewer.port}") as c:
            await c.element("Scheme")                # the viewer's own page is served

    asyncio.run(scenario())
    assert viewer.access.counts["viewer:origin"] == 1


def test_a_rebinding_host_is_closed_before_it_is_served(running):
    """DNS rebinding: the attacker's name resolves to 127.0.0.1, so its page's Origin and
    the Host it sends agree (the Origin check passes). The Host is not the viewer's: the
    websocket is closed before any scene is sent; the viewer's own Host is served."""
    from cohaptic.viewer.headless import connect_as_viewer

    rt, viewer = running
    evil = f"evil.example:{viewer.port}"

    async def scenario() -> None:
        async with RawGuiClient(viewer.port, origin=f"http://127.0.0.1:{viewer.port}") as c:
            await c.element("Scheme")                # well-formed: served
        ws = await connect_as_viewer(f"ws://{evil}", host="127.0.0.1", port=viewer.port,
                                     origin=f"http://{evil}")
        got = []
        try:
            while True:
                got.append(await asyncio.wait_for(ws.recv(), 15.0))
        except Exception:
            pass
        assert ws.close_code == 1008 and "host" in (ws.close_reason or "")
        assert not any(isinstance(m, bytes) and b"Scheme" in m for m in got)

    asyncio.run(scenario())
    assert viewer.access.counts["viewer:host"] == 1




# --------------------------------------------------------------------------- a real site
TOKEN_INPUT = "xpath=//*[text()='Token or key']/ancestor::*[.//input][1]//input"
SCHEME_SELECT = "xpath=//*[text()='Scheme']/ancestor::*[.//input][1]//input[@role='combobox']"


def test_a_real_site_refuses_the_measured_attack_and_chromium_shows_how_to_unlock(tmp_path):
    from site_helpers import TOKEN as SITE_TOKEN
    from site_helpers import linked_site_1
    from viewer_browser import browser_page

    viewer_port = _free_port()
    # with its peer: an unlocked change must be agreed by every site of the session
    with linked_site_1(tmp_path, viewer=True, extra_args=["--viewer-port", str(viewer_port)]) as site:
        assert f"viewer key {viewer_key(SITE_TOKEN)}" in site.log()

        def scheme() -> str:
            return site.get("/api/state")["scheme"]

        async def attack() -> None:
            async with RawGuiClient(viewer_port) as c:
                dropdown = await c.element("Scheme", timeout_s=60.0)
                await c.update(dropdown, value="ff-predictive")
                await asyncio.sleep(2.0)
                assert scheme() == "predictive"           # refused: nothing reached the site
                assert await _until(lambda: c.values[dropdown] == "predictive")
                await _unlock(c, SITE_TOKEN)
                assert await _until(lambda: c.props[dropdown]["disabled"] is False)
                await c.update(dropdown, value="ff-predictive")
                assert await _until(lambda: scheme() == "ff-predictive", 30.0)

        asyncio.run(attack())

        with browser_page(1000, 800) as page:
            page.goto(f"http://127.0.0.1:{viewer_port}/")
            page.get_by_text("Read-only").first.wait_for()
            page.get_by_text("session token").first.wait_for()   # says how to unlock
            assert page.get_by_role("button", name="Unlock").is_visible()
            scheme_select = page.locator(SCHEME_SELECT).first
            scheme_select.wait_for(timeout=90_000)     # this tab's own controls, built on connect
            assert scheme_select.is_disabled()
            page.locator(TOKEN_INPUT).first.fill("not-the-token")
            page.get_by_role("button", name="Unlock").click()
            page.get_by_text("neither the session token").first.wait_for()
            assert scheme_select.is_disabled()
            page.locator(TOKEN_INPUT).first.fill(viewer_key(SITE_TOKEN))
            page.get_by_role("button", name="Unlock").click()
            page.get_by_text("Unlocked").first.wait_for()
            deadline = time.monotonic() + 20
            while scheme_select.is_disabled():
                assert time.monotonic() < deadline, "the scheme selector stayed locked"
                time.sleep(0.2)
