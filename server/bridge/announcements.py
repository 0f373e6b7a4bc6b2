"""Live session changes flooded between sites, as a pure decision.

A change (scheme, gains) validated at one site is announced to its peers as a JSON
``session`` control frame carrying a unique id; each site applies an announcement once and
forwards it once to its other peers, so every site sees every change whatever the topology
(full mesh or star). :class:`AnnouncementFlood` makes the announcements and decides what to
do with one received; ``bridge.py`` does the sending and the applying.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass
from typing import Any

from ..engine.errors import SessionError
from ..engine.session import Session, parse_session

__all__ = ["SEEN_ANNOUNCEMENTS", "Verdict", "AnnouncementFlood"]

SEEN_ANNOUNCEMENTS = 256        # ids remembered, far more than changes in flight


@dataclass(frozen=True)
class Verdict:
    """What to do with one received announcement. ``reject`` is the rejection reason to
    count (nothing else happens); otherwise ``forward`` is the text to flood to the other
    connected peers (``None`` for an already-seen id) and ``apply`` the new session to
    apply here (``None`` when it is the session already in force)."""

    reject: str | None = None
    forward: str | None = None
    apply: Session | None = None


class AnnouncementFlood:
    """The announcement ids this site has made and seen."""

    def __init__(self, site_id: int, boot: str) -> None:
        self.site_id = site_id
        self.boot = boot             # distinguishes this process's ids from a restarted one's
        self.announcements = 0
        self.seen: deque[str] = deque(maxlen=SEEN_ANNOUNCEMENTS)

    def announce(self, session: Session) -> str:
        """The control frame announcing ``session`` (already applied here), remembered as
        seen so that its echo from a peer is dropped."""
        self.announcements += 1
        msg_id = f"{self.site_id}:{self.boot}:{self.announcements}"
        self.seen.append(msg_id)
        return json.dumps({"type": "session", "id": msg_id, "origin": self.site_id,
                           "fingerprint": session.fingerprint(), "session": session.to_dict()})

    def decide(self, msg: dict[str, Any], current: Session) -> Verdict:
        """Judge a received ``session`` frame against the session in force: malformed,
        invalid, a fingerprint that does not match its content, or a different set of
        sites or peers is rejected; a new id is forwarded, and applied if it changes
        anything."""
        msg_id, doc, fp = msg.get("id"), msg.get("session"), msg.get("fingerprint")
        if not isinstance(msg_id, str) or not isinstance(doc, dict) or not isinstance(fp, str):
            return Verdict(reject="malformed")
        if msg_id in self.seen:
            return Verdict()
        self.seen.append(msg_id)
        try:
            new = parse_session(doc)
        except (SessionError, TypeError, ValueError, KeyError):
            return Verdict(reject="session_invalid")
        if new.fingerprint() != fp:
            return Verdict(reject="session_fingerprint")
        if (set(new.site_ids) != set(current.site_ids)
                or set(new.peers(self.site_id)) != set(current.peers(self.site_id))):
            return Verdict(reject="session_structure")
        return Verdict(forward=json.dumps(msg),
                       apply=None if fp == current.fingerprint() else new)
