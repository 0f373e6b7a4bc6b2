"""The pure engine: the local VE of each site, its synchronisation with the others, and a
deterministic multi-site simulator. No I/O, no wall clock: everything advances by fixed
control periods, so it runs faster than real time and gives the same answer twice."""

from .errors import CohapticError, PacketError, SessionError
from .session import (
    PRESETS,
    SCHEMES,
    BoxConfig,
    ChannelConfig,
    LinkConfig,
    PairGains,
    Session,
    SiteConfig,
    WallConfig,
    load_session,
    parse_session,
    session_to_toml,
)

__all__ = [
    "CohapticError", "PacketError", "SessionError", "PRESETS", "SCHEMES", "BoxConfig",
    "ChannelConfig", "LinkConfig", "PairGains", "Session", "SiteConfig", "WallConfig",
    "load_session", "parse_session", "session_to_toml",
]
