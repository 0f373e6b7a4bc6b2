"""The viewer's scene, plot window and control logic, without a browser.

The scene is checked through viser's server-side handles (what every client is sent);
the gain path through the same analysis the site uses to refuse unstable gains.
"""

from __future__ import annotations

import dataclasses
import math
import socket

import numpy as np
import pytest
import viser

from cohaptic.analysis import is_stable
from cohaptic.engine import load_session
from cohaptic.engine.environment import PeerSnapshot, SiteSnapshot
from cohaptic.viewer.gui import camera_pose, links_markdown
from cohaptic.viewer.history import SnapshotHistory
from cohaptic.viewer.palette import site_css, site_rgb
from cohaptic.viewer.scene import FORCE_SCALE_M_PER_N, MAX_ARROW_M, SceneView, Trail, arrow_segment
from cohaptic.viewer.session_changes import SessionChanges
from cohaptic.viewer.sim_runtime import SimulatedRuntime


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _snap(t: float = 1.0, box=(0.0, 0.01, 0.0), hip=(0.0, -0.012, 0.0), copy=(0.0, 0.004, 0.0),
          force=(0.0, -0.8, 0.0), coupling=(0.0, 0.5, 0.0), weight=1.0) -> SiteSnapshot:
    z = (0.0, 0.0, 0.0)
    peer = PeerSnapshot(site_id=2, copy_pos=copy, copy_vel=z, hip_pos=(0.0, 0.03, 0.0),
                        weight=weight, age_s=0.09, extrapolating=False,
                        prediction_horizon_s=0.088, coupling_force=coupling)
    return SiteSnapshot(site_id=1, tick=int(t * 1000), time_s=t, scheme="predictive",
                        box_pos=box, box_vel=z, hip_pos=hip, hip_vel=z, user_force=force,
                        local_force=z, sync_force=coupling, wall_force=z, contact=True,
                        wall_contact=False, force_clipped=False,
                        predicted_pos=(0.0, 0.012, 0.0), peers=(peer,))


# --------------------------------------------------------------------------- geometry
def test_arrow_has_the_force_direction_and_scaled_length():
    seg = arrow_segment((0.1, 0.2, 0.0), (3.0, 4.0, 0.0))
    assert seg.shape == (1, 2, 3)
    d = seg[0, 1] - seg[0, 0]
    assert np.allclose(seg[0, 0], (0.1, 0.2, 0.0))
    assert math.isclose(float(np.linalg.norm(d)), 5.0 * FORCE_SCALE_M_PER_N, rel_tol=1e-6)
    assert np.allclose(d / np.linalg.norm(d), (0.6, 0.8, 0.0), atol=1e-6)


def test_arrow_is_clipped_and_hidden_when_tiny_or_not_finite():
    seg = arrow_segment((0, 0, 0), (0.0, 0.0, -1e4))
    assert math.isclose(float(np.linalg.norm(seg[0, 1] - seg[0, 0])), MAX_ARROW_M, rel_tol=1e-6)
    assert seg[0, 1, 2] < 0
    assert arrow_segment((0, 0, 0), (0.001, 0.0, 0.0)) is None
    assert arrow_segment((0, 0, 0), (math.nan, 0.0, 0.0)) is None


def test_trail_keeps_the_newest_points_in_order():
    tr = Trail((0.0, 0.0, 0.0), samples=4)
    for k in range(1, 7):
        tr.add((float(k), 0.0, 0.0))
    assert tr.points()[:, 0].tolist() == [3.0, 4.0, 5.0, 6.0]
    seg = tr.segments()
    assert seg.shape == (3, 2, 3)
    assert seg[:, 0, 0].tolist() == [3.0, 4.0, 5.0] and seg[:, 1, 0].tolist() == [4.0, 5.0, 6.0]


def test_site_colours_are_distinct_and_consistent():
    assert len({site_rgb(i) for i in range(1, 9)}) == 8
    r, g, b = site_rgb(2)
    assert site_css(2) == f"#{r:02x}{g:02x}{b:02x}"
    with pytest.raises(ValueError):
        site_rgb(0)


# --------------------------------------------------------------------------- plot window
def test_history_discrepancy_is_the_distance_between_copies():
    h = SnapshotHistory([2], capacity=8)
    h.append(_snap(1.0, box=(0.0, 0.01, 0.0), copy=(0.003, 0.006, 0.0)))
    h.append(_snap(1.1, box=(0.0, 0.0, 0.0), copy=(0.0, 0.0, 0.0)))
    assert np.allclose(h.discrepancy_m()[0], [0.005, 0.0])
    assert np.allclose(h.box_y_m(), [0.01, 0.0])
    assert np.allclose(h.peer_y_m()[0], [0.006, 0.0])
    assert np.allclose(h.user_force_y_n(), [-0.8, -0.8])
    assert np.allclose(h.user_force_norm_n(), [0.8, 0.8])


def test_history_wraps_oldest_first_and_restarts_when_time_goes_back():
    h = SnapshotHistory([2], capacity=3)
    for k in range(5):
        h.append(_snap(float(k)))
    assert h.times_s().tolist() == [2.0, 3.0, 4.0]
    h.append(_snap(0.5))                       # a restarted loop
    assert h.times_s().tolist() == [0.5]


def test_history_marks_a_missing_peer_as_a_gap():
    h = SnapshotHistory([2, 3], capacity=4)
    h.append(_snap())
    assert not math.isnan(h.peer_y_m()[0, 0]) and math.isnan(h.peer_y_m()[1, 0])


