"""One change at every site or none: a vote over the mesh, then one announced tick.

A live change (scheme, gains) is proposed by one site, voted on by every site of the
session after the same validation the proposer ran, and applied everywhere at one future
tick of the shared clock (control periods since the Unix epoch), or nowhere. Four control
frames carry it on ``/ws/peer``, each flooded once to every site whatever the topology:
``propose`` (the new session, its fingerprint and the one it replaces), ``vote`` (ok or a
reason), ``commit`` (the tick) and ``abort`` (a reason). A refusal, a vote missing at the
deadline or a link lost before the commit aborts it everywhere. :class:`ChangeAgreement`
is the pure bookkeeping (no I/O, times passed in); the site drives it
(``cohaptic.site.session_control``) and the bridge carries its frames.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from ..engine.errors import CohapticError, SessionError
from ..engine.session import Session, parse_session

__all__ = ["AGREEMENT_TYPES", "VOTE_TIMEOUT_S", "APPLY_LEAD_S", "ChangeRefused",
           "live_change_problem", "live_change", "apply_tick", "tick_time_unix_s",
           "Proposal", "Received", "ChangeAgreement"]

AGREEMENT_TYPES = ("propose", "vote", "commit", "abort")
VOTE_TIMEOUT_S = 60.0       # a vote waits for the voter's stability check (seconds under load)
APPLY_LEAD_S = 0.3          # the commit names a tick this far ahead: every site hears it first
VOTER_SLACK_S = 2.0
SEEN_FRAMES = 1024          # flooded frames remembered (echoes are dropped)


class ChangeRefused(CohapticError):
    """A change not agreed: ``status`` is the HTTP status (503 when a link is down or a
    vote is missing, 409 when a site refused it), ``reason`` one plain line."""

    def __init__(self, status: int, reason: str, spectral_radius: float | None = None) -> None:
        self.status = status
        self.reason = reason
        self.spectral_radius = spectral_radius
        super().__init__(reason)


# ---------------------------------------------------------------- what may change live
def _gains_only(old: Session, new: Session) -> Session:
    """``old`` with ``new``'s scheme, local couplers and pair gains, nothing else."""
    local = {s.site_id: s for s in new.sites}
    sites = tuple(dataclasses.replace(
        s, local_stiffness_n_per_m=local[s.site_id].local_stiffness_n_per_m,
        local_damping_n_s_per_m=local[s.site_id].local_damping_n_s_per_m) for s in old.sites)
    links = tuple(dataclasses.replace(ln, gains_at_a=new.gains(ln.a, ln.b),
                                      gains_at_b=new.gains(ln.b, ln.a)) for ln in old.links)
    return dataclasses.replace(old, scheme=new.scheme, sites=sites, links=links)


def live_change_problem(old: Session, new: Session) -> str | None:
    """Why ``new`` cannot replace the running ``old``, or None: only the scheme, the
    local couplers and the pair gains may change live (masses, force limits, periods,
    the box, sites and links are fixed while the sites run), and never to or from
    ``centralized`` (the box would change owner)."""
    if set(new.site_ids) != set(old.site_ids):
        return "the sites differ from the running session's"
    if {frozenset((ln.a, ln.b)) for ln in new.links} != {frozenset((ln.a, ln.b)) for ln in old.links}:
        return "the links differ from the running session's"
    if (new.scheme == "centralized") != (old.scheme == "centralized"):
        return "a running session cannot switch to or from centralized"
    ends = {frozenset((ln.a, ln.b)): ln for ln in old.links}
    if any((ends[frozenset((ln.a, ln.b))].a, ends[frozenset((ln.a, ln.b))].b) != (ln.a, ln.b)
           for ln in new.links):
        return "the links differ from the running session's"
    # the channels (delays, loss) are each site's own, measured, not agreed
    same_channels = dataclasses.replace(new, name=old.name, description=old.description, links=tuple(
        dataclasses.replace(ln, forward=ends[frozenset((ln.a, ln.b))].forward,
                            reverse=ends[frozenset((ln.a, ln.b))].reverse) for ln in new.links))
    if (_gains_only(old, new).to_dict() != same_channels.to_dict()
            or _gains_only(old, new).fingerprint() != new.fingerprint()):
        return "only the scheme and gains may change live (masses, limits, periods and the box are fixed)"
    return None


def live_change(old: Session, new: Session) -> Session:
    """``new``'s scheme and gains on the running ``old`` (its delays kept); raises
    :class:`SessionError` naming what may not change."""
    problem = live_change_problem(old, new)
    if problem is not None:
        raise SessionError("session", problem)
    return _gains_only(old, new).replace()


