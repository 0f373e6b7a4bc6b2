"""What a site's routes share: :class:`SiteContext`, composed once by ``cohaptic site``.

It lives apart from the app so that the routes, the fast read path and the device endpoint
import the context, not the app that composes them. The viewer is seen only through
:class:`SiteViewerHandle` (the viewer package sits above ``site/``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Awaitable, Protocol

from ..runtime import SiteRuntime

if TYPE_CHECKING:
    from ...bridge.bridge import PeerBridge
    from .http_limits import SourceLimits
    from ..session_control import SessionControl
    from .lag_probe import LagProbe
    from ..schedule_live import LiveFollower

__all__ = ["SiteContext", "SiteViewerHandle"]


class SiteViewerHandle(Protocol):
    """The site's viewer, in its own thread or its own process (``start``/``stop`` may be
    coroutines); ``stats`` feeds ``/api/metrics``."""

    def start(self) -> Awaitable[None] | None: ...

    def stop(self) -> Awaitable[None] | None: ...

    def stats(self) -> dict[str, Any]: ...


@dataclass
class SiteContext:
    """The runtime, the token and the optional parts of one site."""

    runtime: SiteRuntime
    token: str
    bridge: PeerBridge | None = None                 # when the site has peers
    viewer: SiteViewerHandle | None = None           # when the site serves a viewer
    session_control: SessionControl | None = None    # set by the app's lifespan
    lag_probe: LagProbe | None = None                # while serving
    recordings_dir: Path = field(default_factory=lambda: Path("out/recordings"))
    peer_cert_required: bool = False                 # --tls-ca: peers must show a CA certificate
    device_busy: bool = False                        # one device connection at a time
    fast_reads: int = 0                              # reads answered by the fast read path
    source_limits: SourceLimits | None = None        # what one address holds unauthenticated
    allowed_hosts: frozenset[str] = frozenset()      # --allowed-host names (security/hosts.py)
    schedule_follower: LiveFollower | None = None     # --schedule: follows the measured delay