# --------------------------------------------------------------------------- the scene
@pytest.fixture()
def server():
    srv = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    yield srv
    srv.stop()


def test_scene_follows_the_snapshot(server):
    session = load_session("two-user-prediction")
    view = SceneView(server.scene, session, 1)
    snap = _snap()
    view.update(snap)
    assert np.allclose(view.local_box.position, snap.box_pos)
    assert np.allclose(view.sent_box.position, snap.predicted_pos)
    assert np.allclose(view.avatars[1].position, snap.hip_pos)
    assert np.allclose(view.avatars[2].position, snap.peers[0].hip_pos)
    assert np.allclose(view.peer_boxes[2].position, snap.peers[0].copy_pos)
    # the user force arrow starts at the avatar and points along the rendered force
    pts = view.user_arrow.points
    assert view.user_arrow.visible
    assert np.allclose(pts[0, 0], snap.hip_pos, atol=1e-7)
    assert pts[0, 1, 1] < pts[0, 0, 1]
    assert view.coupling_arrows[2].visible
    assert "1000 N/m" in view.wall_label.text
    assert np.allclose(view.trail_lines[1].points[-1, 1], snap.hip_pos, atol=1e-7)


def test_scene_hides_zero_forces_and_fades_a_silent_peer(server):
    view = SceneView(server.scene, load_session("two-user-prediction"), 1)
    view.update(_snap(force=(0.0, 0.0, 0.0), coupling=(0.0, 0.0, 0.0), weight=0.0))
    assert not view.user_arrow.visible and not view.coupling_arrows[2].visible
    faded = view.peer_boxes[2].opacity
    view.update(_snap(weight=1.0))
    assert view.peer_boxes[2].opacity > faded


def test_scene_has_every_peer_of_three_sites(server):
    view = SceneView(server.scene, load_session("three-user"), 3)
    assert sorted(view.peer_boxes) == [1, 2] and sorted(view.avatars) == [1, 2, 3]


# --------------------------------------------------------------------------- panels
def test_link_table_from_the_bridge_and_from_the_snapshot():
    md = links_markdown([{"site": 2, "connected": True, "rtt_ms": 176.2, "jitter_ms": 0.5,
                          "loss": 0.01, "rx_hz": 125.0, "horizon_ms": 88.0}], None)
    assert "| 2 | yes | 176.2 ms | 0.50 ms | 1.0 % | 125 Hz | 88 ms |" in md
    md = links_markdown([], _snap())
    assert "| 2 | 1.00 | 90 ms | no | 88 ms |" in md


def test_camera_presets_look_at_the_box():
    snap = _snap()
    top, at = camera_pose("top", snap)
    assert at == snap.box_pos and top[2] - at[2] > 0.2          # above, looking down
    side, _ = camera_pose("side", snap)
    assert abs(side[0] - at[0]) > 0.2                              # along x: y runs across
    user, _ = camera_pose("user", snap)
    assert user[1] < at[1]                                         # behind site 1's hand (−y)
    with pytest.raises(ValueError):
        camera_pose("bottom", snap)


# --------------------------------------------------------------------------- gain path
def test_gain_requests_are_the_api_bodies():
    session = load_session("two-user-prediction")
    ch = SessionChanges(SimulatedRuntime(session, 1))
    g = session.gains(1, 2)
    values = {(2, "copy_stiffness_n_per_m"): g.copy_stiffness_n_per_m + 5.0,
              (2, "user_damping_n_s_per_m"): g.user_damping_n_s_per_m,
              (1, "local_damping_n_s_per_m"): 20.0}
    reqs = ch.gain_changes(session, values)
    assert reqs == [{"site": 1, "peer": 2, "copy_stiffness_n_per_m": g.copy_stiffness_n_per_m + 5.0,
                     "local_damping_n_s_per_m": 20.0}]


def test_unstable_gains_are_refused_and_stable_ones_applied():
    session = load_session("two-user-prediction")
    rt = SimulatedRuntime(session, 1)
    ch = SessionChanges(rt)
    bad = {(2, "copy_stiffness_n_per_m"): 5000.0}
    # the analysis (independently of the viewer) says these gains are unstable
    gains = dataclasses.replace(session.gains(1, 2), copy_stiffness_n_per_m=5000.0)
    link = session.links[0]
    attr = "gains_at_a" if link.a == 1 else "gains_at_b"
    unstable = session.replace(links=(dataclasses.replace(link, **{attr: gains}),))
    assert is_stable(unstable)[0] is False
    ok, message = ch.set_gains(bad)
    assert not ok and "spectral radius" in message
    assert rt.session is session                          # nothing applied
    ok, message = ch.set_gains(bad, force=True)
    assert ok and rt.session.gains(1, 2).copy_stiffness_n_per_m == 5000.0
    ok, _ = ch.set_gains({(2, "copy_stiffness_n_per_m"): 40.0})
    assert ok and rt.session.gains(1, 2).copy_stiffness_n_per_m == 40.0


def test_scheme_change_is_validated():
    rt = SimulatedRuntime(load_session("two-user-prediction"), 1)
    ch = SessionChanges(rt)
    ok, message = ch.set_scheme("centralized")
    assert not ok and "centralized" in message and rt.session.scheme == "predictive"
    ok, _ = ch.set_scheme("distributed")
    assert ok and rt.session.scheme == "distributed"
