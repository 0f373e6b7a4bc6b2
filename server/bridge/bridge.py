"""The peer bridge: one websocket per pair of sites, carrying peer packets both ways.

The site's loop process emits peer packets; the runtime hands them to the bridge
(:meth:`SiteRuntime.set_outgoing_handler`), which wraps each in its link header
(:mod:`.frames`), optionally passes it through the link emulator (:mod:`.emulation`) and
writes it to the peer's websocket. Frames from peers are checked (size, kind, version,
finite numbers, the sender's site id), measured (:mod:`.link_stats`) and delivered to the
loop unchanged (:meth:`SiteRuntime.deliver_peer_packet`). Nothing here can block the loop:
the loop only ever sees the runtime's non-blocking IPC.

Topology and connection rule: a site dials the peers with a *higher* id (URL from
``--peer ID=ws://HOST:PORT``; ``/ws/peer`` is appended) and accepts connections from
lower ids, so each pair has exactly one websocket; a newer connection from the same peer
replaces an older one (a peer that restarted before its old socket timed out). Dialing
retries with capped exponential backoff (0.2 s doubling to 5 s, ±20 % jitter) forever.

Delay-aware prediction (thesis 9.2): the measured one-way delay of each link (half the
10th percentile of the last second's RTTs) is fed to
:meth:`SiteRuntime.set_prediction_horizon` so the predictor (eq 5.5) looks ahead by the
delay the link actually has, not only the configured one. The horizon starts at the
configured delay and moves toward the measured one at most :data:`HORIZON_SLEW_S_PER_S`
(5 ms per second), clamped to [0, 1] s, and it is held for :data:`STALL_HOLD_S` after
this process stalled (its own timers late). Why a low percentile, slowly: the coupled
copies are lopsidedly sensitive to the horizon. In the engine's simulator, with the
three-user gains in ``push-together``, predicting 40 ms *short* of the true delay changes
the peak copy discrepancy by 6 %, while predicting 15 ms *beyond* it diverges; and stalls
and queueing only ever make RTT samples late, which drags a mean or a median up. Only
sane estimates count (finite, ≥ 0, at least :data:`MIN_RTT_SAMPLES` samples).

Live session changes (scheme, gains) are flooded as JSON ``session`` control frames; each
announcement carries an id, so it is applied once and forwarded once per site whatever the
topology. Bad input (malformed, oversized, wrongly typed, non-finite frames) is rejected and
counted by reason in ``runtime.rejected`` (keys ``peer:<reason>``); a peer that keeps
sending garbage is closed with 1008 (policy violation) and must reconnect.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import logging
import math
import random
import secrets
import time
from collections import Counter, deque
from typing import Any, Callable, Protocol

from ..engine.errors import CohapticError, PacketError, SessionError
from ..engine.packet import PACKET_SIZE, PeerPacket
from ..engine.session import Session, parse_session
from .emulation import LinkEmulator, LinkImpairment, impairment_for
from .frames import MAX_CONTROL_BYTES, MAX_ECHO_HOLD_S, PACKET_FRAME_SIZE, decode_packet_frame, \
    encode_packet_frame
from .handshake import CLOSE_POLICY_VIOLATION, Refusal, check_accept, check_hello, \
    encode_accept, encode_hello, encode_refuse, parse_control
from .link_stats import LinkStats

__all__ = ["PeerBridge", "BridgeConfigError", "GarbageMeter", "backoff_delay_s", "peer_url",
           "next_horizon_s"]

log = logging.getLogger("cohaptic.bridge")

HANDSHAKE_TIMEOUT_S = 3.0
IDLE_TIMEOUT_S = 5.0            # no frame for this long on an open link: close and redial
MAINTENANCE_PERIOD_S = 0.1      # horizon updates and idle checks
MIN_RTT_SAMPLES = 8             # before the measured delay may drive the predictor
MAX_HORIZON_S = 1.0
HORIZON_DEADBAND_S = 0.25e-3    # don't post a new horizon for less than this change
HORIZON_SLEW_S_PER_S = 0.005    # the horizon moves at most 5 ms per second
STALL_S = 0.1                   # maintenance this late: the event loop stalled
STALL_HOLD_S = 2.0              # then hold the horizons while the polluted samples age out
SEND_QUEUE_FRAMES = 512         # per link; a full queue drops (and counts) the frame
BACKOFF_INITIAL_S, BACKOFF_CAP_S, BACKOFF_JITTER = 0.2, 5.0, 0.2
GARBAGE_LIMIT, GARBAGE_LEAK_PER_S = 10.0, 1.0
CLOSE_NORMAL, CLOSE_GOING_AWAY = 1000, 1001
_SEEN_ANNOUNCEMENTS = 256


class BridgeConfigError(CohapticError, ValueError):
    """The bridge was configured with something that cannot work (names the problem)."""


def backoff_delay_s(attempt: int, rng: random.Random, *, initial_s: float = BACKOFF_INITIAL_S,
                    cap_s: float = BACKOFF_CAP_S, jitter: float = BACKOFF_JITTER) -> float:
    """Capped exponential backoff with multiplicative jitter: ``initial·2^attempt``, at most
    ``cap_s``, times a uniform factor in ``[1 − jitter, 1 + jitter]`` (then capped again),
    so that sites restarted together do not redial in lockstep."""
    base = initial_s * 2.0 ** min(max(attempt, 0), 32)
    return min(cap_s, min(cap_s, base) * rng.uniform(1.0 - jitter, 1.0 + jitter))


def peer_url(url: str) -> str:
    """``ws://HOST:PORT`` → ``ws://HOST:PORT/ws/peer`` (left alone if already there)."""
    if not url.startswith(("ws://", "wss://")):
        raise BridgeConfigError(f"peer URL {url!r} must start with ws:// or wss://")
    url = url.rstrip("/")
    return url if url.endswith("/ws/peer") else url + "/ws/peer"


