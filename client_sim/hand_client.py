"""A simulated user's hand and device, connected to a site's ``/ws/device``.

The client is what a real device would be to the site: it says ``hello``, then streams
position samples at the device rate on absolute deadlines, and renders the forces the
site sends back on a simulated hand (the engine's :class:`SimulatedHand`: mass mh with
arm impedance toward a behaviour's intent). Like a real device it clamps what it renders
to the effective force limit and fades it out when forces stop arriving.

If the site goes away it reconnects with capped exponential backoff, keeping its hand
and its behaviour's clock (the person does not start over). A bad token or hello is
final: the site closed with 1008 and retrying would not help. SIGINT/SIGTERM end it
cleanly with a normal websocket close.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import random
import signal
import time
from dataclasses import dataclass, field
from typing import Callable

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from cohaptic.devices.force_safety import RAMP_S, STALE_AFTER_S, safe_force
from cohaptic.devices.ws_protocol import (CLOSE_POLICY_VIOLATION, MAX_FRAME_BYTES, DeviceMessageError,
                                        Force, Welcome, encode_hello, encode_sample, parse_site_message)
from cohaptic.engine import defaults as D
from cohaptic.engine.backoff import backoff_delay_s
from cohaptic.engine.errors import CohapticError
from cohaptic.engine.session import Session
from cohaptic.engine.users import Behaviour, SimulatedHand

from .behaviours import make_behaviour

__all__ = ["ClientError", "ClientOptions", "ClientStats", "HandClient"]

log = logging.getLogger("cohaptic.client")

HANDSHAKE_TIMEOUT_S = 5.0
MAX_CATCH_UP_STEPS = 50        # woke this many periods late: stop catching up, resync the clock
# Flow control: a haptic stream wants the newest sample, not a queue of old ones. Samples
# the site has not answered yet (by echoing their seq in a force) are "in flight"; past
# this much device time in flight, samples are skipped (the hand is still simulated) and
# only a probe goes out every PROBE_INTERVAL_S, so an overloaded site sees fresh data
# with bounded latency instead of an ever-growing socket queue.
MAX_IN_FLIGHT_S = 0.025
PROBE_INTERVAL_S = 0.02


class ClientError(CohapticError):
    """The site refused this client (bad token or hello), or the options are unusable."""


@dataclass
class ClientOptions:
    site_url: str
    token: str
    behaviour: str = "sine"
    rate_hz: float = 1000.0
    dof: int = 2
    session: Session | None = None
    name: str = "cohaptic-client"
    max_force_n: float = D.MAX_FORCE_N
    workspace_m: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (-0.15, -0.15, -0.15), (0.15, 0.15, 0.15))
    trace: str | None = None
    script: str | None = None
    duration_s: float | None = None      # stop after this long connected in total
    initial_backoff_s: float = 0.1
    max_backoff_s: float = 5.0
    record_round_trips: bool = False

    def __post_init__(self) -> None:
        if self.dof not in (2, 3):
            raise ClientError(f"--dof must be 2 or 3, got {self.dof}")
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 20_000.0):
            raise ClientError(f"--rate-hz must be within 1..20000, got {self.rate_hz}")
        if not self.site_url.startswith(("ws://", "wss://")):
            raise ClientError(f"--site must be a ws:// or wss:// URL, got {self.site_url!r}")


@dataclass
class ClientStats:
    connects: int = 0
    samples_sent: int = 0
    samples_skipped: int = 0             # held back by flow control (site behind)
    forces_received: int = 0
    forces_rejected: int = 0
    site_id: int | None = None
    max_force_n: float | None = None
    max_rendered_force_n: float = 0.0
    rendered_force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)   # on the hand, last step
    round_trips_s: list[float] = field(default_factory=list)


class HandClient:
    """One simulated user. ``run()`` returns when stopped (or after ``duration_s``)."""

    def __init__(self, options: ClientOptions, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.options = options
        self.stats = ClientStats()
        self._clock = clock
        self._stop = asyncio.Event()
        self._hand: SimulatedHand | None = None
        self._behaviour: Behaviour | None = None
        self._behaviour_t_s = 0.0          # the person's clock: survives reconnects
        self._connected_s = 0.0
        self._force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._force_at_s = -math.inf
        self._sent_at: dict[int, float] = {}
        self._site_built: int | None = None
        self._seq = 0                      # one per simulated device tick, across reconnects
        self._echoed_seq = -1              # newest seq the site has answered
        self._last_send_s = -math.inf

    @property
    def hand(self) -> SimulatedHand | None:
        """The simulated hand, once connected."""
        return self._hand

    def stop(self) -> None:
        """Ask :meth:`run` to finish."""
        self._stop.set()

    # ------------------------------------------------------------------ connection loop
    async def run(self) -> ClientStats:
        """Connect, stream and reconnect with backoff until stopped or done."""
        o = self.options
        rng = random.Random()
        attempt = 0
        backoff = backoff_delay_s(attempt, rng, initial_s=o.initial_backoff_s, cap_s=o.max_backoff_s)
        while not self._stop.is_set() and not self._done():
            try:
                async with connect(o.site_url, open_timeout=HANDSHAKE_TIMEOUT_S, compression=None,
                                   max_size=MAX_FRAME_BYTES, ping_interval=None) as ws:
                    await self._handshake(ws)
                    attempt = 0
                    backoff = backoff_delay_s(attempt, rng, initial_s=o.initial_backoff_s,
                                              cap_s=o.max_backoff_s)
                    await self._stream(ws)
                    if self._stop.is_set() or self._done():
                        await ws.close()
                        break
            except ConnectionClosed as exc:
                rcvd = exc.rcvd
                if rcvd is not None and rcvd.code == CLOSE_POLICY_VIOLATION:
                    raise ClientError(f"site refused this device: {rcvd.reason or 'policy violation'}") from None
                log.warning("site connection lost (%s); reconnecting in %.1f s", exc, backoff)
            except (OSError, InvalidHandshake, asyncio.TimeoutError) as exc:
                log.warning("site %s not reachable (%s); retrying in %.1f s", o.site_url,
                            exc or type(exc).__name__, backoff)
            except InvalidURI as exc:
                raise ClientError(f"bad --site URL: {exc}") from None
            try:
                await asyncio.wait_for(self._stop.wait(), backoff)
            except asyncio.TimeoutError:
                pass
            attempt += 1
            backoff = backoff_delay_s(attempt, rng, initial_s=o.initial_backoff_s,
                                      cap_s=o.max_backoff_s)
        return self.stats

    def _done(self) -> bool:
        d = self.options.duration_s
        return d is not None and self._connected_s >= d

    async def _handshake(self, ws: ClientConnection) -> Welcome:
        o = self.options
        await ws.send(encode_hello(token=o.token, name=o.name, dof=o.dof, workspace_m=o.workspace_m,
                                   max_force_n=o.max_force_n, rate_hz=o.rate_hz))
        raw = await asyncio.wait_for(ws.recv(), HANDSHAKE_TIMEOUT_S)
        try:
            msg = parse_site_message(raw)
        except DeviceMessageError as exc:
            raise ClientError(f"site sent a bad welcome: {exc}") from None
        if not isinstance(msg, Welcome):
            raise ClientError(f"site answered hello with {msg.type!r}, expected 'welcome'")
        self.stats.connects += 1
        self.stats.site_id = msg.site
        self.stats.max_force_n = min(msg.max_force_n, o.max_force_n)
        self._prepare(msg.site)
        log.info("connected to %s as site %d (max force %.3g N, %s, %g Hz)", o.site_url, msg.site,
                 self.stats.max_force_n, o.behaviour, o.rate_hz)
        return msg

    def _prepare(self, site_id: int) -> None:
        """Build the person and hand on the first welcome (or if the site id changed)."""
        if self._site_built == site_id:
            return
        o = self.options
        behaviour = make_behaviour(o.behaviour, session=o.session, site_id=site_id,
                                   trace=o.trace, script=o.script)
        mass = D.HAND_MASS_KG
        if o.session is not None and site_id in o.session.site_ids:
            mass = o.session.site(site_id).hand_mass_kg
        start = behaviour.command(0.0).intent_position_m
        self._behaviour = behaviour
        self._hand = SimulatedHand(mass_kg=mass, position_m=self._planar(start),
                                   control_period_s=1.0 / o.rate_hz)
        self._behaviour_t_s = 0.0
        self._site_built = site_id

    def _planar(self, v: tuple[float, float, float]) -> tuple[float, float, float]:
        return (v[0], v[1], 0.0) if self.options.dof == 2 else v

    # ------------------------------------------------------------------ streaming
    async def _stream(self, ws: ClientConnection) -> None:
        receiver = asyncio.create_task(self._receive(ws))
        try:
            await self._send_loop(ws, receiver)
        finally:
            receiver.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await receiver      # re-raises the receiver's own failure (e.g. a 1008 close)

    async def _send_loop(self, ws: ClientConnection, receiver: asyncio.Task[None]) -> None:
        o = self.options
        period = 1.0 / o.rate_hz
        hand, behaviour = self._hand, self._behaviour
        assert hand is not None and behaviour is not None
        next_s = self._clock()
        self._echoed_seq = self._seq - 1   # a new connection: nothing in flight yet
        max_in_flight = max(1, round(MAX_IN_FLIGHT_S * o.rate_hz))
        while not self._stop.is_set() and not self._done() and not receiver.done():
            now = self._clock()
            if next_s > now:
                await asyncio.sleep(next_s - now)
                now = self._clock()
            steps = 0
            while next_s <= now and steps < MAX_CATCH_UP_STEPS:
                # Late wake-ups (the event loop sleeps in whole milliseconds) are caught up
                # step by step: simulated time stays true and the sample rate stays the
                # device rate, in bursts, as a USB device's would.
                self._step(hand, behaviour, period, next_s)
                if (self._seq - self._echoed_seq <= max_in_flight
                        or now - self._last_send_s >= PROBE_INTERVAL_S):
                    await self._send_sample(ws, hand, self._seq)
                    self._last_send_s = now
                else:
                    self.stats.samples_skipped += 1
                self._seq += 1
                next_s += period
                steps += 1
            if steps == MAX_CATCH_UP_STEPS:
                next_s = now + period

    async def _send_sample(self, ws: ClientConnection, hand: SimulatedHand, seq: int) -> None:
        self._sent_at[seq] = self._clock()
        if len(self._sent_at) > 4096:
            self._sent_at.pop(next(iter(self._sent_at)))
        p, v = hand.position, hand.velocity
        await ws.send(encode_sample(seq=seq, t_s=self._behaviour_t_s,
                                    position_m=self._planar((p[0], p[1], p[2])),
                                    velocity_m_per_s=self._planar((v[0], v[1], v[2]))))
        self.stats.samples_sent += 1

    def _step(self, hand: SimulatedHand, behaviour: Behaviour, period: float, at_s: float) -> None:
        limit = self.stats.max_force_n or 0.0
        f = safe_force(self._force_n, limit, at_s - self._force_at_s,
                       stale_after_s=STALE_AFTER_S, ramp_s=RAMP_S)
        f = self._planar(f)
        hand.step(behaviour.command(self._behaviour_t_s), f, period)
        if self.options.dof == 2:
            hand.position[2] = hand.velocity[2] = 0.0
        self.stats.rendered_force_n = f
        self.stats.max_rendered_force_n = max(self.stats.max_rendered_force_n, math.hypot(*f))
        self._behaviour_t_s += period
        self._connected_s += period

    async def _receive(self, ws: ClientConnection) -> None:
        async for raw in ws:
            try:
                msg = parse_site_message(raw)
            except DeviceMessageError as exc:
                self.stats.forces_rejected += 1
                if self.stats.forces_rejected in (1, 10, 100, 1000):
                    log.warning("rejected message from site (%s); %d so far", exc, self.stats.forces_rejected)
                continue
            if not isinstance(msg, Force):
                self.stats.forces_rejected += 1
                continue
            now = self._clock()
            self._force_n, self._force_at_s = msg.force_n, now
            self.stats.forces_received += 1
            if msg.seq > self._echoed_seq:
                self._echoed_seq = msg.seq
            sent = self._sent_at.pop(msg.seq, None)
            if sent is not None and self.options.record_round_trips:
                self.stats.round_trips_s.append(now - sent)


def install_signal_handlers(client: HandClient) -> None:
    """SIGINT/SIGTERM stop the client cleanly (a normal close, then exit 0)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, client.stop)
