"""A real ``cohaptic mirror`` process on loopback, and small UDP endpoints that use it.

``MirrorProcess`` is started and stopped by the test (each test its own, so no counter
is shared); ``Endpoint`` is a link's end as a site would be one: it re-registers every
second by itself (a background thread) and sends wrapped datagrams at a steady rate,
counting what comes back from its peer.
"""

from __future__ import annotations

import json
import os
import secrets
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

import httpx

from cohaptic.mirror.client import Registration
from cohaptic.mirror.wire import KIND_SITE, unwrap_data, wrap_data

from site_helpers import free_port, wait_until

__all__ = ["MirrorProcess", "Endpoint", "free_udp_port", "MIRROR_TOKEN"]

MIRROR_TOKEN = "mirror-test-token-0123"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MirrorProcess:
    """``cohaptic mirror`` on 127.0.0.1 (restartable on the same ports)."""

    def __init__(self, tmp_path: Path, extra_args: Sequence[str] = ()) -> None:
        self.tmp_path = tmp_path
        self.port, self.status_port = free_udp_port(), free_port()
        self.token_file = tmp_path / "mirror-token"
        self.token_file.write_text(MIRROR_TOKEN + "\n")
        self.extra_args = list(extra_args)
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    @property
    def url(self) -> str:
        return f"udp://127.0.0.1:{self.port}"

    def start(self) -> "MirrorProcess":
        self.starts += 1
        log = self.tmp_path / f"mirror-{self.starts}.log"
        args = [sys.executable, "-m", "cohaptic.cli", "mirror", "--listen",
                f"127.0.0.1:{self.port}", "--token-file", str(self.token_file),
                "--status-port", str(self.status_port), "--log-interval-s", "2",
                *self.extra_args]
        with log.open("wb") as fh:
            self.proc = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT,
                                         env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                         start_new_session=True)
        self.log_path = log
        wait_until(self._answers, 60.0, f"the mirror did not serve its status:\n{self.log()}",
                   poll_s=0.1)
        return self

    def _answers(self) -> bool:
        assert self.proc is not None and self.proc.poll() is None, self.log()
        try:
            self.status()
            return True
        except (httpx.HTTPError, json.JSONDecodeError):
            return False

    def status(self) -> dict[str, Any]:
        r = httpx.get(f"http://127.0.0.1:{self.status_port}/", timeout=5.0)
        return r.json()

    def drops(self, reason: str) -> int:
        return int(self.status()["dropped"][reason])

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.proc else ""

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


class Endpoint:
    """One end of a link through the mirror: registers every second, sends ``rate_hz``
    wrapped datagrams carrying its send time, and records what its peer's arrive as."""

    def __init__(self, mirror: MirrorProcess, site_id: int, link_id: int, *,
                 rate_hz: float = 50.0, echo: bool = False) -> None:
        self.mirror_addr = ("127.0.0.1", mirror.port)
        self.site_id, self.link_id, self.rate_hz, self.echo = site_id, link_id, rate_hz, echo
        self.reg = Registration(MIRROR_TOKEN, KIND_SITE, site_id, link_id)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.received = 0
        self.foreign = 0                 # datagrams of another link, or not the mirror's
        self.rtts_s: list[float] = []
        self.sending = True
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._threads = [threading.Thread(target=self._send_loop, daemon=True),
                         threading.Thread(target=self._receive_loop, daemon=True)]
        for t in self._threads:
            t.start()

    def _send_loop(self) -> None:
        next_hello = 0.0
        period = 1.0 / self.rate_hz
        while not self._stop.wait(period):
            now = time.monotonic()
            if now >= next_hello:
                self.sock.sendto(self.reg.hello(now), self.mirror_addr)
                next_hello = now + 1.0
            if self.sending:
                self.sock.sendto(wrap_data(self.link_id, b"T" + str(time.monotonic()).encode()),
                                 self.mirror_addr)

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(2048)
            except (socket.timeout, OSError):
                continue
            now = time.monotonic()
            if self.reg.on_ack(data, now):
                continue
            wrapped = unwrap_data(data)
            if wrapped is None or wrapped[0] != self.link_id:
                self.foreign += 1
                continue
            payload = wrapped[1]
            with self._lock:
                self.received += 1
                if payload.startswith(b"R"):              # our own datagram, echoed by the peer
                    self.rtts_s.append(now - float(payload[1:]))
            if self.echo and payload.startswith(b"T"):
                self.sock.sendto(wrap_data(self.link_id, b"R" + payload[1:]), self.mirror_addr)

    def count(self) -> int:
        with self._lock:
            return self.received

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(5)
        self.sock.close()


def raw_socket() -> socket.socket:
    """A stranger's socket on loopback (bound, short timeout)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.3)
    return s


def random_link_id() -> int:
    return secrets.randbits(32)
