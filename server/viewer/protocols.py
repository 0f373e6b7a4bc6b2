"""What the viewer needs of the site it shows, as typed seams.

:class:`ViewerRuntime` is satisfied by the site's
:class:`~cohaptic.site.runtime.SiteRuntime`, by the viewer process's
:class:`~cohaptic.viewer.remote.RemoteRuntime` (the same calls over a socket) and by the
offline :class:`~cohaptic.viewer.sim_runtime.SimulatedRuntime`. The link table reads a
:class:`LinkStatusSource` (the peer bridge, or its remote stand-in), passed explicitly.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, Protocol, Sequence

from ..engine.session import Session
from ..engine.environment import SiteSnapshot

__all__ = ["ViewerRuntime", "LinkStatusSource", "HostRuntime"]


class ViewerRuntime(Protocol):
    """The runtime as the viewer sees it: read the snapshot, steer the hand, change the
    session, record."""

    site_id: int

    @property
    def session(self) -> Session:
        """The session in force (replaced by a live change)."""

    def latest_snapshot(self) -> SiteSnapshot | None:
        """The newest snapshot the loop published, never blocking; None before the first."""

    def set_browser_hand(self, position_m: Sequence[float] | None) -> None:
        """Drive the HIP with the gizmo at ``position_m``; ``None`` releases it."""

    def apply_session_change(self, new_session: Session) -> Any:
        """Apply an already validated scheme/gain change."""

    def recording_start(self, path: str) -> None:
        """Start recording the trace to ``path``."""

    def recording_stop(self) -> dict[str, Any]:
        """Stop recording; where the file went and how many rows."""


class HostRuntime(ViewerRuntime, Protocol):
    """The site-process side of a viewer in its own process also needs the snapshot
    block's name and the rejection counters."""

    rejected: Counter[str]

    @property
    def snapshot_name(self) -> str | None:
        """The loop's snapshot block in shared memory; None while the loop is not running."""


class LinkStatusSource(Protocol):
    """The link table's rows (``PeerBridge.peers_status``)."""

    def peers_status(self) -> list[dict[str, Any]]:
        """One row per session peer (``GET /api/peers``)."""
