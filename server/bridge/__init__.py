"""The peer bridge: websocket links between site servers, measured and optionally emulated.

Public surface: :class:`PeerBridge` (``bridge.py``); the handshake (``handshake.py``), the
wire frame (``frames.py``), link statistics (``link_stats.py``) and the link emulator
(``emulation.py``) are its parts.
"""

from .bridge import BridgeConfigError, PeerBridge
from .emulation import NETWORK_PROFILES

__all__ = ["PeerBridge", "BridgeConfigError", "NETWORK_PROFILES"]
