"""The peer bridge: one websocket per pair of sites, carrying peer packets both ways.

``PeerBridge`` takes the runtime's outgoing packets, wraps each in its link header
(:mod:`.frames`), optionally emulates the link (:mod:`.emulation`) and writes it to the
peer; frames from peers are checked, measured (:mod:`.link_stats`) and delivered to the
loop unchanged. This module keeps start, accept, dial and serve; the parts are the socket
adapters (:mod:`.sockets`), the link state (:mod:`.link`), the horizon controller
(:mod:`.horizon`, thesis Ch 9.2), the session flood (:mod:`.announcements`) and the
status tables (:mod:`.status`). Topology, dialing rule and the reasoning behind the
horizon are in ``docs/bridge.md``.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import math
import random
import secrets
import time
from typing import Any, Callable, Mapping

from ..engine.backoff import backoff_delay_s
from ..engine.errors import CohapticError, PacketError
from ..engine.limits import limits_for, packet_violation, scaled_limits
from ..engine.packet import PACKET_SIZE, PeerPacket
from ..engine.session import Session
from ..security.site_secrets import SiteSecrets, link_secret
from .agreement import AGREEMENT_TYPES
from .announcements import AnnouncementFlood
from .datagram import FLAG_HEARS, DatagramError
from .emulation import LinkEmulator, LinkImpairment, impairment_for
from .frames import MAX_CONTROL_BYTES, MAX_ECHO_HOLD_S, PACKET_FRAME_SIZE, decode_packet_frame, \
    encode_packet_frame
from .handshake import CLOSE_POLICY_VIOLATION, Refusal, check_accept, check_hello, \
    encode_accept, encode_hello, encode_refuse, parse_control
from .identity import ReplayGuard, sign_accept, sign_hello, verify_accept, verify_hello
from .horizon import HORIZON_SLEW_S_PER_S, MIN_RTT_SAMPLES, StallHold, next_horizon_s
from .link import GarbageMeter, Link
from .link_stats import LinkStats
from .log_limit import RateLimitedLog
from .protocols import BridgeRuntime
from .sockets import CLOSE_MESSAGE_TOO_BIG, ClientSocket, Closed, ServerSocket, Socket
from .status import metrics_row, peer_row
from .transport_choice import TRANSPORTS
from .transports import Transports
from .udp_link import UdpLink

__all__ = ["PeerBridge", "BridgeConfigError", "GarbageMeter", "backoff_delay_s", "peer_url",
           "next_horizon_s", "HORIZON_SLEW_S_PER_S", "MIN_RTT_SAMPLES"]

log = logging.getLogger("cohaptic.bridge")

HANDSHAKE_TIMEOUT_S = 3.0
IDLE_TIMEOUT_S = 5.0            # no frame for this long on an open link: close and redial
REDIAL_CAP_S = 2.0              # a restarted peer is redialed within 2.4 s of answering
                                # (a refused connect on a dead port costs next to nothing)
MAINTENANCE_PERIOD_S = 0.1      # horizon updates and idle checks
STILL_SENDING_S = 1.0           # a linked peer that sent a frame this recently is alive: a
                                # hello from another instance of it is a duplicate process
DUPLICATE_REDIAL_S = 10.0       # a dialer refused as a duplicate tries again this rarely
SEND_QUEUE_FRAMES = 512         # per link; a full queue drops (and counts) the frame
CLOSE_NORMAL, CLOSE_GOING_AWAY = 1000, 1001
HOSTILE_RANGE_FACTOR = 10.0     # a packet beyond 10x the limits counts toward closing the link


class BridgeConfigError(CohapticError, ValueError):
    """The bridge was configured with something that cannot work (names the problem)."""


def peer_url(url: str) -> str:
    """``ws://HOST:PORT`` → ``ws://HOST:PORT/ws/peer`` (left alone if already there)."""
    if not url.startswith(("ws://", "wss://")):
        raise BridgeConfigError(f"peer URL {url!r} must start with ws:// or wss://")
    url = url.rstrip("/")
    return url if url.endswith("/ws/peer") else url + "/ws/peer"


