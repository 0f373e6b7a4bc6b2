"""A whole simulated session in one thread, shown as one site: the viewer without a network.

``SimulatedRuntime`` steps the engine's :class:`~cohaptic.engine.simulator.Simulator`
(every site, simulated hands, channels with the session's delays) in real time and
satisfies the viewer's :class:`~cohaptic.viewer.protocols.ViewerRuntime`. It lets a researcher
watch what a delay does to a scenario (``python -m cohaptic.viewer``), and the viewer's own
tests and screenshots run against it. The browser hand steers this site's person
(:class:`~cohaptic.engine.users.Steerable`), as the site loop does.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Sequence

from ..engine.scenarios import DEFAULT_DURATION_S, SCENARIOS, face_contact, make_behaviours
from ..engine.session import Session
from ..engine.simulator import Simulator
from ..engine.environment import SiteSnapshot
from ..engine.trace import TraceRecorder, write_csv
from ..engine.users import Steerable

__all__ = ["SimulatedRuntime"]

BATCH_S = 0.004            # the thread wakes every 4 ms and catches the simulation up
MAX_CATCH_UP_TICKS = 50    # after a stall, skip ahead rather than run faster than real time
RECORD_TICKS = 600_000     # at most 10 min of recording at 1 kHz


class SimulatedRuntime:
    """``scenario`` of ``session`` in real time, seen from ``site_id``; loops forever."""

    def __init__(self, session: Session, site_id: int, *, scenario: str = "push-together",
                 seed: int = 0, duration_s: float | None = None) -> None:
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; choose one of {SCENARIOS}")
        if site_id not in session.site_ids:
            raise ValueError(f"site {site_id} is not in session {session.name!r}")
        self.session = session
        self.site_id = site_id
        self.scenario = scenario
        self.seed = seed
        self.duration_s = duration_s or DEFAULT_DURATION_S[scenario]
        self._lock = threading.Lock()
        self._snap: SiteSnapshot | None = None
        self._target: tuple[float, float, float] | None = None
        self._pending_session: Session | None = None
        self._recorder: TraceRecorder | None = None
        self._record_path = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.restarts = 0
        self.ticks = 0
        self.skipped_ticks = 0
        self._new_sim()

    def _new_sim(self) -> None:
        s = self.session
        behaviours = make_behaviours(self.scenario, s)
        self._me = Steerable(behaviours[self.site_id])
        behaviours[self.site_id] = self._me
        offsets = {i: face_contact(s, i).offset_m for i in s.site_ids}
        self.sim = Simulator(s, behaviours, seed=self.seed, grasp_offsets=offsets)
        self._snap = self.sim.sites[self.site_id].snapshot()

    # ------------------------------------------------------------------ facade
    def latest_snapshot(self) -> SiteSnapshot | None:
        """The snapshot of the shown site after the last batch of ticks."""
        return self._snap

    def set_browser_hand(self, position_m: Sequence[float] | None) -> None:
        """Steer this site's person to ``position_m`` (the gizmo); ``None`` releases."""
        with self._lock:
            self._target = None if position_m is None else tuple(float(c) for c in position_m)

    def apply_session_change(self, new_session: Session) -> None:
        """Like ``SiteRuntime``: ``session`` is the new one at once, the sites swap it in
        (``SiteVE.apply_session``, keeping their state) on their next batch."""
        with self._lock:
            self.session = new_session
            self._pending_session = new_session

    def loop_stats(self) -> dict[str, Any]:
        """Ticks stepped, ticks skipped after stalls, scenario restarts."""
        return {"ticks": self.ticks, "skipped_ticks": self.skipped_ticks,
                "restarts": self.restarts}

    def recording_start(self, path: str) -> None:
        """Record every site's trace from now on, to ``path`` at the stop."""
        if not path:
            raise ValueError("recording needs a file path")
        with self._lock:
            self._recorder = TraceRecorder(self.session.site_ids, RECORD_TICKS)
            self._record_path = path

    def recording_stop(self) -> dict[str, Any]:
        """Write the recording as CSV; its path and row count (empty if none)."""
        with self._lock:
            rec, path = self._recorder, self._record_path
            self._recorder = None
        if rec is None:
            return {}
        out = write_csv(path, rec.columns, rec.table)
        return {"path": str(out), "rows": rec.rows}

    # ------------------------------------------------------------------ thread
    def start(self) -> None:
        """Start the simulation thread (idempotent)."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="sim-runtime", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the simulation thread and wait for it (at most 2 s)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _apply_inputs(self) -> None:
        with self._lock:
            target, pending = self._target, self._pending_session
            self._pending_session = None
        self._me.target = target
        if pending is not None:
            for site in self.sim.sites.values():
                site.apply_session(pending)

    def _run(self) -> None:
        dt = self.session.control_period_s
        t0 = time.monotonic()
        done = 0
        while not self._stop.is_set():
            due = int((time.monotonic() - t0) / dt)
            if due - done > MAX_CATCH_UP_TICKS:
                self.skipped_ticks += due - done - MAX_CATCH_UP_TICKS
                done = due - MAX_CATCH_UP_TICKS
            self._apply_inputs()
            sim = self.sim
            sites = [sim.sites[i] for i in self.session.site_ids]
            while done < due:
                sim.step()
                done += 1
                self.ticks += 1
                rec = self._recorder
                if rec is not None:
                    rec.record(sim.tick * sim.dt, sites)
            self._snap = sim.sites[self.site_id].snapshot()
            if sim.tick * sim.dt >= self.duration_s or sim.diverged():
                self.restarts += 1
                self._new_sim()
            self._stop.wait(BATCH_S)
