"""``/ws/device``: a haptic device (real or simulated client) streams samples, gets forces.

Protocol: :mod:`cohaptic.devices.ws_protocol`. The device opens with ``hello`` carrying the
session token; a wrong token or a bad hello closes with 1008. After ``welcome`` (whose
``max_force_n`` is the smaller of the device's and the session's limit), each ``sample``
goes to the loop through the runtime, and the loop answers every tick with a ``force``
echoing the newest sample's ``seq``/``t_s``. The loop, not this endpoint, applies the
safety rules, so they hold even when this process is slow: the force is clamped to the
limit, and ramps to zero once the newest sample is older than 20 ms
(:mod:`cohaptic.devices.force_safety`).

Bad frames (malformed, oversized, wrongly typed, non-finite) are dropped and counted by
reason in ``/api/metrics`` (``device:<reason>``); a client that keeps sending them
(:data:`MAX_CONSECUTIVE_BAD` in a row, or :data:`MAX_BAD_FRAMES` in all) is disconnected
with the policy close code 1008. One device per site at a time.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from fastapi import WebSocket, WebSocketDisconnect

from ..devices.ws_protocol import (
    CLOSE_POLICY_VIOLATION,
    MAX_FRAME_BYTES,
    DeviceMessageError,
    Hello,
    Sample,
    encode_force,
    encode_welcome,
    parse_device_message,
)
from .tokens import token_matches

__all__ = ["device_websocket", "HELLO_TIMEOUT_S", "MAX_CONSECUTIVE_BAD", "MAX_BAD_FRAMES"]

log = logging.getLogger("cohaptic.site")

HELLO_TIMEOUT_S = 5.0
MAX_CONSECUTIVE_BAD = 20
MAX_BAD_FRAMES = 200
CLOSE_TRY_AGAIN = 1013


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
    if rt.device != "ws":
        await websocket.close(code=CLOSE_POLICY_VIOLATION,
                              reason=f"this site runs --device {rt.device}, not ws")
        return
    if ctx.extra.get("device_busy"):
        await websocket.close(code=CLOSE_TRY_AGAIN, reason="a device is already attached")
        return
    ctx.extra["device_busy"] = True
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
        await _receive_samples(websocket, rt)
    except WebSocketDisconnect:
        pass
    finally:
        sender.cancel()
        with contextlib.suppress(BaseException):
            await sender
        rt.set_force_handler(None)
        rt.device_detached()
        ctx.extra["device_busy"] = False
        log.info("site %d: device %r detached", rt.site_id, hello.name)


async def _receive_samples(websocket: WebSocket, rt) -> None:
    bad_in_row = bad_total = 0
    while True:
        frame = _frame(await websocket.receive())
        try:
            if frame is None:
                raise DeviceMessageError("type", "empty frame")
            if len(frame) > MAX_FRAME_BYTES:
                raise DeviceMessageError("size", f"frame of {len(frame)} bytes exceeds {MAX_FRAME_BYTES}")
            msg = parse_device_message(frame)
            if not isinstance(msg, Sample):
                raise DeviceMessageError("type", "hello after the handshake")
        except DeviceMessageError as exc:
            rt.rejected[f"device:{exc.reason}"] += 1
            bad_in_row += 1
            bad_total += 1
            if bad_in_row >= MAX_CONSECUTIVE_BAD or bad_total >= MAX_BAD_FRAMES:
                rt.rejected["device:disconnected"] += 1
                await websocket.close(code=CLOSE_POLICY_VIOLATION,
                                      reason=f"too many bad frames (last: {exc.reason})")
                return
            continue
        bad_in_row = 0
        rt.deliver_device_sample(msg.seq, msg.t_s, msg.position_m, msg.velocity_m_per_s)
