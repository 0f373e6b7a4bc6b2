"""What viser actually sends is what the loop's snapshots say, live and to a late joiner.

The viewer draws by hand here (``SiteViewer.start(thread=False)``, then ``frame``) from a
:class:`ScriptedRuntime`, so each test knows exactly which snapshots were drawn. A
wire-protocol client (:mod:`viewer_wire`: the frames viser sends, msgpack and the binary
buffers of points and plot data decoded) must receive, for every node, the snapshot's
value; trails of the last snapshots; plots of the recorded window; and a client that
connects afterwards must be replayed the same current state. Each check waits for the
value with a generous timeout (never a sleep): a wrong value fails by timing out. Both
write paths are checked: the direct writes and viser's public setters (the fallback).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from cohaptic.engine import load_session
from cohaptic.engine.environment import SiteSnapshot
from cohaptic.viewer import SiteViewer
from cohaptic.viewer.direct_writes import DEADBAND_M, DirectWrites
from cohaptic.viewer.scene import TRAIL_SAMPLES, arrow_segment
from cohaptic.viewer.scripted import ScriptedRuntime, moving_snapshot
from site_helpers import free_port, wait_until
from viewer_wire import WireViewerClient

pytestmark = pytest.mark.timeout(240)

WAIT_S = 60.0          # generous: a loaded 2-core machine running the whole suite


@pytest.fixture(params=[True, False], ids=["direct", "public-setters"])
def drawn(request):
    """A thread-less viewer of site 1 of ``three-user`` (two peers) and its runtime."""
    session = load_session("three-user")
    runtime = ScriptedRuntime(session, 1)
    viewer = SiteViewer(runtime, port=free_port(), direct_writes=request.param)
    viewer.start(thread=False)
    assert viewer.writes.direct is request.param
    yield viewer, runtime, session
    viewer.stop()


def _expected_nodes(snap: SiteSnapshot) -> dict[str, tuple[float, float, float]]:
    """Every moving node's position in ``snap``."""
    out = {"/copies/local": snap.box_pos, "/copies/transmitted": snap.predicted_pos,
           "/avatars/site1": snap.hip_pos}
    for p in snap.peers:
        out[f"/copies/site{p.site_id}"] = p.copy_pos
        out[f"/avatars/site{p.site_id}"] = p.hip_pos
    return out


def _expected_trail(start, positions) -> np.ndarray:
    """The trail segments of the last TRAIL_SAMPLES of ``start`` * n + ``positions``."""
    pts = np.asarray([start] * TRAIL_SAMPLES + list(positions), dtype=np.float32)[-TRAIL_SAMPLES:]
    return np.stack([pts[:-1], pts[1:]], axis=1)


def _expected_trails(session, snaps: list[SiteSnapshot]) -> dict[str, np.ndarray]:
    box0 = session.box.initial_position_m
    out = {"/trails/site1": _expected_trail(box0, [s.hip_pos for s in snaps]),
           "/trails/box": _expected_trail(box0, [s.box_pos for s in snaps])}
    for j in session.peers(1):
        out[f"/trails/site{j}"] = _expected_trail(
            box0, [next(p.hip_pos for p in s.peers if p.site_id == j) for s in snaps])
    return out


def _expected_arrows(snap: SiteSnapshot) -> dict[str, np.ndarray]:
    out = {"/forces/user": arrow_segment(snap.hip_pos, snap.user_force)}
    for p in snap.peers:
        out[f"/forces/coupling{p.site_id}"] = arrow_segment(snap.box_pos, p.coupling_force)
    return out


def _expected_plots(snaps: list[SiteSnapshot], capacity: int) -> dict[str, tuple]:
    """The three plots' data (x first) for the recorded window of ``snaps``."""
    w = snaps[-capacity:]
    t = np.array([s.time_s for s in w])
    peer_y = [[p.copy_pos[1] * 1e3 for p in s.peers] for s in w]
    gaps = [[1e3 * float(np.linalg.norm(np.subtract(p.copy_pos, s.box_pos))) for p in s.peers]
            for s in w]
    return {
        "copy position y (mm)": (t, np.array([s.box_pos[1] * 1e3 for s in w]),
                                 *np.array(peer_y).T),
        "copy discrepancy (mm)": (t, *np.array(gaps).T),
        "force rendered to user 1 (N)": (
            t, np.array([s.user_force[1] for s in w]),
            np.array([float(np.linalg.norm(s.user_force)) for s in w])),
    }


def _mismatches(client: WireViewerClient, session, snaps: list[SiteSnapshot],
                capacity: int, *, plots: bool) -> list[str]:
    """What ``client`` holds that differs from what ``snaps`` say (empty: all equal)."""
    bad = []
    last = snaps[-1]
    for name, pos in _expected_nodes(last).items():
        got = client.position(name)
        if got is None or not np.allclose(got, pos, rtol=0.0, atol=1e-12):
            bad.append(f"{name}: position {got} != {pos}")
    for name, seg in {**_expected_trails(session, snaps), **_expected_arrows(last)}.items():
        got = client.segments(name)
        if got is None or got.shape != seg.shape or not np.array_equal(got, seg):
            bad.append(f"{name}: points {None if got is None else got.reshape(-1)[:6]} != "
                       f"{seg.reshape(-1)[:6]}")
    if plots:
        for title, data in _expected_plots(snaps, capacity).items():
            got = client.plot(title)
            if got is None or len(got) != len(data) or not all(
                    g.shape == d.shape and np.allclose(g, d, rtol=1e-12, atol=1e-12)
                    for g, d in zip(got, data)):
                bad.append(f"plot {title!r}: {None if got is None else [g[-2:] for g in got]} "
                           f"!= {[d[-2:] for d in data]}")
    return bad


