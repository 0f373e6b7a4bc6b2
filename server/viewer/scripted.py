"""A runtime whose snapshots the caller sets: the viewer without a loop, frame by frame.

The benchmark (``bench.bench_viewer --frame-cost``) and the wire tests drive a
:class:`~cohaptic.viewer.SiteViewer` started without its thread: they publish a snapshot
here (:meth:`ScriptedRuntime.publish`), call ``viewer.frame``, and know exactly which
values every node must have been sent, with no clock and no physics in between.
:func:`moving_snapshot` makes the k-th snapshot of a scene where every node moves.
"""

from __future__ import annotations

import math
import threading
from typing import Any, Sequence

from ..engine.session import Session
from ..engine.environment import PeerSnapshot, SiteSnapshot

__all__ = ["ScriptedRuntime", "moving_snapshot"]

_Z = (0.0, 0.0, 0.0)


def moving_snapshot(session: Session, site_id: int, k: int) -> SiteSnapshot:
    """Snapshot ``k`` of site ``site_id``: every position 0.2-1 mm away from snapshot
    k − 1 (well outside the viewer's dead-band), every force shown and changing."""
    s = math.sin(0.05 * k)
    c = math.cos(0.05 * k)
    peers = tuple(
        PeerSnapshot(site_id=j, copy_pos=(0.001 * n + 0.004 * s, 0.004 * c, 0.0), copy_vel=_Z,
                     hip_pos=(0.02 * c, 0.03 + 0.01 * s, 0.001 * n), weight=1.0, age_s=0.09,
                     extrapolating=False, prediction_horizon_s=0.088,
                     coupling_force=(0.2 * s, 0.5 + 0.3 * c, 0.0))
        for n, j in enumerate(session.peers(site_id), start=1))
    return SiteSnapshot(
        site_id=site_id, tick=k, time_s=0.02 * k, scheme=session.scheme,
        box_pos=(0.005 * s, 0.01 * c, 0.0), box_vel=_Z, hip_pos=(0.02 * s, -0.012 - 0.01 * c, 0.0),
        hip_vel=_Z, user_force=(0.3 * c, -0.8 + 0.4 * s, 0.0), local_force=_Z, sync_force=_Z,
        wall_force=_Z, contact=True, wall_contact=False, force_clipped=False,
        predicted_pos=(0.005 * s, 0.012 * c, 0.0), peers=peers)


class ScriptedRuntime:
    """A :class:`~cohaptic.viewer.protocols.ViewerRuntime` that serves what was published."""

    def __init__(self, session: Session, site_id: int) -> None:
        self.session = session
        self.site_id = site_id
        self._lock = threading.Lock()
        self._snap: SiteSnapshot | None = None
        self.hand: tuple[float, float, float] | None = None

    def publish(self, snap: SiteSnapshot) -> None:
        """Make ``snap`` the latest snapshot (as the loop publishing a tick)."""
        with self._lock:
            self._snap = snap

    def latest_snapshot(self) -> SiteSnapshot | None:
        with self._lock:
            return self._snap

    def set_browser_hand(self, position_m: Sequence[float] | None) -> None:
        self.hand = None if position_m is None else tuple(float(c) for c in position_m)

    def apply_session_change(self, new_session: Session) -> None:
        self.session = new_session

    def recording_start(self, path: str) -> None:
        raise RuntimeError("a scripted runtime does not record")

    def recording_stop(self) -> dict[str, Any]:
        raise RuntimeError("a scripted runtime does not record")
