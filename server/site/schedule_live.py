"""A running site following a gain schedule: the measured round trip picks the row, and
one site proposes the change to the whole mesh.

Every ``period_s`` the follower reads each link's measured round trip (the bridge's low
percentile of recent echoes, what the prediction horizon follows), takes the worst link,
and asks :class:`~cohaptic.analysis.schedule_follow.ScheduleFollower` for the row
(hysteresis inside each row's hold range; past the range, the backstop on the current
design). Only the lowest-numbered site proposes, so two sites never race with one
change; the change itself goes through ``propose`` (the session control's agreed path:
applied at every site at one tick, or nowhere). A refused change is retried after
``retry_s``. :meth:`LiveFollower.status` is what ``/api/session`` shows: the row in
force, the row wanted and why. A row's backstop is reported (``backstop_wanted``), not
engaged: an agreed change carries the scheme and gains only.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

from ..analysis.schedule import Schedule, apply_gains
from ..analysis.schedule_follow import Choice, ScheduleFollower
from ..engine.errors import CohapticError
from ..engine.session import Session

__all__ = ["FOLLOW_PERIOD_S", "RETRY_S", "SETTLE_LOOKS", "LiveFollower"]

log = logging.getLogger("cohaptic.site")

FOLLOW_PERIOD_S = 0.5
RETRY_S = 2.0
SETTLE_LOOKS = 3            # a row is proposed once it has been wanted this many looks running


class LiveFollower:
    """The schedule's side of one site (see the module docstring)."""

    def __init__(self, schedule: Schedule, site_id: int, session: Callable[[], Session],
                 measured_rtts_s: Callable[[], list[float]],
                 propose: Callable[[Session], Any], *, retry_s: float = RETRY_S,
                 settle_looks: int = SETTLE_LOOKS) -> None:
        self.follower = ScheduleFollower(schedule, session())
        self.schedule = schedule
        self.site_id = site_id
        self._session = session
        self._measured = measured_rtts_s
        self._propose = propose
        self.retry_s = retry_s
        self.settle_looks = max(1, settle_looks)
        self._same_looks = 0
        self.proposer = site_id == min(session().site_ids)
        self.wanted: Choice | None = None
        self.measured_rtt_s: float | None = None
        self.switches = 0
        self.refusals = 0
        self.last_error: str | None = None
        self._retry_at = -math.inf

    def row_in_force(self) -> int | None:
        """The row whose design the session runs now (None: no row's)."""
        s = self._session()
        fp = s.fingerprint()
        for k, row in enumerate(self.schedule.rows):
            if apply_gains(s, row.design.scheme, row.design.gains).fingerprint() == fp:
                return k
        return None

    def measured(self) -> list[float]:
        """Every link's measured round trip now (read it where the bridge runs)."""
        return list(self._measured())

    def step(self, now_s: float | None = None, rtts_s: list[float] | None = None) -> Session | None:
        """One look at the measured round trip (``rtts_s``, else :meth:`measured`); the
        session proposed, if any (this call blocks while the change is agreed: run it off
        the event loop)."""
        now = time.monotonic() if now_s is None else now_s
        got = self.measured() if rtts_s is None else rtts_s
        rtts = [r for r in got if r is not None and math.isfinite(r) and r >= 0]
        if not rtts:
            return None
        rtt = max(rtts)
        self.measured_rtt_s = rtt
        in_force = self.row_in_force()
        if self.follower.active is None and in_force is not None:
            self.follower.active = Choice(in_force, self.schedule.rows[in_force].backstop,
                                          "the session runs this row's design")
        choice = self.follower.choose(rtt)
        same = self.wanted is not None and self.wanted.row == choice.row
        self._same_looks = self._same_looks + 1 if same else 1
        self.wanted = choice
        if (not self.proposer or choice.row is None or now < self._retry_at
                or self._same_looks < self.settle_looks):
            return None     # a spike (a stalled process's late echoes) is not a new row
        current = self._session()
        row = self.schedule.rows[choice.row]
        new = apply_gains(current, row.design.scheme, row.design.gains)
        if new.fingerprint() == current.fingerprint():
            self.follower.active = choice
            return None
        try:
            self._propose(new)
        except CohapticError as exc:
            self.refusals += 1
            self._retry_at = now + self.retry_s
            if str(exc) != self.last_error:
                log.warning("site %d: schedule row %d not applied: %s", self.site_id,
                            choice.row + 1, exc)
            self.last_error = str(exc)
            return None
        self.follower.active = choice
        self.switches += 1
        self.last_error = None
        log.info("site %d: schedule: %s", self.site_id, choice.reason)
        return new

    def status(self) -> dict[str, Any]:
        """The ``schedule`` part of ``/api/session``."""
        k = self.row_in_force()
        w = self.wanted
        return {
            "session": self.schedule.session_name, "rows": len(self.schedule.rows),
            "row": None if k is None else k + 1,
            "band": None if k is None else self.schedule.rows[k].describe(),
            "wanted_row": None if w is None or w.row is None else w.row + 1,
            "backstop_wanted": bool(w and w.backstop),
            "why": w.reason if w else "no round trip measured yet",
            "measured_rtt_ms": None if self.measured_rtt_s is None else self.measured_rtt_s * 1e3,
            "proposer": self.proposer, "switches": self.switches, "refusals": self.refusals,
            "last_error": self.last_error,
        }