def _wait_equal(client: WireViewerClient, session, snaps, capacity, *, plots: bool,
                who: str) -> None:
    found: list[str] = []

    def equal() -> bool:
        found[:] = _mismatches(client, session, snaps, capacity, plots=plots)
        return not found

    try:
        wait_until(equal, WAIT_S, who)
    except AssertionError:
        raise AssertionError(f"{who} (client error {client.error}): " + "; ".join(found[:6]))


def test_a_live_and_a_late_client_receive_the_snapshots_values(drawn):
    viewer, runtime, session = drawn
    capacity = viewer.panel.history.capacity
    snaps: list[SiteSnapshot] = []
    with WireViewerClient(viewer.port) as live:
        wait_until(lambda: viewer.server.get_clients(), WAIT_S, "the live client did not connect")
        live.wait_for("Scheme", WAIT_S)            # the initial scene and panel arrived
        tick = 0
        for k in range(1, 61):                     # each frame checked as it arrives
            snaps.append(moving_snapshot(session, 1, k))
            runtime.publish(snaps[-1])
            tick = viewer.frame(tick)
            assert tick == k
            if k % 10 == 0:
                assert viewer.push_plots()
            _wait_equal(live, session, snaps, capacity, plots=k % 10 == 0,
                        who=f"live client, frame {k}")
        with WireViewerClient(viewer.port) as late:   # replayed, no frame drawn since
            _wait_equal(late, session, snaps, capacity, plots=True, who="late-joining client")
    assert viewer.errors == 0


def test_a_node_inside_the_dead_band_is_not_sent_again(drawn):
    viewer, runtime, session = drawn
    with WireViewerClient(viewer.port) as client:
        wait_until(lambda: viewer.server.get_clients(), WAIT_S, "the client did not connect")
        first = moving_snapshot(session, 1, 1)
        runtime.publish(first)
        viewer.frame(0)
        wait_until(lambda: client.position("/avatars/site1") == tuple(first.hip_pos), WAIT_S,
                   "the avatar was not drawn")
        sent = client.count("SetPositionMessage", "/avatars/site1")
        # the hand creeps by 0.6 dead-bands a frame, the box moves by a millimetre
        hip = np.asarray(first.hip_pos)
        for k in range(2, 5):
            hip = hip + (0.6 * DEADBAND_M, 0.0, 0.0)
            box = (first.box_pos[0], first.box_pos[1] + 1e-3 * k, first.box_pos[2])
            snap = _replace(moving_snapshot(session, 1, 1), tick=k, box_pos=box,
                            hip_pos=tuple(hip))
            runtime.publish(snap)
            viewer.frame(k - 1)
            # the box trail is the frame's last node: once it is here, so is the avatar
            wait_until(lambda: _close(client.segments("/trails/box"), box), WAIT_S,
                       f"frame {k} did not arrive")
            moved = np.linalg.norm(hip - np.asarray(first.hip_pos))
            expect = sent if moved < DEADBAND_M else sent + 1
            assert client.count("SetPositionMessage", "/avatars/site1") == expect, (k, moved)
            if moved >= DEADBAND_M:                 # sent: the exact value, from then on held
                assert client.position("/avatars/site1") == tuple(hip)
                first = snap
                sent += 1
        assert client.count("SetPositionMessage", "/copies/site2") == 1   # peers never moved
    assert viewer.writes.held > 0


def _replace(snap: SiteSnapshot, **kw) -> SiteSnapshot:
    import dataclasses

    return dataclasses.replace(snap, **kw)


def _close(segments: np.ndarray | None, pos) -> bool:
    return segments is not None and bool(
        np.allclose(segments[-1, 1], np.asarray(pos, dtype=np.float32), rtol=0.0, atol=1e-9))


def test_plots_are_pushed_only_while_a_client_is_connected(drawn):
    viewer, runtime, session = drawn
    runtime.publish(moving_snapshot(session, 1, 1))
    viewer.frame(0)
    runtime.publish(moving_snapshot(session, 1, 2))
    viewer.frame(1)
    assert viewer.push_plots() is False and viewer.plot_pushes == 0
    assert viewer.panel.history.count == 2            # the window is kept all the same
    with WireViewerClient(viewer.port):
        wait_until(lambda: viewer.server.get_clients(), WAIT_S, "the client did not connect")
        assert viewer.push_plots() is True and viewer.plot_pushes == 1


def test_unexpected_viser_internals_fall_back_to_the_public_setters_once(caplog):
    """A handle without the internals the direct writes use (a future viser): one warning,
    and every write then goes through the public setter."""

    class Node:
        position = (0.0, 0.0, 0.0)

    writes = DirectWrites()
    assert writes.direct
    with caplog.at_level(logging.WARNING, logger="cohaptic.viewer"):
        writes.adopt(Node(), "position")
        writes.adopt(Node(), "points")
    assert not writes.direct and "public setters" in caplog.text
    assert len([r for r in caplog.records if "internals" in r.getMessage()]) == 1
    node = Node()
    assert writes.position(node, (1.0, 2.0, 3.0)) and node.position == (1.0, 2.0, 3.0)
    assert not writes.position(node, (1.0, 2.0, 3.0 + 0.5 * DEADBAND_M))
