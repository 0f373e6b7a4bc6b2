"""One recording across the session: a trial started and stopped at every site at once.

``POST /api/recording/start`` with a ``trial`` at any site names a start tick a little
ahead on the shared clock (control periods since the Unix epoch, as agreed changes do)
and floods ``{"type": "trial", "action": "start", ...}`` over the mesh like a session
announcement: every site that hears it forwards it once and starts its own recording at
that tick; ``stop`` likewise. Each site's file is its own trace (``TRIAL-siteN.csv``) with
a JSON sidecar (``TRIAL-siteN.json``): site, session, trial, the agreed ticks, two clock
anchors (loop tick and time with the host's monotonic and wall clocks, at start and
stop) and the measured offsets of the peers' monotonic clocks (the median over the
trial of one-frame estimates, sampled four times a second), from which
``cohaptic report`` aligns the sites (:mod:`cohaptic.analysis.report`).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import re
import secrets
import socket
import statistics
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable

__all__ = ["TrialRecorder", "TrialError", "START_LEAD_S", "host_id"]

log = logging.getLogger("cohaptic.site")

OFFSET_SAMPLE_S = 0.25       # the peers' clock offsets sampled this often while recording
START_LEAD_S = 0.5           # the agreed tick this far ahead: every site hears it first
MAX_LEAD_S = 10.0            # a tick further ahead (or behind) than this is refused
SEEN = 256
_TRIAL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,60}$")


class TrialError(Exception):
    """A trial request that cannot be done (``status`` is the HTTP status)."""

    def __init__(self, status: int, text: str) -> None:
        super().__init__(text)
        self.status = status


def host_id() -> str:
    """Which host (and boot) a recording's monotonic clock belongs to."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        boot = "?"
    return f"{socket.gethostname()}/{boot}"