class PeerBridge:
    """The websocket mesh of one site (see the module docstring)."""

    def __init__(self, runtime: BridgeRuntime, *, peers: dict[int, str], token: str,
                 emulate_links: bool, profile: str | None = None,
                 impairments: Mapping[int, tuple[LinkImpairment, LinkImpairment]] | None = None,
                 shaped_by: str | None = None,
                 on_session_change: Callable[[Session], Any] | None = None,
                 seed: int | None = None, ssl_context: Any = None,
                 site_secrets: SiteSecrets | None = None,
                 certificate_names: bool = False, transport: str = "ws",
                 udp_host: str = "127.0.0.1", udp_port: int = 0,
                 udp_announce_port: int | None = None) -> None:
        """``site_secrets``: this site's pair keys (``--site-secrets``): the hello proves
        the site with them, not with the token. ``certificate_names``: over TLS with the
        session CA, the peer's certificate must name the site it claims (both ends).
        ``transport``: ``auto``, ``udp`` or ``ws`` (docs/bridge.md, transports), with the
        datagram port on ``udp_host:udp_port`` (0: any free port) unless ``ws``, announced to
        peers as ``udp_announce_port`` when a NAT or port mapping puts it elsewhere."""
        if not token:
            raise BridgeConfigError("the peer token must not be empty")
        self.runtime = runtime
        self.token = token
        self.site_id: int = runtime.site_id
        self.emulate_links = emulate_links
        self.profile = profile
        # Who shapes the links when this site does not: "netem" when the kernel delays
        # the packets (the compose entrypoint says so); only reported, in /api/peers.
        self.shaped_by = None if emulate_links else shaped_by
        impairments = dict(impairments or {})
        if impairments and not emulate_links:
            raise BridgeConfigError("per-link impairments need link emulation (--emulate-links)")
        self.on_session_change = on_session_change
        # agreed changes (cohaptic.site.session_control): its frames, and lost links
        self.on_agreement: Callable[[int, dict[str, Any]], None] | None = None
        self.on_trial: Callable[[int, dict[str, Any]], None] | None = None   # recordings
        self.on_link_down: Callable[[int], None] | None = None
        self.ssl_context = ssl_context   # for wss:// peers: verify them, show our certificate
        self._rng = random.Random(seed)
        session: Session = runtime.session
        self._peer_ids = tuple(sorted(session.peers(self.site_id)))
        for pid in peers:
            if pid not in self._peer_ids:
                raise BridgeConfigError(f"--peer {pid}: site {pid} is not a peer of site "
                                        f"{self.site_id} in session {session.name!r} "
                                        f"(peers: {list(self._peer_ids)})")
        self._links: dict[int, Link] = {}
        for pid in self._peer_ids:
            url = peer_url(peers[pid]) if pid in peers and pid > self.site_id else None
            out = rtt = None
            if emulate_links:
                try:
                    out, back = impairments.pop(pid, None) or (
                        impairment_for(session, self.site_id, pid, profile),
                        impairment_for(session, pid, self.site_id, profile))
                except ValueError as exc:
                    raise BridgeConfigError(str(exc)) from None
                rtt = out.one_way_delay_s + back.one_way_delay_s
            self._links[pid] = Link(pid, url, out, rtt)
        if impairments:
            raise BridgeConfigError(f"link impairments for site(s) {sorted(impairments)}, which "
                                    f"are not peers of site {self.site_id} (peers: "
                                    f"{list(self._peer_ids)})")
        self._tasks: list[asyncio.Task[None]] = []
        self._serving: set[asyncio.Task[Any]] = set()
        self._stopping = False
        self._flood = AnnouncementFlood(self.site_id, secrets.token_hex(4))
        # this instance's id (handshake and frame header): a peer that sees a new one
        # knows we restarted and forgets the ordering of our old packets
        self.epoch = secrets.randbits(32) or 1
        self._limits = limits_for(session)       # packets carrying more are refused
        self._warn = RateLimitedLog(log)         # refusals: counted always, logged sparingly
        self._stall = StallHold(MAINTENANCE_PERIOD_S, time.monotonic())
        self._links_log = RateLimitedLog(log)    # link up/down: a flapping link, sparingly
        self.site_secrets = site_secrets
        self.certificate_names = certificate_names
        if site_secrets is not None:
            missing = [pid for pid in self._peer_ids if site_secrets.key_for(pid) is None]
            if site_secrets.site_id != self.site_id or missing:
                raise BridgeConfigError(f"--site-secrets: the file is site "
                                        f"{site_secrets.site_id}'s and holds no key for "
                                        f"site(s) {missing} (make it for every site of the "
                                        f"session: cohaptic tokens --sites N)")
        self._replays = ReplayGuard()
        self._duplicate_of: set[int] = set()     # peers that refused us as a duplicate
        self._hostile_limits = scaled_limits(self._limits, HOSTILE_RANGE_FACTOR)
        if transport not in TRANSPORTS:
            raise BridgeConfigError(f"transport {transport!r}: choose one of "
                                    f"{', '.join(TRANSPORTS)}")
        try:
            self.transports = Transports(self.site_id, transport, udp_host, udp_port,
                                         self._count_udp, announce_port=udp_announce_port)
        except DatagramError as exc:
            raise BridgeConfigError(exc.strerror) from None

    def link_secret(self, peer_id: int) -> bytes:
        """The secret this site shares with ``peer_id`` alone: its pair key
        (``--site-secrets``) or, without one, the token-derived key. The hello is
        signed with it; derive other link keys from it with a label of their own."""
        return link_secret(self.site_id, peer_id, self.token, self.site_secrets)

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Take the runtime's outgoing packets and start dialing the higher-id peers."""
        self._stopping = False
        self.transports.start()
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
        self.transports.close()

    @property
    def fingerprint(self) -> str:
        """The session fingerprint peers must match in the handshake."""
        return self.runtime.session.fingerprint()

    # ------------------------------------------------------------------ accepting
    async def handle_incoming(self, websocket: Any, *, certificate_name: str | None = None,
                              on_hello: Callable[[], None] | None = None) -> None:
        """Serve one connection at ``/ws/peer`` (a lower-id site dialing us).
        ``certificate_name``: the TLS client certificate's common name; ``on_hello`` is
        called once the hello has proved who dials (the connection is a peer's now)."""
        task = asyncio.current_task()
        if task is not None:
            self._serving.add(task)
        try:
            await websocket.accept()
            sock = ServerSocket(websocket)
            try:
                first = await asyncio.wait_for(sock.recv(), HANDSHAKE_TIMEOUT_S)
                msg = parse_control(first, MAX_CONTROL_BYTES)
                hello = check_hello(msg, my_site=self.site_id, peers=self._peer_ids,
                                    fingerprint=self.fingerprint, token=self.token)
                nonce = verify_hello(msg, self.link_secret(hello.site_id), self.site_id,
                                     self._replays)
                self._check_certificate(hello.site_id, certificate_name)
                self._check_duplicate(self._links[hello.site_id], hello.epoch)
                theirs = self.transports.their_offer(msg, hello.site_id)
            except Refusal as r:
                self._count(None, f"refused_{r.reason}")
                self._warn.warning(("refused", r.reason), "site %d refused a peer: %s",
                                   self.site_id, r)
                try:
                    await sock.send(encode_refuse(r.reason, r.detail))
                except Closed:
                    pass
                await sock.close(CLOSE_POLICY_VIOLATION, f"{r.reason}: {r.detail}")
                return
            except (asyncio.TimeoutError, TimeoutError):
                self._count(None, "handshake_timeout")
                await sock.close(CLOSE_POLICY_VIOLATION, "no hello in time")
                return
            except Closed as exc:
                self._count_close(None, exc)
                return
            if self._stopping:
                await sock.close(CLOSE_GOING_AWAY, "site stopping")
                return
            if on_hello is not None:
                on_hello()
            extra, my_nonce = self.transports.offer() if theirs is not None else (None, None)
            try:
                await sock.send(sign_accept(encode_accept(self.site_id, self.fingerprint,
                                                          self.epoch, extra),
                                            self.link_secret(hello.site_id), hello.site_id, nonce))
            except Closed:
                return
            udp = None
            host = getattr(getattr(websocket, "client", None), "host", None)
            if theirs is not None and my_nonce is not None and host:
                udp = self.transports.path(
                    hello.site_id, secret=self.link_secret(hello.site_id), dialer=hello.site_id,
                    acceptor=self.site_id, my_nonce=my_nonce, theirs=theirs,
                    peer_addr=(host, theirs.port),
                    packet_period_s=self.runtime.session.packet_period_s(self.site_id,
                                                                         hello.site_id))
            await self._serve(self._links[hello.site_id], sock, hello.epoch, udp)
        finally:
            if task is not None:
                self._serving.discard(task)

    def _check_certificate(self, peer_id: int, name: str | None) -> None:
        """Over TLS with the session CA: the certificate must be the claimed site's
        (``cohaptic certs`` names each one ``site I``)."""
        if self.certificate_names and name != f"site {peer_id}":
            raise Refusal("identity", f"the peer claims to be site {peer_id} but its TLS "
                                      f"certificate names {name!r}")

    def _check_duplicate(self, link: Link, epoch: int) -> None:
        """A hello from another instance of a peer whose link is open and still sending
        is a second process configured as that site: refused, the link kept. The same
        instance redialing, or any instance once the link has gone silent (the old
        process is stopped or gone), takes the link."""
        if link.sock is None or (epoch != 0 and epoch == link.peer_epoch):
            return
        arrival = link.stats.last_arrival_s
        last = arrival if math.isfinite(arrival) else link.connected_since_s
        if time.monotonic() - last < STILL_SENDING_S:
            raise Refusal("duplicate", f"site {link.peer_id} is already linked to site "
                                       f"{self.site_id} from another running process; two "
                                       f"processes are configured as site {link.peer_id}, "
                                       f"and this newer one is refused")

    # ------------------------------------------------------------------ dialing
    async def _dial_forever(self, link: Link) -> None:
        from websockets.asyncio.client import connect

        attempt = 0
        assert link.url is not None
        while not self._stopping:
            try:
                tls = {"ssl": self.ssl_context} if link.url.startswith("wss://") else {}
                ws = await connect(link.url, open_timeout=HANDSHAKE_TIMEOUT_S,
                                   max_size=MAX_CONTROL_BYTES, compression=None,
                                   ping_interval=None, close_timeout=1.0, **tls)
            except asyncio.CancelledError:
                raise
            except Exception as exc:   # refused, unreachable, HTTP error, timeout, TLS
                from ..security.tls import explain_tls_error

                reason = explain_tls_error(exc, over_tls=bool(tls))
                if reason is not None and reason != link.last_error:   # once per new reason
                    log.warning("site %d: link to site %d: %s", self.site_id, link.peer_id, reason)
                link.last_error = reason or f"connect: {type(exc).__name__}: {exc}"
            else:
                if await self._dial_handshake(link, ClientSocket(ws)):
                    attempt = 0
                if link.peer_id in self._duplicate_of:    # told once; not a redial storm
                    await asyncio.sleep(DUPLICATE_REDIAL_S * (0.9 + 0.2 * self._rng.random()))
                    continue
            await asyncio.sleep(backoff_delay_s(attempt, self._rng, cap_s=REDIAL_CAP_S))
            attempt += 1

    async def _dial_handshake(self, link: Link, sock: ClientSocket) -> bool:
        """Say hello, check the answer, serve the link; True if it was established."""
        key = self.link_secret(link.peer_id)
        extra, my_nonce = self.transports.offer()
        try:
            hello, nonce = sign_hello(encode_hello(self.site_id, self.fingerprint, self.token,
                                                   self.runtime.session.name, self.epoch, extra),
                                      key, link.peer_id)
            await sock.send(hello)
            reply = await asyncio.wait_for(sock.recv(), HANDSHAKE_TIMEOUT_S)
            msg = parse_control(reply, MAX_CONTROL_BYTES)
            epoch = check_accept(msg, expected_site=link.peer_id, fingerprint=self.fingerprint)
            verify_accept(msg, key, self.site_id, nonce)
            theirs = self.transports.their_offer(msg, link.peer_id)
            if self.certificate_names and link.url is not None and link.url.startswith("wss://"):
                from ..security.tls import peer_certificate_name
                self._check_certificate(link.peer_id,
                                        peer_certificate_name(getattr(sock.ws, "transport", None)))
        except Refusal as r:
            link.last_error = f"refused: {r}"
            self._count(link, f"refused_{r.reason}")
            if r.reason == "duplicate":
                if link.peer_id not in self._duplicate_of:
                    self._duplicate_of.add(link.peer_id)
                    log.error("site %d: site %d refused this process: %s. Another process "
                              "runs as site %d; stop one of them (this one retries every "
                              "%.0f s, silently)", self.site_id, link.peer_id, r.detail,
                              self.site_id, DUPLICATE_REDIAL_S)
            else:
                self._duplicate_of.discard(link.peer_id)
                self._warn.warning(("refused by", link.peer_id, r.reason),
                                   "site %d: link to site %d refused: %s", self.site_id,
                                   link.peer_id, r)
            await sock.close(CLOSE_POLICY_VIOLATION, r.reason)
            return False
        except (Closed, asyncio.TimeoutError, TimeoutError) as exc:
            link.last_error = f"handshake: {type(exc).__name__}: {exc}"
            await sock.close(CLOSE_NORMAL, "handshake failed")
            return False
        if link.peer_id in self._duplicate_of:
            self._duplicate_of.discard(link.peer_id)
            log.warning("site %d: site %d took this process as site %d now",
                        self.site_id, link.peer_id, self.site_id)
        udp = await self._dial_path(link, theirs, my_nonce)
        if udp is None and theirs is not None and self.transports.mode == "udp":
            link.last_error = (f"transport: no datagram address for site {link.peer_id} "
                               f"({link.url}, port {theirs.port}); --transport udp never "
                               "falls back to the websocket")
            self._count(link, "refused_transport")
            await sock.close(CLOSE_POLICY_VIOLATION, "transport")
            return False
        await self._serve(link, sock, epoch, udp)
        return True

    async def _dial_path(self, link: Link, theirs: Any, my_nonce: bytes | None) -> UdpLink | None:
        """The dialer's datagram path: to its URL's host at the port the acceptor offered."""
        if theirs is None or my_nonce is None or link.url is None:
            return None
        from urllib.parse import urlsplit

        addr = await self.transports.resolve(urlsplit(link.url).hostname or "", theirs.port)
        if addr is None:
            return None
        return self.transports.path(
            link.peer_id, secret=self.link_secret(link.peer_id), dialer=self.site_id,
            acceptor=link.peer_id, my_nonce=my_nonce, theirs=theirs, peer_addr=addr,
            packet_period_s=self.runtime.session.packet_period_s(self.site_id, link.peer_id))

    # ------------------------------------------------------------------ an open link
    async def _serve(self, link: Link, sock: Socket, epoch: int = 0,
                     udp: UdpLink | None = None) -> None:
        self._note_epoch(link, epoch)
        old = link.sock
        if old is not None:
            link.close_request = (CLOSE_NORMAL, "replaced by a newer connection")
            await old.close(CLOSE_NORMAL, "replaced by a newer connection")
        self._attach(link, sock, udp)
        self._links_log.info(("up", link.peer_id), "site %d: link to site %d up",
                             self.site_id, link.peer_id)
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
        except Closed as exc:
            self._count_close(link, exc)
            if link.sock is sock:
                link.last_error = f"connection lost: {exc}"
        finally:
            writer.cancel()
            if link.sock is sock:
                self._detach(link)
                if self.on_link_down is not None:
                    self.on_link_down(link.peer_id)
            self._links_log.info(("down", link.peer_id), "site %d: link to site %d down (%s)",
                                 self.site_id, link.peer_id, link.last_error)

    def _note_epoch(self, link: Link, epoch: int) -> None:
        """A new instance of the peer (or one that does not say, epoch 0): its packets'
        numbering starts again, so the loop must take them whatever their number. Posted
        before any packet of the connection, on the same channel, so it is seen first."""
        if epoch == 0 or epoch != link.peer_epoch:
            link.peer_epoch = epoch
            link.epoch_changes += 1
            self.runtime.reset_peer_order(link.peer_id)

    def _count_close(self, link: Link | None, exc: Closed) -> None:
        """A connection closed with 1009 (a frame over the size limit) is counted."""
        if exc.code == CLOSE_MESSAGE_TOO_BIG:
            self._count(link, "oversized")

    def _attach(self, link: Link, sock: Socket, udp: UdpLink | None = None) -> None:
        if link.emulator is not None:
            link.emulator.close()
        if link.udp is not None:
            link.udp.close()
        link.udp = udp
        link.ws_reason = ("this site runs --transport ws" if self.transports.mode == "ws"
                          else f"site {link.peer_id} offers no datagrams")
        if udp is not None:
            self.transports.open(udp, lambda data, now_s: self._on_datagram(link, udp, data, now_s))
        link.sock = sock
        link.stats = LinkStats()
        link.queue = asyncio.Queue(SEND_QUEUE_FRAMES)
        link.seq, link.echo_send_s = 0, -1.0
        link.garbage = GarbageMeter()
        link.close_request = None
        link.connected_since_s = time.monotonic()
        link.connects += 1
        link.last_error = None
        link.emulator = (LinkEmulator(link.outgoing, lambda frame: self._send_frame(link, frame),
                                      rng=random.Random(self._rng.random()))
                         if link.outgoing is not None else None)

    def _detach(self, link: Link) -> None:
        link.sock = None
        link.queue = None
        if link.emulator is not None:
            link.emulator.close()
        if link.udp is not None:
            link.udp.close()
            link.udp = None

    @staticmethod
    async def _write(link: Link, sock: Socket, queue: asyncio.Queue[bytes | str] | None) -> None:
        assert queue is not None
        try:
            while True:
                item = await queue.get()
                await sock.send(item)
                link.tx_frames += 1
        except Closed:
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
        udp = link.udp
        frame = encode_packet_frame(link.seq, now, echo_t, hold, data, self.epoch,
                                    udp.flags(now) if udp is not None else 0)
        if link.emulator is not None:
            link.emulator.submit(frame)
        else:
            self._send_frame(link, frame)

    def _send_frame(self, link: Link, frame: bytes) -> None:
        """One packet frame out, as a datagram when the link's choice says so (at
        release, past the emulator), else on the websocket."""
        udp = link.udp
        if udp is not None:
            now = time.monotonic()
            if udp.choice.current(now) == "udp":
                if udp.send_frame(frame, now):
                    link.tx_frames += 1
                else:
                    link.tx_udp_failed += 1
                return
        link.enqueue(frame)

    # ------------------------------------------------------------------ incoming
    def _count(self, link: Link | None, reason: str) -> None:
        self.runtime.rejected[f"peer:{reason}"] += 1
        if link is not None:
            link.rejected[reason] += 1

    def _count_udp(self, reason: str, n: int = 1) -> None:
        """A datagram dropped before it could be told whose it was (strangers, kernel)."""
        self.runtime.rejected[f"peer:{reason}"] += n

    def _reject(self, link: Link, reason: str, now_s: float) -> None:
        self._count(link, reason)
        if link.garbage.bad(now_s) and link.close_request is None:
            link.close_request = (CLOSE_POLICY_VIOLATION, "too many bad frames")
            self._warn.warning(("garbage", link.peer_id),
                               "site %d: closing site %d's link: it keeps sending bad frames (%s)",
                               self.site_id, link.peer_id, dict(link.rejected))

    def _on_message(self, link: Link, data: bytes | str) -> None:
        now = time.monotonic()
        if isinstance(data, str):
            self._on_control(link, data, now)
            return
        if len(data) > PACKET_FRAME_SIZE:
            self._reject(link, "oversized", now)
            return
        self._on_packet_frame(link, data, now)

    def _on_datagram(self, link: Link, udp: UdpLink, data: bytes, now: float) -> None:
        """A datagram read from the peer's socket: opened, then checked as a frame.
        Its own refusals (``udp_*``) never count toward closing the link."""
        if link.udp is not udp:
            return
        kind, value = udp.receive(data, now)
        if kind == "reject":
            assert isinstance(value, str)
            self._count(link, value)
        elif kind == "frame":
            assert isinstance(value, bytes)
            self._on_packet_frame(link, value, now)

    def _on_packet_frame(self, link: Link, data: bytes, now: float) -> None:
        """A binary frame from either transport: checked, measured, delivered."""
        try:
            header, payload = decode_packet_frame(data)
            packet = PeerPacket.from_bytes(payload)
        except PacketError as exc:
            self._reject(link, exc.reason, now)
            return
        if packet.site_id != link.peer_id:
            self._reject(link, "site", now)
            return
        if header.epoch != link.peer_epoch:     # not from the instance that shook hands
            self._reject(link, "epoch", now)
            return
        if link.udp is not None:
            link.udp.choice.on_peer_flag(bool(header.flags & FLAG_HEARS))
        if packet_violation(packet, self._limits) is not None:
            # refused; hostile (toward closing the link) only far beyond the limits: an
            # honest peer's diverged copy is the guard's and recovery's business
            if packet_violation(packet, self._hostile_limits) is not None:
                self._reject(link, "range", now)
            else:
                self._count(link, "range")
            return
        st = link.stats
        fate = st.on_frame(header.seq, header.send_time_s, now)
        if fate == "implausible":               # a forged number: would poison the loss
            self._reject(link, "seq", now)
            return
        if header.echo_time_s >= 0.0:
            st.on_rtt(now - header.echo_time_s - header.echo_hold_s)
        if fate == "duplicate":
            return
        if fate == "new":
            link.echo_send_s, link.echo_arrival_s = header.send_time_s, now
        self.runtime.deliver_peer_packet(payload)

    def _on_control(self, link: Link, text: str, now_s: float) -> None:
        if len(text) > MAX_CONTROL_BYTES:
            self._reject(link, "oversized", now_s)
            return
        try:
            msg = parse_control(text, MAX_CONTROL_BYTES)
        except Refusal:
            self._reject(link, "malformed", now_s)
            return
        if msg["type"] in AGREEMENT_TYPES and self.on_agreement is not None:
            self.on_agreement(link.peer_id, msg)
            return
        if msg["type"] == "trial" and self.on_trial is not None:
            self.on_trial(link.peer_id, msg)
            return
        if msg["type"] != "session":
            self._reject(link, "control_type", now_s)
            return
        self._on_session_announcement(link, msg, now_s)

    # ------------------------------------------------------------------ agreed changes
    def send_control(self, text: str, *, exclude: int | None = None) -> int:
        """Queue a control frame (an agreement frame) to every connected peer but
        ``exclude``; returns how many links took it."""
        sent = 0
        for link in self._links.values():
            if link.peer_id != exclude and link.connected:
                link.enqueue(text)
                sent += 1
        return sent

    def links_down(self) -> list[int]:
        """The session peers this site has no open link to."""
        return [pid for pid, link in self._links.items() if not link.connected]

    def clock_offsets_s(self) -> dict[int, float]:
        """Each connected peer's monotonic clock minus this site's (s), from the newest
        frame's send time and its arrival less half the median round trip (NTP's
        estimate, exact for a symmetric path)."""
        now = time.monotonic()
        out: dict[int, float] = {}
        for pid, link in self._links.items():
            if not link.connected or link.echo_send_s < 0.0:
                continue
            rtt = link.stats.summary(now).get("rtt_median_s")
            if rtt is not None:
                out[pid] = link.echo_send_s - (link.echo_arrival_s - float(rtt) / 2.0)
        return out

    # ------------------------------------------------------------------ session changes
    async def broadcast_session(self, session: Session) -> None:
        """Announce a validated change (already applied here) to every peer."""
        text = self._flood.announce(session)
        for link in self._links.values():
            if link.connected:
                link.enqueue(text)

    def _on_session_announcement(self, link: Link, msg: dict[str, Any], now_s: float) -> None:
        verdict = self._flood.decide(msg, self.runtime.session)
        if verdict.reject is not None:
            self._reject(link, verdict.reject, now_s)
            return
        if verdict.forward is None:
            return
        for other in self._links.values():   # flood once: every site sees every change
            if other is not link and other.connected:
                other.enqueue(verdict.forward)
        new = verdict.apply
        if new is None:
            return
        log.info("site %d: session change from site %s (%s, fingerprint %s)",
                 self.site_id, msg.get("origin"), new.scheme, new.fingerprint())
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
        stall = self._stall
        stall.restart(time.monotonic())
        while not self._stopping:
            await asyncio.sleep(MAINTENANCE_PERIOD_S)
            now = time.monotonic()
            dt, late = stall.wake(now)
            if late > 0.0:
                log.warning("site %d: event loop stalled %.0f ms; holding prediction horizons",
                            self.site_id, late * 1e3)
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
                if link.udp is not None:
                    self._keep_datagrams(link, link.udp, now)
                if not stall.holding(now):
                    self._update_horizon(link, stall.step_dt_s(dt))

    def _keep_datagrams(self, link: Link, udp: UdpLink, now: float) -> None:
        """A probe when nothing went out by datagram for a probe period (so ``auto``
        finds the path again), and a line when the transport changes."""
        if udp.probe_due(now):
            udp.send_probe(now)
        if udp.choice.observe(now):
            now_on = udp.choice.current(now)
            self._links_log.info(("transport", link.peer_id), "site %d: link to site %d on %s (%s)",
                                 self.site_id, link.peer_id, now_on, udp.choice.reason(now))

    def _update_horizon(self, link: Link, dt_s: float) -> None:
        """Delay-aware prediction: the horizon follows the measured one-way delay."""
        st = link.stats
        h = link.horizon.step(st.rtt_low_s, st.rtt_samples, self._configured_delay_s(link.peer_id),
                              dt_s)
        if h is not None:
            self.runtime.set_prediction_horizon(link.peer_id, h)

    def _configured_delay_s(self, peer_id: int) -> float:
        return self.runtime.session.one_way_delay_s(self.site_id, peer_id)

    @property
    def stalls(self) -> int:
        """How often this process's event loop stalled (maintenance woke late)."""
        return self._stall.stalls

    # ------------------------------------------------------------------ reads
    def peers_status(self) -> list[dict[str, Any]]:
        """One entry per session peer, for ``GET /api/peers`` (ms, Hz, fractions)."""
        now = time.monotonic()
        return [peer_row(self._links[pid], site_id=self.site_id,
                         configured_delay_s=self._configured_delay_s(pid), now_s=now,
                         shaped_by=self.shaped_by)
                for pid in self._peer_ids]

    def set_emulation(self, peer_id: int, rtt_s: float, jitter_s: float = 0.0,
                      loss: float = 0.0) -> dict[str, Any]:
        """Change the emulated link to ``peer_id`` live (``PUT /api/links/ID/emulation``):
        this site delays its outgoing half, ``rtt_s / 2``, with ``jitter_s`` and ``loss``
        (the peer, set the same, delays the other half; ``emulated_rtt_ms`` then shows
        ``rtt_s``). ``KeyError`` for a site that is not a peer; ``ValueError`` for a bad
        value, or when this site does not emulate its links."""
        link = self._links[peer_id]
        if link.outgoing is None:
            raise ValueError("this site does not emulate its links (start it with --emulate-links)")
        old = link.outgoing
        new = LinkImpairment(rtt_s / 2.0, jitter_s, loss, old.loss_model, old.mean_burst_packets,
                             old.duplicate)
        link.outgoing = new
        link.emulated_rtt_s = rtt_s
        if link.emulator is not None:
            link.emulator.retune(new)
        return {"site": peer_id, "outgoing_one_way_delay_ms": new.one_way_delay_s * 1e3,
                "jitter_ms": jitter_s * 1e3, "loss": loss,
                "emulated_rtt_ms": link.emulated_rtt_s * 1e3}

    def metrics(self) -> dict[str, Any]:
        """Bridge counters for ``GET /api/metrics``: per peer, what was sent, dropped,
        emulated and rejected; and how often this process's event loop stalled."""
        ep = self.transports.endpoint
        return {"event_loop_stalls": self.stalls, "transport": self.transports.mode,
                "udp": ep.stats() if ep is not None else None,
                "peers": {str(pid): metrics_row(link) for pid, link in self._links.items()}}