def next_horizon_s(current_s: float, target_s: float, dt_s: float, *,
                   slew_s_per_s: float = HORIZON_SLEW_S_PER_S,
                   max_s: float = MAX_HORIZON_S) -> float:
    """One slew-limited step of the prediction horizon toward the measured delay, in
    ``[0, max_s]``: the horizon changes by at most ``slew_s_per_s · dt_s``."""
    if not (math.isfinite(current_s) and math.isfinite(target_s) and math.isfinite(dt_s)):
        raise ValueError(f"horizon step needs finite values, got {current_s!r}, {target_s!r}, "
                         f"{dt_s!r}")
    step = slew_s_per_s * max(dt_s, 0.0)
    h = current_s + min(step, max(-step, target_s - current_s))
    return min(max_s, max(0.0, h))


class GarbageMeter:
    """Leaky bucket of bad frames: +1 per bad frame, leaking ``leak_per_s``; a peer whose
    level exceeds ``limit`` keeps sending garbage and is disconnected."""

    __slots__ = ("limit", "leak_per_s", "level", "_t")

    def __init__(self, limit: float = GARBAGE_LIMIT, leak_per_s: float = GARBAGE_LEAK_PER_S):
        self.limit, self.leak_per_s = limit, leak_per_s
        self.level, self._t = 0.0, -math.inf

    def bad(self, now_s: float) -> bool:
        """Count one bad frame at ``now_s``; True when the peer should be disconnected."""
        if math.isfinite(self._t):
            self.level = max(0.0, self.level - self.leak_per_s * (now_s - self._t))
        self._t = now_s
        self.level += 1.0
        return self.level > self.limit


# --------------------------------------------------------------------------- sockets
class _Closed(Exception):
    """The websocket is gone."""


class _Socket(Protocol):
    async def send(self, data: bytes | str) -> None: ...
    async def recv(self) -> bytes | str: ...
    async def close(self, code: int, reason: str) -> None: ...


