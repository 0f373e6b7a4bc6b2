"""``/ws/device``: a haptic device (real or simulated client) streams samples, gets forces.

Protocol: :mod:`cohaptic.devices.ws_protocol`. The device opens with ``hello`` carrying the
session token (a wrong one closes with 1008); after ``welcome``, samples go to the loop
through the runtime, coalesced (newest wins, at most one per control period), and the loop
answers each tick with a ``force``. The loop, not this endpoint, applies the safety rules
(clamp, stale ramp), so they hold even when this process is slow. Bad frames are dropped
and counted by reason (``device:<reason>``); a client that keeps sending them is closed
with 1008. One device per site at a time. Limits and reasons: ``docs/site.md``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any

from fastapi import WebSocket, WebSocketDisconnect

from ...devices.ws_protocol import (
    CLOSE_POLICY_VIOLATION,
    MAX_FRAME_BYTES,
    DeviceMessageError,
    Hello,
    Sample,
    SampleGate,
    encode_force,
    encode_welcome,
    parse_device_message,
)
from ...engine import defaults as D
from ...security.tokens import token_matches

__all__ = ["device_websocket", "HELLO_TIMEOUT_S", "MAX_CONSECUTIVE_BAD", "MAX_BAD_FRAMES",
           "TokenBucket", "POST_BURST"]

log = logging.getLogger("cohaptic.site")

HELLO_TIMEOUT_S = 5.0
MAX_CONSECUTIVE_BAD = 20
MAX_BAD_FRAMES = 200
CLOSE_TRY_AGAIN = 1013
CLOSE_MESSAGE_TOO_BIG = 1009
YIELD_EVERY_FRAMES = 16       # a flooding client gives the event loop back this often
PARSE_BUDGET_HZ = 2000.0      # frames parsed on arrival per client and second ...
PARSE_BURST = 200             # ... with this burst; beyond, parsed only when posted
POST_BURST = 2                # samples posted to the loop: one per control period on
                              # average, two back to back after a late one


class TokenBucket:
    """``rate_hz`` grants a second on average, at most ``burst`` at once: the budget of
    the frames parsed on arrival and of the samples posted to the loop. Pure (the
    caller passes the time), so its bounds can be checked against a closed form."""

    __slots__ = ("rate_hz", "burst", "tokens", "t_s")

    def __init__(self, rate_hz: float, burst: float, now_s: float) -> None:
        self.rate_hz, self.burst = rate_hz, burst
        self.tokens, self.t_s = float(burst), now_s

    def _refill(self, now_s: float) -> None:
        self.tokens = min(self.burst, self.tokens + max(0.0, now_s - self.t_s) * self.rate_hz)
        self.t_s = max(self.t_s, now_s)

    def take(self, now_s: float) -> bool:
        """One grant now, if there is one."""
        self._refill(now_s)
        if self.tokens >= 1.0 - 1e-9:         # a timer set by wait_s may fire a hair early
            self.tokens = max(0.0, self.tokens - 1.0)
            return True
        return False

    def wait_s(self, now_s: float) -> float:
        """How long until :meth:`take` would grant (0: now)."""
        self._refill(now_s)
        return max(0.0, (1.0 - self.tokens) / self.rate_hz)


class _ForceOut:
    """Newest force from the loop, sent by one task; a slow client sees the newest only."""

    def __init__(self) -> None:
        self.latest: tuple[int, float, tuple[float, float, float]] | None = None
        self.event = asyncio.Event()
        self.sent = 0

    def __call__(self, seq: int, t_s: float, force: tuple[float, float, float]) -> None:
        self.latest = (seq, t_s, force)
        self.event.set()

    async def run(self, websocket: WebSocket) -> None:
        while True:
            await self.event.wait()
            self.event.clear()
            if self.latest is None:
                continue
            seq, t_s, f = self.latest
            await websocket.send_text(encode_force(seq=max(0, seq), t_s=t_s, force_n=f))
            self.sent += 1


def _frame(message: dict) -> str | bytes | None:
    if message.get("type") == "websocket.disconnect":
        raise WebSocketDisconnect(message.get("code", 1000))
    text = message.get("text")
    return text if text is not None else message.get("bytes")


async def device_websocket(websocket: WebSocket) -> None:
    ctx = websocket.app.state.ctx
    rt = ctx.runtime
    await websocket.accept()
    try:
        first = _frame(await asyncio.wait_for(websocket.receive(), HELLO_TIMEOUT_S))
    except (asyncio.TimeoutError, WebSocketDisconnect):
        rt.rejected["device:no_hello"] += 1
        with contextlib.suppress(Exception):
            await websocket.close(code=CLOSE_POLICY_VIOLATION, reason="no hello")
        return
    try:
        hello = parse_device_message(first or "")
    except DeviceMessageError as exc:
        rt.rejected[f"device:{exc.reason}"] += 1
        await websocket.close(code=CLOSE_POLICY_VIOLATION, reason=f"bad hello: {exc}"[:120])
        return
    if not isinstance(hello, Hello):
        rt.rejected["device:type"] += 1
        await websocket.close(code=CLOSE_POLICY_VIOLATION, reason="the first message must be hello")
        return
    if not token_matches(ctx.token, hello.token):
        rt.rejected["device:token"] += 1
        await websocket.close(code=CLOSE_POLICY_VIOLATION, reason="wrong token")
        return
    if ctx.source_limits is not None:     # a device now: no longer a stranger's connection
        ctx.source_limits.authenticated(websocket.scope.get("client"))
    if rt.device != "ws":
        await websocket.close(code=CLOSE_POLICY_VIOLATION,
                              reason=f"this site runs --device {rt.device}, not ws")
        return
    if ctx.device_busy:
        await websocket.close(code=CLOSE_TRY_AGAIN, reason="a device is already attached")
        return
    ctx.device_busy = True
    limit = min(hello.max_force_n, rt.session.site(rt.site_id).max_force_n)
    out = _ForceOut()
    rt.set_force_handler(out)
    rt.device_attached(limit)
    sender = asyncio.get_running_loop().create_task(out.run(websocket))
    log.info("site %d: device %r attached (dof %d, max force %.3g N)", rt.site_id, hello.name,
             hello.dof, limit)
    try:
        await websocket.send_text(encode_welcome(site=rt.site_id,
                                                 control_period_s=rt.session.control_period_s,
                                                 max_force_n=limit))
        await _receive_samples(websocket, rt, SampleGate(hello.workspace_m,
                                                         D.PLAUSIBLE_SPEED_M_PER_S))
    except WebSocketDisconnect as exc:
        if exc.code == CLOSE_MESSAGE_TOO_BIG:      # the server cut a frame over its limit
            rt.rejected["device:oversized"] += 1
    finally:
        sender.cancel()
        with contextlib.suppress(BaseException):
            await sender
        rt.set_force_handler(None)
        rt.device_detached()
        ctx.device_busy = False
        log.info("site %d: device %r detached", rt.site_id, hello.name)


class _Intake:
    """Newest sample wins: one is checked and posted to the loop per control period on
    average (:data:`POST_BURST` back to back, so a sample that follows a late one close
    behind is not held for a period: held, it missed its tick and the device's force
    came a millisecond late), the rest counted as coalesced. Frames are parsed on arrival
    (a bad one is counted by its reason) up to :data:`PARSE_BUDGET_HZ` per client;
    beyond that budget a frame is kept raw and parsed only if it is the one posted, so a
    flood costs no more."""

    def __init__(self, rt, gate: SampleGate) -> None:
        self.rt, self.gate = rt, gate
        now = time.monotonic()
        self.posts = TokenBucket(1.0 / rt.session.control_period_s, POST_BURST, now)
        self.parses = TokenBucket(PARSE_BUDGET_HZ, PARSE_BURST, now)
        self.pending: Sample | str | bytes | None = None
        self.timer: asyncio.TimerHandle | None = None
        self.bad_in_row = self.bad_total = 0
        self.close_reason: str | None = None

    def _parse(self, frame: str | bytes) -> Sample | None:
        try:
            msg = parse_device_message(frame)
            if not isinstance(msg, Sample):
                raise DeviceMessageError("type", "hello after the handshake")
        except DeviceMessageError as exc:
            self.bad(exc.reason)
            return None
        return msg

    def offer(self, frame: str | bytes) -> None:
        now = time.monotonic()
        item: Sample | str | bytes | None = frame
        if self.parses.take(now):
            item = self._parse(frame)
            if item is None:
                return
        if self.pending is not None:
            self.rt.rejected["device:coalesced"] += 1
        self.pending = item
        if self.timer is not None:            # a post is due already: it takes this one
            return
        wait = self.posts.wait_s(now)
        if wait <= 0.0:
            self.flush()
        else:
            self.timer = asyncio.get_running_loop().call_later(wait, self.flush)

    def flush(self) -> None:
        self.timer = None
        item, self.pending = self.pending, None
        if item is None or self.close_reason is not None:
            return
        now = time.monotonic()
        self.posts.take(now)
        msg = item if isinstance(item, Sample) else self._parse(item)
        if msg is None:
            return
        try:
            self.gate.check(msg, now, self._box())
        except DeviceMessageError as exc:
            self.bad(exc.reason)
            return
        self.bad_in_row = 0
        self.rt.deliver_device_sample(msg.seq, msg.t_s, msg.position_m, msg.velocity_m_per_s)

    def _box(self) -> tuple[Any, Any] | None:
        """(centre, half extents) of this site's box copy now (None before the loop's
        first snapshot)."""
        snap = self.rt.latest_snapshot()
        if snap is None:
            return None
        return tuple(snap.box_pos), tuple(self.rt.session.box.half_extents_m)

    def bad(self, reason: str) -> None:
        self.rt.rejected[f"device:{reason}"] += 1
        self.bad_in_row += 1
        self.bad_total += 1
        if self.bad_in_row >= MAX_CONSECUTIVE_BAD or self.bad_total >= MAX_BAD_FRAMES:
            self.close_reason = f"too many bad frames (last: {reason})"

    def cancel(self) -> None:
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None


async def _receive_samples(websocket: WebSocket, rt, gate: SampleGate) -> None:
    intake = _Intake(rt, gate)
    frames = 0
    try:
        while intake.close_reason is None:
            frame = _frame(await websocket.receive())
            if frame is None:
                intake.bad("type")
            elif len(frame) > MAX_FRAME_BYTES:
                intake.bad("size")
            else:
                intake.offer(frame)
            frames += 1
            if frames % YIELD_EVERY_FRAMES == 0:
                await asyncio.sleep(0)      # queued frames do not yield by themselves
    finally:
        intake.cancel()
    rt.rejected["device:disconnected"] += 1
    await websocket.close(code=CLOSE_POLICY_VIOLATION, reason=intake.close_reason)
