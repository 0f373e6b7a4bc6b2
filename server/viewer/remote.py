"""The viewer process's view of its site: the loop's snapshot from shared memory, and
everything else over one socket to the site's main process.

:class:`RemoteRuntime` offers the part of the ``SiteRuntime`` facade the viewer uses,
and :class:`RemoteControl` the ``SessionControl`` calls. Reads never leave this process:
the snapshot is a seqlock read of the block the haptic loop writes every tick
(:class:`cohaptic.site.shm.SnapshotReader`). Writes are requests to the main process, which runs them
through the same validation as the REST API (``SessionControl``, ``set_browser_hand``)
and answers; a refusal comes back as the same exception (:class:`SessionError`,
:class:`UnstableChange`) the viewer would have seen in-process.
"""

from __future__ import annotations

import itertools
import json
import socket
import threading
import time
from typing import Any, Sequence

from ..engine.errors import CohapticError, SessionError
from ..engine.session import Session, parse_session
from ..engine.environment import SiteSnapshot
from ..site.shm import SnapshotReader

__all__ = ["MainLink", "LinkError", "RemoteRuntime", "RemoteControl", "MAX_WIRE_BYTES",
           "encode", "decode"]

MAX_WIRE_BYTES = 1 << 20        # one JSON message (a session document is a few kB)
CALL_TIMEOUT_S = 5.0
CHANGE_TIMEOUT_S = 200.0        # a change waits for the analysis worker's first import


class LinkError(CohapticError):
    """The main process did not answer (it is gone, or too slow)."""


def encode(msg: dict[str, Any]) -> bytes:
    """One message of the viewer's socket: compact JSON, UTF-8."""
    return json.dumps(msg, separators=(",", ":")).encode("utf-8")


def decode(data: bytes) -> dict[str, Any] | None:
    """A message, or None if it is not a JSON object with a string ``op``/an ``id``."""
    try:
        msg = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return None
    if not isinstance(msg, dict) or not (isinstance(msg.get("op"), str) or "id" in msg):
        return None
    return msg


class MainLink:
    """Requests to the main process and its answers, matched by id (any thread may call)."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(True)
        self.sock = sock
        self._send_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._pending: dict[int, list[Any]] = {}
        self._pending_lock = threading.Lock()
        self._callbacks: dict[int, Any] = {}
        self.closed = threading.Event()
        self.quit = threading.Event()
        self._reader = threading.Thread(target=self._read, name="viewer-main-link", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                data = self.sock.recv(MAX_WIRE_BYTES)
            except OSError:
                data = b""
            if not data:
                break
            msg = decode(data)
            if msg is None:
                continue
            if msg.get("op") == "quit":
                self.quit.set()
                continue
            with self._pending_lock:
                slot = self._pending.get(msg.get("id"))
                callback = self._callbacks.pop(msg.get("id"), None)
            if slot is not None:
                slot[1] = msg
                slot[0].set()
            if callback is not None:
                try:
                    callback(msg)
                except Exception:        # a reader that dies would strand every request
                    pass
        self.closed.set()
        self.quit.set()
        with self._pending_lock:
            for slot in self._pending.values():
                slot[0].set()

    def post(self, op: str, **args: Any) -> None:
        """Fire and forget (the browser hand, statistics)."""
        self._send({"op": op, **args})

    def request(self, op: str, on_reply: Any, **args: Any) -> None:
        """Send a request; ``on_reply(answer)`` runs on the reader thread when it comes.
        For reads the viewer's frames must not wait for (the link table)."""
        rid = next(self._ids)
        with self._pending_lock:
            self._callbacks[rid] = on_reply
            if len(self._callbacks) > 64:      # answers that never came: forget the oldest
                self._callbacks.pop(next(iter(self._callbacks)))
        self._send({"op": op, "id": rid, **args})

    def call(self, op: str, timeout_s: float = CALL_TIMEOUT_S, **args: Any) -> dict[str, Any]:
        """Send a request and wait for its answer (raises :class:`LinkError`)."""
        if self.closed.is_set():
            raise LinkError("the site's main process has gone")
        rid = next(self._ids)
        slot: list[Any] = [threading.Event(), None]
        with self._pending_lock:
            self._pending[rid] = slot
        try:
            self._send({"op": op, "id": rid, **args})
            if not slot[0].wait(timeout_s) or slot[1] is None:
                raise LinkError(f"the site did not answer {op!r} within {timeout_s:g} s")
            return slot[1]
        finally:
            with self._pending_lock:
                self._pending.pop(rid, None)

    def _send(self, msg: dict[str, Any]) -> None:
        data = encode(msg)
        with self._send_lock:
            try:
                self.sock.send(data)
            except OSError as exc:
                raise LinkError(f"the site's main process has gone ({exc})") from None

    def close(self) -> None:
        """Shut the socket down (the site's side sees EOF)."""
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()


def _raise_refusal(reply: dict[str, Any]) -> None:
    """The main process's refusal as the exception the viewer expects."""
    if reply.get("ok"):
        return
    kind = reply.get("kind")
    if kind == "session":
        raise SessionError(str(reply.get("field")), str(reply.get("problem")))
    if kind == "unstable":
        from ..site.session_control import UnstableChange

        raise UnstableChange(float(reply.get("spectral_radius", float("inf"))),
                             float(reply.get("delta", 0.99)))
    raise CohapticError(str(reply.get("message", "refused by the site")))