class _ServerSocket:
    """A Starlette/FastAPI websocket accepted at ``/ws/peer``."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws

    async def send(self, data: bytes | str) -> None:
        try:
            if isinstance(data, bytes):
                await self.ws.send_bytes(data)
            else:
                await self.ws.send_text(data)
        except Exception as exc:  # the ASGI server raises various types once closed
            raise _Closed(str(exc)) from None

    async def recv(self) -> bytes | str:
        try:
            msg = await self.ws.receive()
        except Exception as exc:
            raise _Closed(str(exc)) from None
        if msg.get("type") == "websocket.disconnect":
            raise _Closed(f"closed by peer ({msg.get('code')})")
        data = msg.get("bytes")
        if data is not None:
            return data
        text = msg.get("text")
        return text if text is not None else b""

    async def close(self, code: int, reason: str) -> None:
        try:
            await self.ws.close(code=code, reason=reason[:120])
        except Exception:
            pass


class _ClientSocket:
    """A ``websockets`` client connection (the dialing side)."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws

    async def send(self, data: bytes | str) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            await self.ws.send(data)
        except ConnectionClosed as exc:
            raise _Closed(str(exc)) from None

    async def recv(self) -> bytes | str:
        from websockets.exceptions import ConnectionClosed

        try:
            return await self.ws.recv()
        except ConnectionClosed as exc:
            raise _Closed(str(exc)) from None

    async def close(self, code: int, reason: str) -> None:
        try:
            await self.ws.close(code=code, reason=reason[:120])
        except Exception:
            pass


# --------------------------------------------------------------------------- one link
class _Link:
    """Everything the bridge knows about one peer, across its successive connections."""

    def __init__(self, peer_id: int, url: str | None, outgoing: LinkImpairment | None,
                 emulated_rtt_s: float | None) -> None:
        self.peer_id = peer_id
        self.url = url
        self.outgoing = outgoing
        self.emulated_rtt_s = emulated_rtt_s
        self.sock: _Socket | None = None
        self.stats = LinkStats()
        self.emulator: LinkEmulator | None = None
        self.queue: asyncio.Queue[bytes | str] | None = None
        self.seq = 0
        self.echo_send_s = -1.0
        self.echo_arrival_s = 0.0
        self.connected_since_s = math.nan
        self.horizon_s: float | None = None
        self.garbage = GarbageMeter()
        self.close_request: tuple[int, str] | None = None
        self.connects = 0
        self.last_error: str | None = None
        self.rejected: Counter[str] = Counter()
        self.tx_frames = self.tx_unconnected = self.tx_queue_full = 0

    @property
    def connected(self) -> bool:
        return self.sock is not None

    def enqueue(self, item: bytes | str) -> None:
        q = self.queue
        if q is None:
            self.tx_unconnected += 1
            return
        try:
            q.put_nowait(item)
        except asyncio.QueueFull:
            self.tx_queue_full += 1


