"""``SiteViewer`` end to end without a browser: a raw websocket viewer client on the
viser port, the offline :class:`SimulatedRuntime` as the site.

It checks that the update thread draws the latest snapshot once a client is there (and
idles without one), that the GUI's gain path refuses what the analysis calls unstable
and shows why, and that a change made elsewhere reaches the panel.
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from cohaptic.engine import load_session
from cohaptic.viewer import SiteViewer
from cohaptic.viewer.headless import RawViewerClients
from cohaptic.viewer.sim_runtime import SimulatedRuntime

pytestmark = pytest.mark.timeout(120)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


@pytest.fixture()
def running():
    rt = SimulatedRuntime(load_session("two-user-prediction"), 1, scenario="push-together")
    viewer = SiteViewer(rt, port=_free_port())
    rt.start()
    viewer.start()
    yield rt, viewer
    viewer.stop()
    rt.stop()


def test_scene_follows_the_loop_only_while_someone_watches(running):
    rt, viewer = running
    time.sleep(0.5)
    assert viewer.stats()["updates"] == 0                 # nobody connected: no scene traffic
    with RawViewerClients(viewer.port, 2) as clients:
        assert _wait(lambda: viewer.stats()["clients"] == 2)
        assert _wait(lambda: viewer.stats()["updates"] > 10)
        rt.stop()                                         # freeze the loop, let the view catch up
        snap = rt.latest_snapshot()
        assert _wait(lambda: np.allclose(viewer.scene.local_box.position, snap.box_pos, atol=1e-6))
        assert np.allclose(viewer.scene.avatars[1].position, snap.hip_pos, atol=1e-6)
        assert np.allclose(viewer.scene.peer_boxes[2].position, snap.peers[0].copy_pos, atol=1e-6)
    assert min(clients.received) >= 2                     # both clients got the stream
    assert viewer.stats()["errors"] == 0, viewer.stats()["last_error"]


def test_gui_refuses_unstable_gains_and_shows_the_radius(running):
    rt, viewer = running
    panel = viewer.panel
    before = rt.session
    values = {(2, "copy_stiffness_n_per_m"): 5000.0}
    assert not panel.apply_gains(values)
    assert "Refused" in panel.refusal.content and "spectral radius" in panel.refusal.content
    assert rt.session is before
    assert panel.apply_gains(values, force=True)
    assert rt.session.gains(1, 2).copy_stiffness_n_per_m == 5000.0


def test_a_change_made_elsewhere_reaches_the_panel(running):
    rt, viewer = running
    with RawViewerClients(viewer.port, 1):
        assert _wait(lambda: len(viewer.panel.clients) == 1)
        controls = next(iter(viewer.panel.clients.values()))     # that browser's controls
        assert not viewer.panel.choose_scheme("centralized")   # refused: the box would change owner
        assert controls.scheme.value == "predictive"
        rt.apply_session_change(rt.session.with_scheme("ff-predictive"))   # e.g. through the API
        assert _wait(lambda: controls.scheme.value == "ff-predictive")
        assert "ff-predictive" in viewer.panel.session_md.content


def test_the_browser_hand_takes_the_simulated_users_place(running):
    rt, viewer = running
    target = (0.05, -0.035, 0.0)             # clear of the box and the wall
    rt.set_browser_hand(target)
    # the arm impedance (a damped spring) holds the hand at rest on its target
    assert _wait(lambda: np.linalg.norm(np.subtract(rt.latest_snapshot().hip_pos, target)) < 1e-3)
    viewer.hand.release()
    assert _wait(lambda: np.linalg.norm(np.subtract(rt.latest_snapshot().hip_pos, target)) > 5e-3)