# ---------------------------------------------------------------- the shared tick
def apply_tick(now_unix_s: float, period_s: float, lead_s: float = APPLY_LEAD_S) -> int:
    """The first tick (control periods since the epoch) at least ``lead_s`` ahead."""
    return int(math.ceil((now_unix_s + lead_s) / period_s))


def tick_time_unix_s(tick: int, period_s: float) -> float:
    """When ``tick`` starts on the shared (Unix) clock."""
    return tick * period_s


# ---------------------------------------------------------------- the bookkeeping
@dataclass
class Proposal:
    """One change in flight, as this site sees it."""

    pid: str
    origin: int
    base: str                      # the fingerprint it replaces
    session: Session
    deadline_s: float              # monotonic: votes (or the commit) must be in by then
    votes: dict[int, str | None] = field(default_factory=dict)   # site -> None (ok) or reason
    tick: int | None = None        # set by the commit
    outcome: str | None = None     # "commit" or the abort reason
    unavailable: bool = False      # refused for a link down or a change in flight (retry later)


@dataclass(frozen=True)
class Received:
    """What one received agreement frame asks of the site. ``reject`` names a frame to
    count and drop; ``forward`` is the text to flood on; ``vote_on`` a new proposal to
    validate and vote on; ``commit``/``aborted`` a proposal decided."""

    reject: str | None = None
    forward: str | None = None
    vote_on: Proposal | None = None
    commit: Proposal | None = None
    aborted: Proposal | None = None
    decided: Proposal | None = None     # the proposer's: every vote in, or one refused