# --------------------------------------------------------------------------- the bridge
class PeerBridge:
    """The websocket mesh of one site (see the module docstring)."""

    def __init__(self, runtime: Any, *, peers: dict[int, str], token: str,
                 emulate_links: bool, profile: str | None = None,
                 on_session_change: Callable[[Session], Any] | None = None,
                 seed: int | None = None) -> None:
        if not token:
            raise BridgeConfigError("the peer token must not be empty")
        self.runtime = runtime
        self.token = token
        self.site_id: int = runtime.site_id
        self.emulate_links = emulate_links
        self.profile = profile
        self.on_session_change = on_session_change
        self._rng = random.Random(seed)
        session: Session = runtime.session
        self._peer_ids = tuple(sorted(session.peers(self.site_id)))
        for pid in peers:
            if pid not in self._peer_ids:
                raise BridgeConfigError(f"--peer {pid}: site {pid} is not a peer of site "
                                        f"{self.site_id} in session {session.name!r} "
                                        f"(peers: {list(self._peer_ids)})")
        self._links: dict[int, _Link] = {}
        for pid in self._peer_ids:
            url = peer_url(peers[pid]) if pid in peers and pid > self.site_id else None
            out = rtt = None
            if emulate_links:
                try:
                    out = impairment_for(session, self.site_id, pid, profile)
                    back = impairment_for(session, pid, self.site_id, profile)
                except ValueError as exc:
                    raise BridgeConfigError(str(exc)) from None
                rtt = out.one_way_delay_s + back.one_way_delay_s
            self._links[pid] = _Link(pid, url, out, rtt)
        self._tasks: list[asyncio.Task[None]] = []
        self._serving: set[asyncio.Task[Any]] = set()
        self._stopping = False
        self._boot = secrets.token_hex(4)
        self._announcements = 0
        self._seen: deque[str] = deque(maxlen=_SEEN_ANNOUNCEMENTS)
        self.stalls = 0

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Take the runtime's outgoing packets and start dialing the higher-id peers."""
        self._stopping = False
        self.runtime.set_outgoing_handler(self._on_outgoing)
        for link in self._links.values():
            if link.url is not None:
                self._tasks.append(asyncio.create_task(self._dial_forever(link),
                                                       name=f"bridge-dial-{link.peer_id}"))
        self._tasks.append(asyncio.create_task(self._maintain(), name="bridge-maintenance"))

    async def stop(self) -> None:
        """Close every link (1001, going away) and stop dialing."""
        self._stopping = True
        for t in self._tasks:
            t.cancel()
        for link in self._links.values():
            if link.sock is not None:
                link.close_request = (CLOSE_GOING_AWAY, "site stopping")
                await link.sock.close(CLOSE_GOING_AWAY, "site stopping")
        await asyncio.gather(*self._tasks, *self._serving, return_exceptions=True)
        self._tasks.clear()

    @property
    def fingerprint(self) -> str:
        return self.runtime.session.fingerprint()

    # ------------------------------------------------------------------ accepting
    async def handle_incoming(self, websocket: Any) -> None:
        """Serve one connection at ``/ws/peer`` (a lower-id site dialing us)."""
        task = asyncio.current_task()
        if task is not None:
            self._serving.add(task)
        try:
            await websocket.accept()
            sock = _ServerSocket(websocket)
            try:
                first = await asyncio.wait_for(sock.recv(), HANDSHAKE_TIMEOUT_S)
                hello = check_hello(parse_control(first, MAX_CONTROL_BYTES),
                                    my_site=self.site_id, peers=self._peer_ids,
                                    fingerprint=self.fingerprint, token=self.token)
            except Refusal as r:
                self._count(None, f"refused_{r.reason}")
                log.warning("site %d refused a peer: %s", self.site_id, r)
                try:
                    await sock.send(encode_refuse(r.reason, r.detail))
                except _Closed:
                    pass
                await sock.close(CLOSE_POLICY_VIOLATION, f"{r.reason}: {r.detail}")
                return
            except (asyncio.TimeoutError, TimeoutError):
                self._count(None, "handshake_timeout")
                await sock.close(CLOSE_POLICY_VIOLATION, "no hello in time")
                return
            except _Closed:
                return
            if self._stopping:
                await sock.close(CLOSE_GOING_AWAY, "site stopping")
                return
            try:
                await sock.send(encode_accept(self.site_id, self.fingerprint))
            except _Closed:
                return
            await self._serve(self._links[hello.site_id], sock)
        finally:
            if task is not None:
                self._serving.discard(task)

    # ------------------------------------------------------------------ dialing
    async def _dial_forever(self, link: _Link) -> None:
        from websockets.asyncio.client import connect

        attempt = 0
        assert link.url is not None
        while not self._stopping:
            try:
                ws = await connect(link.url, open_timeout=HANDSHAKE_TIMEOUT_S,
                                   max_size=MAX_CONTROL_BYTES, compression=None,
                                   ping_interval=None, close_timeout=1.0)
            except asyncio.CancelledError:
                raise
            except Exception as exc:   # refused, unreachable, HTTP error, timeout
                link.last_error = f"connect: {type(exc).__name__}: {exc}"
            else:
                if await self._dial_handshake(link, _ClientSocket(ws)):
                    attempt = 0
            await asyncio.sleep(backoff_delay_s(attempt, self._rng))
            attempt += 1

    async def _dial_handshake(self, link: _Link, sock: _ClientSocket) -> bool:
        """Say hello, check the answer, serve the link; True if it was established."""
        try:
            await sock.send(encode_hello(self.site_id, self.fingerprint, self.token,
                                         self.runtime.session.name))
            reply = await asyncio.wait_for(sock.recv(), HANDSHAKE_TIMEOUT_S)
            check_accept(parse_control(reply, MAX_CONTROL_BYTES), expected_site=link.peer_id,
                         fingerprint=self.fingerprint)
        except Refusal as r:
            link.last_error = f"refused: {r}"
            self._count(link, f"refused_{r.reason}")
            log.warning("site %d: link to site %d refused: %s", self.site_id, link.peer_id, r)
            await sock.close(CLOSE_POLICY_VIOLATION, r.reason)
            return False
        except (_Closed, asyncio.TimeoutError, TimeoutError) as exc:
            link.last_error = f"handshake: {type(exc).__name__}: {exc}"
            await sock.close(CLOSE_NORMAL, "handshake failed")
            return False
        await self._serve(link, sock)
        return True

    # ------------------------------------------------------------------ an open link
    async def _serve(self, link: _Link, sock: _Socket) -> None:
        old = link.sock
        if old is not None:
            link.close_request = (CLOSE_NORMAL, "replaced by a newer connection")
            await old.close(CLOSE_NORMAL, "replaced by a newer connection")
        self._attach(link, sock)
        log.info("site %d: link to site %d up", self.site_id, link.peer_id)
        writer = asyncio.create_task(self._write(link, sock, link.queue))
        try:
            while link.sock is sock:
                data = await sock.recv()
                self._on_message(link, data)
                if link.close_request is not None and link.sock is sock:
                    code, reason = link.close_request
                    await sock.close(code, reason)
                    link.last_error = f"closed by this site: {reason}"
                    break
        except _Closed as exc:
            if link.sock is sock:
                link.last_error = f"connection lost: {exc}"
        finally:
            writer.cancel()
            if link.sock is sock:
                self._detach(link)
            log.info("site %d: link to site %d down (%s)", self.site_id, link.peer_id,
                     link.last_error)

    def _attach(self, link: _Link, sock: _Socket) -> None:
        if link.emulator is not None:
            link.emulator.close()
        link.sock = sock
        link.stats = LinkStats()
        link.queue = asyncio.Queue(SEND_QUEUE_FRAMES)
        link.seq, link.echo_send_s = 0, -1.0
        link.garbage = GarbageMeter()
        link.close_request = None
        link.connected_since_s = time.monotonic()
        link.connects += 1
        link.last_error = None
        link.emulator = (LinkEmulator(link.outgoing, link.enqueue,
                                      rng=random.Random(self._rng.random()))
                         if link.outgoing is not None else None)
        self._hint_active(link.peer_id, True)

    def _detach(self, link: _Link) -> None:
        link.sock = None
        link.queue = None
        if link.emulator is not None:
            link.emulator.close()
        self._hint_active(link.peer_id, False)

    def _hint_active(self, peer_id: int, active: bool) -> None:
        hint = getattr(self.runtime, "set_link_active", None)
        if hint is not None:
            hint(peer_id, active)

    @staticmethod
    async def _write(link: _Link, sock: _Socket, queue: asyncio.Queue[bytes | str] | None) -> None:
        assert queue is not None
        try:
            while True:
                item = await queue.get()
                await sock.send(item)
                link.tx_frames += 1
        except _Closed:
            pass

    # ------------------------------------------------------------------ outgoing
    def _on_outgoing(self, dest: int, data: bytes) -> None:
        """Called by the runtime (asyncio thread) for each packet its loop emits."""
        link = self._links.get(dest)
        if link is None:
            self._count(None, "outgoing_unknown_peer")
            return
        if link.sock is None:
            link.tx_unconnected += 1
            return
        if len(data) != PACKET_SIZE:
            self._count(link, "outgoing_size")
            return
        now = time.monotonic()
        echo_t, hold = -1.0, 0.0
        if link.echo_send_s >= 0.0:
            hold = now - link.echo_arrival_s
            echo_t = link.echo_send_s if hold <= MAX_ECHO_HOLD_S else -1.0
            hold = hold if echo_t >= 0.0 else 0.0
        link.seq += 1
        frame = encode_packet_frame(link.seq, now, echo_t, hold, data)
        if link.emulator is not None:
            link.emulator.submit(frame)
        else:
            link.enqueue(frame)

    # ------------------------------------------------------------------ incoming
    def _count(self, link: _Link | None, reason: str) -> None:
        self.runtime.rejected[f"peer:{reason}"] += 1
        if link is not None:
            link.rejected[reason] += 1

    def _reject(self, link: _Link, reason: str, now_s: float) -> None:
        self._count(link, reason)
        if link.garbage.bad(now_s) and link.close_request is None:
            link.close_request = (CLOSE_POLICY_VIOLATION, "too many bad frames")
            log.warning("site %d: closing site %d's link: it keeps sending bad frames (%s)",
                        self.site_id, link.peer_id, dict(link.rejected))

    def _on_message(self, link: _Link, data: bytes | str) -> None:
        now = time.monotonic()
        if isinstance(data, str):
            self._on_control(link, data, now)
            return
        if len(data) > PACKET_FRAME_SIZE:
            self._reject(link, "oversized", now)
            return
        try:
            header, payload = decode_packet_frame(data)
            packet = PeerPacket.from_bytes(payload)
        except PacketError as exc:
            self._reject(link, exc.reason, now)
            return
        if packet.site_id != link.peer_id:
            self._reject(link, "site", now)
            return
        st = link.stats
        fate = st.on_frame(header.seq, header.send_time_s, now)
        if header.echo_time_s >= 0.0:
            st.on_rtt(now - header.echo_time_s - header.echo_hold_s)
        if fate == "duplicate":
            return
        if fate == "new":
            link.echo_send_s, link.echo_arrival_s = header.send_time_s, now
        self.runtime.deliver_peer_packet(payload)

    def _on_control(self, link: _Link, text: str, now_s: float) -> None:
        if len(text) > MAX_CONTROL_BYTES:
            self._reject(link, "oversized", now_s)
            return
        try:
            msg = parse_control(text, MAX_CONTROL_BYTES)
        except Refusal:
            self._reject(link, "malformed", now_s)
            return
        if msg["type"] != "session":
            self._reject(link, "control_type", now_s)
            return
        self._on_session_announcement(link, msg, now_s)

    # ------------------------------------------------------------------ session changes
    async def broadcast_session(self, session: Session) -> None:
        """Announce a validated change (already applied here) to every peer."""
        self._announcements += 1
        msg_id = f"{self.site_id}:{self._boot}:{self._announcements}"
        self._seen.append(msg_id)
        text = json.dumps({"type": "session", "id": msg_id, "origin": self.site_id,
                           "fingerprint": session.fingerprint(), "session": session.to_dict()})
        for link in self._links.values():
            if link.connected:
                link.enqueue(text)

    def _on_session_announcement(self, link: _Link, msg: dict[str, Any], now_s: float) -> None:
        msg_id, doc, fp = msg.get("id"), msg.get("session"), msg.get("fingerprint")
        if not isinstance(msg_id, str) or not isinstance(doc, dict) or not isinstance(fp, str):
            self._reject(link, "malformed", now_s)
            return
        if msg_id in self._seen:
            return
        self._seen.append(msg_id)
        try:
            new = parse_session(doc)
        except (SessionError, TypeError, ValueError, KeyError):
            self._reject(link, "session_invalid", now_s)
            return
        if new.fingerprint() != fp:
            self._reject(link, "session_fingerprint", now_s)
            return
        current: Session = self.runtime.session
        if (set(new.site_ids) != set(current.site_ids)
                or set(new.peers(self.site_id)) != set(current.peers(self.site_id))):
            self._reject(link, "session_structure", now_s)
            return
        for other in self._links.values():   # flood once: every site sees every change
            if other is not link and other.connected:
                other.enqueue(json.dumps(msg))
        if fp == current.fingerprint():
            return
        log.info("site %d: session change from site %s (%s, fingerprint %s)",
                 self.site_id, msg.get("origin"), new.scheme, fp)
        apply = self.on_session_change or self.runtime.apply_session_change
        try:
            result = apply(new)
            if inspect.isawaitable(result):
                task = asyncio.ensure_future(result)
                self._serving.add(task)
                task.add_done_callback(self._serving.discard)
        except Exception as exc:   # the site's own validation may refuse it
            self._count(link, "session_refused")
            log.warning("site %d: refused session change from site %s: %s",
                        self.site_id, msg.get("origin"), exc)

    # ------------------------------------------------------------------ upkeep
    async def _maintain(self) -> None:
        woke = time.monotonic()
        hold_until = 0.0
        while not self._stopping:
            await asyncio.sleep(MAINTENANCE_PERIOD_S)
            now = time.monotonic()
            dt, woke = now - woke, now
            if dt > MAINTENANCE_PERIOD_S + STALL_S:
                hold_until = now + STALL_HOLD_S
                self.stalls += 1
                log.warning("site %d: event loop stalled %.0f ms; holding prediction horizons",
                            self.site_id, (dt - MAINTENANCE_PERIOD_S) * 1e3)
            for link in self._links.values():
                if link.sock is None:
                    continue
                arrival = link.stats.last_arrival_s
                since = arrival if math.isfinite(arrival) else link.connected_since_s
                if now - since > IDLE_TIMEOUT_S and link.close_request is None:
                    link.close_request = (CLOSE_GOING_AWAY, "idle")
                    link.last_error = "idle: no frame for %.1f s" % (now - since)
                    await link.sock.close(CLOSE_GOING_AWAY, "idle")
                    continue
                if now >= hold_until:
                    self._update_horizon(link, min(dt, 2 * MAINTENANCE_PERIOD_S))

    def _update_horizon(self, link: _Link, dt_s: float) -> None:
        """Delay-aware prediction: the horizon follows the measured one-way delay."""
        st = link.stats
        target = st.rtt_low_s / 2.0
        if st.rtt_samples < MIN_RTT_SAMPLES or not math.isfinite(target) or target < 0.0:
            return
        current = link.horizon_s
        if current is None:
            current = self.runtime.session.one_way_delay_s(self.site_id, link.peer_id)
        h = next_horizon_s(current, target, dt_s)
        if link.horizon_s is None or abs(h - link.horizon_s) >= HORIZON_DEADBAND_S:
            self.runtime.set_prediction_horizon(link.peer_id, h)
            link.horizon_s = h

    # ------------------------------------------------------------------ reads
    def peers_status(self) -> list[dict[str, Any]]:
        """One entry per session peer, for ``GET /api/peers`` (ms, Hz, fractions)."""
        now = time.monotonic()
        out = []
        for pid in self._peer_ids:
            link = self._links[pid]
            s = link.stats.summary(now) if link.connected else None

            def ms(key: str) -> float | None:
                v = s.get(key) if s else None
                return None if v is None else float(v) * 1e3

            horizon = link.horizon_s
            if horizon is None:
                horizon = self.runtime.session.one_way_delay_s(self.site_id, pid)
            out.append({
                "site": pid, "connected": link.connected,
                "rtt_ms": ms("rtt_s"), "jitter_ms": ms("jitter_s"),
                "loss": s["loss"] if s else None, "rx_hz": s["rx_hz"] if s else 0.0,
                "one_way_delay_ms": ms("one_way_delay_s"),
                "reordered": s["reordered"] if s else 0, "horizon_ms": horizon * 1e3,
                "horizon_measured": link.horizon_s is not None,
                "rtt_last_ms": ms("rtt_last_s"), "rtt_min_ms": ms("rtt_min_s"),
                "rtt_median_ms": ms("rtt_median_s"), "rtt_low_ms": ms("rtt_low_s"),
                "duplicates": s["duplicates"] if s else 0, "received": s["received"] if s else 0,
                "role": "dial" if link.url else ("accept" if pid < self.site_id else "none"),
                "url": link.url, "connects": link.connects, "last_error": link.last_error,
                "emulated_rtt_ms": (link.emulated_rtt_s * 1e3
                                    if link.emulated_rtt_s is not None else None),
                "emulation": link.emulator.stats() if link.emulator else None,
                "tx_frames": link.tx_frames, "tx_dropped": link.tx_unconnected + link.tx_queue_full,
                "rejected": dict(link.rejected),
            })
        return out

    def metrics(self) -> dict[str, Any]:
        """Bridge counters for ``GET /api/metrics``: per peer, what was sent, dropped,
        emulated and rejected; and how often this process's event loop stalled."""
        return {"event_loop_stalls": self.stalls, "peers": {
            str(pid): {
                "connected": link.connected, "connects": link.connects,
                "tx_frames": link.tx_frames, "tx_unconnected": link.tx_unconnected,
                "tx_queue_full": link.tx_queue_full, "rejected": dict(link.rejected),
                "emulation": link.emulator.stats() if link.emulator else None,
                "emulated_rtt_ms": (link.emulated_rtt_s * 1e3
                                    if link.emulated_rtt_s is not None else None),
                "rtt_recent_ms": {k: (v * 1e3 if k != "n" else v) for k, v in
                                  link.stats.rtt_percentiles_s((50.0, 99.0, 99.9)).items()},
            }
            for pid, link in self._links.items()
        }}
