"""A timed UDP stream across namespaces: how long the path holds each packet, one way.

``recv`` binds a port and writes, for each datagram, its sequence number and one-way
delay (arrival minus the send time it carries; namespaces share CLOCK_MONOTONIC, so the
two ends read one clock); ``send`` sends ``count`` datagrams at ``rate_hz``, like the
sites' 125 Hz peer stream. Run as ``python -m cohaptic.netpath.stream recv|send ...``
inside each namespace (``SiteNet.popen``); the receiver stops after ``idle_s`` without
a datagram and writes its JSON record.
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import sys
import time
from typing import Sequence

__all__ = ["send", "receive", "main"]

_FMT = struct.Struct("!Qd")  # sequence, send time (CLOCK_MONOTONIC, s)


def send(host: str, port: int, *, count: int, rate_hz: float, size: int = 64) -> None:
    """``count`` datagrams to host:port, each ``1 / rate_hz`` after the last (on a schedule,
    so a late wake does not slow the stream)."""
    pad = b"\0" * max(0, size - _FMT.size)
    period = 1.0 / rate_hz
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        start = time.monotonic()
        for seq in range(count):
            due = start + seq * period
            while (wait := due - time.monotonic()) > 0:
                time.sleep(wait)
            s.sendto(_FMT.pack(seq, time.monotonic()) + pad, (host, port))


def receive(host: str, port: int, *, idle_s: float, first_timeout_s: float) -> dict:
    """{"seq": [...], "one_way_s": [...]} of the datagrams received until ``idle_s`` passes
    without one (or ``first_timeout_s`` before the first)."""
    seqs: list[int] = []
    delays: list[float] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind((host, port))
        print("stream: listening", flush=True)
        s.settimeout(first_timeout_s)
        while True:
            try:
                data = s.recv(2048)
            except socket.timeout:
                break
            now = time.monotonic()
            if len(data) < _FMT.size:
                continue
            seq, sent = _FMT.unpack_from(data)
            seqs.append(seq)
            delays.append(now - sent)
            s.settimeout(idle_s)
    return {"seq": seqs, "one_way_s": delays}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cohaptic.netpath.stream")
    sub = p.add_subparsers(dest="role", required=True)
    r = sub.add_parser("recv")
    r.add_argument("--host", default="0.0.0.0")
    r.add_argument("--port", type=int, required=True)
    r.add_argument("--idle-s", type=float, default=1.0)
    r.add_argument("--first-timeout-s", type=float, default=30.0)
    r.add_argument("--out", required=True)
    s = sub.add_parser("send")
    s.add_argument("--host", required=True)
    s.add_argument("--port", type=int, required=True)
    s.add_argument("--count", type=int, default=500)
    s.add_argument("--rate-hz", type=float, default=125.0)
    s.add_argument("--size", type=int, default=64)
    for q in (r, s):
        q.add_argument("--realtime", action="store_true",
                       help="SCHED_FIFO where permitted: measure the path, not the scheduler")
    a = p.parse_args(argv)
    if a.realtime:
        from .delayer import realtime

        realtime(50)
    if a.role == "recv":
        rec = receive(a.host, a.port, idle_s=a.idle_s, first_timeout_s=a.first_timeout_s)
        with open(a.out, "w") as fh:
            json.dump(rec, fh)
    else:
        send(a.host, a.port, count=a.count, rate_hz=a.rate_hz, size=a.size)
    return 0


if __name__ == "__main__":
    sys.exit(main())