class ChangeAgreement:
    """The proposals this site has made and seen (pure: times are arguments)."""

    def __init__(self, site_id: int, site_ids: tuple[int, ...], boot: str) -> None:
        self.site_id = site_id
        self.site_ids = tuple(site_ids)
        self.boot = boot
        self.made = 0
        self.pending: dict[str, Proposal] = {}
        self._seen: deque[str] = deque(maxlen=SEEN_FRAMES)
        self._seen_set: set[str] = set()
        self.counts: dict[str, int] = {"proposed": 0, "committed": 0, "aborted": 0}

    # ---- frames
    def _remember(self, key: str) -> bool:
        """True the first time ``key`` is seen."""
        if key in self._seen_set:
            return False
        if len(self._seen) == self._seen.maxlen:
            self._seen_set.discard(self._seen[0])
        self._seen.append(key)
        self._seen_set.add(key)
        return True

    def _frame(self, msg: dict[str, Any]) -> str:
        self._remember(_key(msg))
        return json.dumps(msg)

    def busy(self) -> Proposal | None:
        """The undecided proposal in flight, if any (one at a time)."""
        return next((p for p in self.pending.values() if p.outcome is None), None)

    def propose(self, base: Session, new: Session, now_s: float,
                timeout_s: float = VOTE_TIMEOUT_S) -> tuple[Proposal, str]:
        """A proposal of ``new`` to replace ``base`` (this site votes yes on its own)."""
        self.made += 1
        self.counts["proposed"] += 1
        pid = f"{self.site_id}:{self.boot}:{self.made}"
        p = Proposal(pid, self.site_id, base.fingerprint(), new, now_s + timeout_s)
        p.votes[self.site_id] = None
        self.pending[pid] = p
        return p, self._frame({"type": "propose", "id": pid, "origin": self.site_id,
                               "base": p.base, "fingerprint": new.fingerprint(),
                               "session": new.to_dict(), "timeout_s": timeout_s})

    def vote(self, p: Proposal, problem: str | None, unavailable: bool = False) -> str:
        """This site's vote on ``p`` (None: ok); a refusal aborts it here at once.
        ``unavailable``: refused for now (a link down, another change in flight), not
        for what the change is."""
        p.votes[self.site_id] = problem
        if problem is not None:
            p.unavailable = p.unavailable or unavailable
            self._abort(p, f"site {self.site_id} refused: {problem}")
        return self._frame({"type": "vote", "id": p.pid, "site": self.site_id,
                            "ok": problem is None, "reason": problem,
                            "unavailable": bool(unavailable)})

    def commit(self, p: Proposal, tick: int) -> str:
        """The proposer's commit of ``p`` at ``tick``."""
        p.tick, p.outcome = tick, "commit"
        self.counts["committed"] += 1
        return self._frame({"type": "commit", "id": p.pid, "tick": tick})

    def abort(self, p: Proposal, reason: str) -> str:
        """Abort ``p`` here and tell every site."""
        self._abort(p, reason)
        return self._frame({"type": "abort", "id": p.pid, "reason": reason})

    def _abort(self, p: Proposal, reason: str) -> None:
        if p.outcome is None:
            p.outcome = reason
            self.counts["aborted"] += 1

    def all_voted(self, p: Proposal) -> bool:
        """Every site of the session has voted yes."""
        return all(p.votes.get(s, "missing") is None for s in self.site_ids)

    def receive(self, msg: dict[str, Any], current: Session, now_s: float) -> Received:
        """Judge one received agreement frame (already parsed; ``msg["type"]`` is one
        of :data:`AGREEMENT_TYPES`)."""
        kind, pid = msg.get("type"), msg.get("id")
        if not isinstance(pid, str) or len(pid) > 100:
            return Received(reject="agreement_malformed")
        if not self._remember(_key(msg)):
            return Received()
        forward = json.dumps(msg)
        if kind == "propose":
            return self._on_propose(msg, pid, current, now_s, forward)
        p = self.pending.get(pid)
        if p is None:
            return Received(forward=forward)          # not ours to judge; pass it on
        if kind == "vote":
            site, ok, reason = msg.get("site"), msg.get("ok"), msg.get("reason")
            if site not in self.site_ids or not isinstance(ok, bool):
                return Received(reject="agreement_malformed")
            p.votes[site] = None if ok else str(reason or "refused")[:300]
            if not ok and p.outcome is None:
                p.unavailable = msg.get("unavailable") is True
            if p.origin != self.site_id or p.outcome is not None:
                if not ok:
                    self._abort(p, f"site {site} refused: {p.votes[site]}")
                return Received(forward=forward)
            if not ok:
                self._abort(p, f"site {site} refused: {p.votes[site]}")
                return Received(forward=forward, decided=p)
            return Received(forward=forward, decided=p if self.all_voted(p) else None)
        if kind == "commit":
            tick = msg.get("tick")
            if isinstance(tick, bool) or not isinstance(tick, int) or msg.get("id") != p.pid:
                return Received(reject="agreement_malformed")
            if p.outcome is not None:                 # aborted here first: stays aborted
                return Received(forward=forward)
            p.tick, p.outcome = tick, "commit"
            self.counts["committed"] += 1
            return Received(forward=forward, commit=p)
        reason = str(msg.get("reason") or "aborted")[:300]
        was_open = p.outcome is None
        self._abort(p, reason)
        return Received(forward=forward, aborted=p if was_open else None,
                        decided=p if was_open and p.origin == self.site_id else None)

    def _on_propose(self, msg: dict[str, Any], pid: str, current: Session, now_s: float,
                    forward: str) -> Received:
        origin, doc, fp, base = msg.get("origin"), msg.get("session"), msg.get("fingerprint"), msg.get("base")
        timeout = msg.get("timeout_s", VOTE_TIMEOUT_S)
        if (origin not in self.site_ids or origin == self.site_id or not isinstance(doc, dict)
                or not isinstance(fp, str) or not isinstance(base, str)
                or isinstance(timeout, bool) or not isinstance(timeout, (int, float))
                or not 0.0 < timeout <= 120.0):
            return Received(reject="agreement_malformed")
        try:
            new = parse_session(doc)
        except (SessionError, TypeError, ValueError, KeyError):
            return Received(reject="session_invalid")
        if new.fingerprint() != fp:
            return Received(reject="session_fingerprint")
        # a voter waits a little longer than the proposer, which decides first
        p = Proposal(pid, origin, base, new, now_s + float(timeout) + VOTER_SLACK_S)
        self.pending[pid] = p
        return Received(forward=forward, vote_on=p)

    # ---- time and links
    def expire(self, now_s: float) -> list[Proposal]:
        """Proposals past their deadline without an outcome: aborted here (the caller
        tells the others); decided ones are forgotten a while later."""
        out = []
        for pid, p in list(self.pending.items()):
            if p.outcome is None and now_s > p.deadline_s:
                self._abort(p, "a vote was missing at the deadline")
                out.append(p)
            elif p.outcome is not None and now_s > p.deadline_s + 60.0:
                del self.pending[pid]
        return out

    def link_lost(self, peer_id: int) -> list[Proposal]:
        """A link went down: every undecided proposal is aborted here."""
        out = []
        for p in self.pending.values():
            if p.outcome is None:
                self._abort(p, f"the link to site {peer_id} was lost")
                out.append(p)
        return out


def _key(msg: dict[str, Any]) -> str:
    return f"{msg.get('type')}|{msg.get('id')}|{msg.get('site', '')}"
