"""What the peer bridge needs of the site runtime, as a typed seam.

:class:`~cohaptic.site.runtime.SiteRuntime` satisfies :class:`BridgeRuntime`; tests pass a
smaller fake that steps a :class:`~cohaptic.engine.environment.SiteVE`. Every call is from the
asyncio thread and must not block.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, Callable, Protocol

from ..engine.session import Session

__all__ = ["BridgeRuntime"]


class BridgeRuntime(Protocol):
    """The runtime side of the bridge: packets out and in, horizons, session changes."""

    site_id: int
    session: Session
    rejected: Counter[str]          # rejections by reason (``peer:<reason>`` from the bridge)

    def set_outgoing_handler(self, handler: Callable[[int, bytes], None]) -> None:
        """Have ``handler(dest_site, packet_bytes)`` called for each packet the loop emits."""

    def deliver_peer_packet(self, data: bytes) -> None:
        """Hand one peer packet (as received) to the loop."""

    def reset_peer_order(self, peer_id: int) -> None:
        """``peer_id`` is a new instance: its next packet is taken whatever its number."""

    def set_prediction_horizon(self, peer_id: int, horizon_s: float) -> None:
        """Set the predictor's look-ahead for ``peer_id`` (thesis eq. 5.5)."""

    def apply_session_change(self, new_session: Session) -> Any:
        """Apply a validated session change received from a peer (may return an awaitable)."""
