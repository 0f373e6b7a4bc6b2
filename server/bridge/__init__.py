"""The peer bridge: websocket links between site servers, measured and optionally emulated.

Public surface: :class:`PeerBridge` (``bridge.py``: start, accept, dial, serve). Its parts:
the handshake (``handshake.py``), the wire frame (``frames.py``), the socket adapters
(``sockets.py``), one link's state (``link.py``), link statistics (``link_stats.py``), the
horizon controller (``horizon.py``), the session flood (``announcements.py``), the status
tables (``status.py``), the link emulator (``emulation.py``) and what the bridge needs of
the runtime (``protocols.py``).
"""

from .bridge import BridgeConfigError, PeerBridge
from .emulation import NETWORK_PROFILES

__all__ = ["PeerBridge", "BridgeConfigError", "NETWORK_PROFILES"]