class _RemoteBridge:
    """``peers_status()`` of the site's peer bridge: the newest rows the main process sent,
    and a request for fresh ones, so the viewer's update thread never waits for the main
    process (its frames keep coming while the main process is busy)."""

    def __init__(self, link: MainLink) -> None:
        self._link = link
        self._rows: list[dict[str, Any]] = []
        self._asked = 0.0

    def _take(self, reply: dict[str, Any]) -> None:
        if reply.get("ok"):
            self._rows = list(reply.get("result") or [])
        self._asked = 0.0

    def peers_status(self) -> list[dict[str, Any]]:
        now = time.monotonic()
        if now - self._asked > CALL_TIMEOUT_S:       # none outstanding (or it was lost)
            self._asked = now
            try:
                self._link.request("peers", self._take)
            except LinkError:
                pass
        return list(self._rows)


class RemoteRuntime:
    """``SiteRuntime`` as the viewer sees it from its own process."""

    def __init__(self, site_id: int, session: Session, snapshot_name: str,
                 link: MainLink) -> None:
        self.site_id = site_id
        self._session = session
        self._lock = threading.Lock()
        self.link = link
        self._reader: SnapshotReader | None = SnapshotReader(snapshot_name, site_id,
                                                             session.peers(site_id))
        self._last: tuple[SiteSnapshot, dict[str, float]] | None = None
        self.bridge = _RemoteBridge(link)
        self.snapshot_reads = 0

    @property
    def session(self) -> Session:
        """The site's session as last adopted."""
        with self._lock:
            return self._session

    def adopt(self, doc: dict[str, Any]) -> None:
        """Take the main process's session document (after a change anywhere)."""
        new = parse_session(doc)
        with self._lock:
            self._session = new

    def refresh_session(self) -> bool:
        """Ask whether the site's session changed; True if a new one was adopted."""
        reply = self.link.call("session", fingerprint=self.session.fingerprint())
        doc = reply.get("session")
        if isinstance(doc, dict):
            self.adopt(doc)
            return True
        return False

    # ---- reads (shared memory, this process only)
    def _read(self) -> tuple[SiteSnapshot, dict[str, float]] | None:
        reader = self._reader
        if reader is not None:
            got = reader.read()
            if got is not None:
                self._last = got
                self.snapshot_reads += 1
        return self._last

    def latest_snapshot(self) -> SiteSnapshot | None:
        """The newest snapshot, read from the loop's shared memory."""
        got = self._read()
        return got[0] if got is not None else None

    def loop_stats(self) -> dict[str, Any]:
        """The loop's statistics from the same shared-memory read."""
        got = self._read()
        if got is None:
            return {"running": False}
        snap, s = got
        return {"ticks": snap.tick, "rate_hz": s["rate_hz"],
                "lateness_p99_ms": s["lateness_p99_ms"], "late_ticks": int(s["late_ticks"])}

    # ---- writes (requests to the main process)
    def set_browser_hand(self, position_m: Sequence[float] | None) -> None:
        """Post the gizmo's position (or ``None``) to the site's main process."""
        pos = None if position_m is None else [float(c) for c in position_m]
        try:
            self.link.post("hand", position_m=pos)
        except LinkError:
            pass                     # the site is stopping; the hand goes with it

    def apply_session_change(self, new_session: Session) -> None:
        """Refused: changes go through the site's SessionControl (RemoteControl)."""
        raise CohapticError("the viewer process changes the session through the site's "
                            "SessionControl (RemoteControl), never directly")

    def recording_start(self, path: str) -> None:
        """Ask the site to start recording to ``path``; raises its refusal."""
        _raise_refusal(self.link.call("rec_start", path=str(path)))

    def recording_stop(self) -> dict[str, Any]:
        """Ask the site to stop recording; where the file went and how many rows."""
        reply = self.link.call("rec_stop", timeout_s=30.0)
        _raise_refusal(reply)
        return dict(reply.get("result") or {})

    def close(self) -> None:
        """Detach from the snapshot block."""
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.close()


class RemoteControl:
    """``SessionControl.change_scheme`` / ``change_gains``, answered by the main process."""

    def __init__(self, runtime: RemoteRuntime) -> None:
        self.runtime = runtime

    def _change(self, op: str, **args: Any) -> dict[str, Any]:
        reply = self.runtime.link.call(op, timeout_s=CHANGE_TIMEOUT_S, **args)
        _raise_refusal(reply)
        doc = reply.get("session")
        if isinstance(doc, dict):
            self.runtime.adopt(doc)
        return dict(reply.get("result") or {})

    def change_scheme(self, scheme: Any) -> dict[str, Any]:
        """Ask the site to validate and apply a scheme change."""
        return self._change("scheme", scheme=scheme)

    def change_gains(self, changes: Any, force: bool = False) -> dict[str, Any]:
        """Ask the site to validate and apply gain changes (``force``: past the radius)."""
        return self._change("gains", changes=changes, force=bool(force))