class TrialRecorder:
    """This site's side of trial recordings (see the module docstring)."""

    def __init__(self, runtime: Any, recordings_dir: Path,
                 bridge: Callable[[], Any]) -> None:
        self.runtime = runtime
        self.recordings_dir = recordings_dir
        self.bridge = bridge
        self.trial: str | None = None
        self.path: Path | None = None
        self.meta: dict[str, Any] = {}
        self.last: dict[str, Any] | None = None
        self._seen: OrderedDict[tuple[str, str], None] = OrderedDict()
        self._pending: dict[str, asyncio.TimerHandle | None] = {}
        self._offsets: list[dict[int, float]] = []
        self._sampler: asyncio.TimerHandle | None = None

    @property
    def period_s(self) -> float:
        return float(self.runtime.session.control_period_s)

    # ------------------------------------------------------------------ requests
    def request(self, action: str, trial: str | None) -> dict[str, Any]:
        """Start (``trial`` or a fresh id) or stop (the running trial) everywhere."""
        if action == "start":
            if self.trial is not None or "start" in self._pending:
                raise TrialError(409, f"trial {self.trial or '?'} is already recording")
            trial = trial or time.strftime("trial-%Y%m%dT%H%M%S", time.gmtime()) + \
                f"-{secrets.token_hex(2)}"
            if not _TRIAL.match(trial):
                raise TrialError(422, "a trial id is letters, digits, _ . - (up to 61)")
        else:
            if self.trial is None:
                raise TrialError(409, "no trial is recording")
            if trial is not None and trial != self.trial:
                raise TrialError(409, f"the trial recording is {self.trial}, not {trial}")
            trial = self.trial
        tick = int(math.ceil((time.time() + START_LEAD_S) / self.period_s))
        msg = {"type": "trial", "action": action, "trial": trial, "tick": tick,
               "origin": self.runtime.site_id}
        self._on_loop(self._take, msg, None)
        if action == "start":
            self._pending.setdefault("start", None)    # claimed until the loop schedules it
        return {"trial": trial, "action": action, "tick": tick,
                "at_unix_s": tick * self.period_s,
                "path": str(self._path_for(trial))}

    def _on_loop(self, fn: Callable[..., None], *args: Any) -> None:
        """Run ``fn`` on the site's event loop (the API may call from a worker thread)."""
        loop = self.runtime.loop
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop or loop is None:
            fn(*args)
        else:
            loop.call_soon_threadsafe(fn, *args)

    def on_message(self, peer_id: int, msg: dict[str, Any]) -> None:
        """A trial frame from a peer (the bridge's ``on_trial``)."""
        try:
            self._take(msg, from_peer=peer_id)
        except (TrialError, KeyError, TypeError, ValueError) as exc:
            log.warning("site %d: trial frame from site %d refused: %s",
                        self.runtime.site_id, peer_id, exc)

    # ------------------------------------------------------------------ the flood
    def _take(self, msg: dict[str, Any], from_peer: int | None) -> None:
        action, trial, tick = msg["action"], msg["trial"], msg["tick"]
        if action not in ("start", "stop") or not isinstance(trial, str) \
                or not _TRIAL.match(trial) or not isinstance(tick, int):
            raise TrialError(422, "malformed trial frame")
        key = (trial, action)
        if key in self._seen:
            return
        self._seen[key] = None
        while len(self._seen) > SEEN:
            self._seen.popitem(last=False)
        bridge = self.bridge()
        if bridge is not None:
            bridge.send_control(json.dumps(msg), exclude=from_peer)
        delay = tick * self.period_s - time.time()
        if not -MAX_LEAD_S < delay < MAX_LEAD_S:
            raise TrialError(422, f"trial {trial} {action} tick is {delay:+.1f} s away")
        loop = asyncio.get_running_loop()
        self._pending[action] = loop.call_later(max(0.0, delay), self._at_tick, action,
                                                trial, tick)

    def _at_tick(self, action: str, trial: str, tick: int) -> None:
        self._pending.pop(action, None)
        try:
            if action == "start":
                self._begin(trial, tick)
            elif self.trial == trial:
                self._end(tick)
        except Exception as exc:          # a refused recording is said, never raised on the loop
            log.warning("site %d: trial %s %s: %s", self.runtime.site_id, trial, action, exc)

    # ------------------------------------------------------------------ recording
    def _path_for(self, trial: str) -> Path:
        return (self.recordings_dir / f"{trial}-site{self.runtime.site_id}.csv").resolve()

    def _anchor(self) -> dict[str, float]:
        ls = self.runtime.loop_stats()
        mono = float(ls["published_monotonic_s"])
        return {"tick": int(ls["ticks"]), "t_s": float(ls["time_s"]), "monotonic_s": mono,
                "wall_s": time.time() - (time.monotonic() - mono)}

    def _begin(self, trial: str, tick: int) -> None:
        if self.trial is not None:
            raise TrialError(409, f"trial {self.trial} is already recording")
        self.recordings_dir.mkdir(parents=True, exist_ok=True)
        path = self._path_for(trial)
        self.runtime.recording_start(str(path))
        session = self.runtime.session
        self.trial, self.path = trial, path
        self.meta = {"site": self.runtime.site_id, "session": session.name,
                     "fingerprint": session.fingerprint(), "trial": trial,
                     "start_tick": tick, "period_s": self.period_s, "host": host_id(),
                     "anchor": self._anchor()}
        self._offsets = []
        self._sample_offsets()

    def _sample_offsets(self) -> None:
        """Every :data:`OFFSET_SAMPLE_S` while recording: the peers' clock offsets now
        (each from one frame; their median over the trial is what the sidecar keeps)."""
        bridge = self.bridge()
        if bridge is not None:
            self._offsets.append(bridge.clock_offsets_s())
        self._sampler = asyncio.get_running_loop().call_later(OFFSET_SAMPLE_S,
                                                              self._sample_offsets)

    def _median_offsets(self) -> dict[str, float]:
        peers = sorted({p for sample in self._offsets for p in sample})
        return {str(p): statistics.median(s[p] for s in self._offsets if p in s) for p in peers}

    def _end(self, tick: int) -> dict[str, Any]:
        if self._sampler is not None:
            self._sampler.cancel()
        result = self.runtime.recording_stop()
        bridge = self.bridge()
        if bridge is not None:
            self._offsets.append(bridge.clock_offsets_s())
        meta = dict(self.meta, stop_tick=tick, anchor_stop=self._anchor(),
                    clock_offsets_s=self._median_offsets(),
                    clock_offset_samples=len(self._offsets),
                    rows=result.get("rows"), lost_rows=result.get("lost_rows"))
        assert self.path is not None
        self.path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n",
                                                  encoding="utf-8")
        self.last = dict(result, trial=self.trial, sidecar=str(self.path.with_suffix(".json")))
        self.trial, self.path, self.meta = None, None, {}
        return self.last

    def status(self) -> dict[str, Any]:
        """The trial recording now, and the last one written."""
        return {"trial": self.trial, "path": str(self.path) if self.path else None,
                "pending": sorted(self._pending), "last": self.last}
