"""A stranger's datagram flood at a site's UDP port: do the loop and the real peer notice?

Two sites of ``two-user-no-prediction`` on loopback, ``--transport udp --emulate-links``;
site 1's port is quiet for ``--seconds``, then flooded for as long by ``--senders``
processes sending 276-byte datagrams (a frame's size) as fast as they can. Printed for
each window: the rate sent, site 1's late ticks (> 1 ms) as a fraction of its ticks, the
peer's datagrams taken against 125 Hz, the peer socket's kernel drops, the strangers'
reads and what was dropped unread (docs/bridge.md, transports)::

    .venv/bin/python -m bench.bench_flood [--seconds 5] [--senders 1] [--realtime]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

from .common import write_report

SESSION = "two-user-no-prediction"
_FLOOD = """
import socket, time, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
a, d, end, n = ("127.0.0.1", {port}), b"x" * 276, time.monotonic() + {seconds}, 0
while time.monotonic() < end:
    for _ in range(500):
        try:
            s.sendto(d, a)
        except OSError:
            pass
    n += 500
print(n)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _get(port: int, path: str) -> Any:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=30) as r:
        return json.loads(r.read())


def _site(site: int, port: int, token: Path, peers: dict[int, int], realtime: bool,
          log: Path) -> subprocess.Popen[bytes]:
    argv = [sys.executable, "-m", "cohaptic.cli", "site", "--session", SESSION, "--site", str(site),
            "--api-port", str(port), "--device", "sim", "--token-file", str(token), "--no-viewer",
            "--emulate-links", "--transport", "udp", "--udp-port", "0"]
    argv += [a for j, p in peers.items() for a in ("--peer", f"{j}=ws://127.0.0.1:{p}")]
    argv += ["--realtime"] if realtime else []
    with log.open("wb") as fh:
        return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)


def _wait(pred: Any, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            if pred():
                return
        except OSError:
            pass
        time.sleep(0.2)
    raise SystemExit(f"bench_flood: {what}")


def _snap(port: int) -> dict[str, Any]:
    m, p = _get(port, "/api/metrics"), _get(port, "/api/peers")[0]
    return {"t": time.monotonic(), "late": m["loop"]["total"]["late_ticks"],
            "ticks": m["loop"]["total"]["ticks"], "rx": p["udp"]["frames_rx"],
            "peer_drops": p["udp"]["kernel_drops"], "reads": m["bridge"]["udp"]["stranger_reads"],
            "unread": m["rejected"].get("peer:udp_unread", 0), "port": m["bridge"]["udp"]["port"]}


def _window(a: dict[str, Any], b: dict[str, Any], sent: int, seconds: float) -> dict[str, Any]:
    dt = b["t"] - a["t"]
    return {"sent_per_s": sent / seconds if sent else 0.0,
            "late_fraction": (b["late"] - a["late"]) / max(1, b["ticks"] - a["ticks"]),
            "peer_taken_of_125hz": (b["rx"] - a["rx"]) / (125.0 * dt),
            "peer_kernel_drops": b["peer_drops"] - a["peer_drops"],
            "stranger_reads_per_s": (b["reads"] - a["reads"]) / dt,
            "unread": b["unread"] - a["unread"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--senders", type=int, default=1)
    ap.add_argument("--realtime", action="store_true", help="the sites' loops at SCHED_FIFO")
    args = ap.parse_args(argv)
    if not (0 < args.seconds <= 60 and 1 <= args.senders <= 4):
        raise SystemExit("bench_flood: --seconds in (0, 60], --senders in 1..4")
    tmp = Path(tempfile.mkdtemp(prefix="bench-flood-"))
    token = tmp / "token"
    token.write_text("bench-flood-token\n")
    p1, p2 = _free_port(), _free_port()
    procs = [_site(2, p2, token, {}, args.realtime, tmp / "site2.log"),
             _site(1, p1, token, {2: p2}, args.realtime, tmp / "site1.log")]
    try:
        _wait(lambda: _get(p1, "/api/peers")[0]["connected"], 120, f"no link (logs in {tmp})")
        time.sleep(3.0)
        quiet0 = _snap(p1)
        time.sleep(args.seconds)
        quiet1 = _snap(p1)
        code = _FLOOD.format(port=quiet1["port"], seconds=args.seconds)
        flooders = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
                    for _ in range(args.senders)]
        sent = sum(int(f.communicate(timeout=args.seconds + 60)[0]) for f in flooders)
        flood1 = _snap(p1)
        rows = {"quiet": _window(quiet0, quiet1, 0, args.seconds),
                "flood": _window(quiet1, flood1, sent, args.seconds)}
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, 15)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, 9)
                p.wait()
    print(f"load average {os.getloadavg()[0]:.1f}, loops {'SCHED_FIFO' if args.realtime else 'normal'}")
    print("| window | sent/s | loop ticks late | peer datagrams taken (of 125 Hz) | peer socket "
          "drops | strangers read/s | dropped unread |")
    print("|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['sent_per_s']:.0f} | {100 * r['late_fraction']:.2f} % | "
              f"{100 * r['peer_taken_of_125hz']:.0f} % | {r['peer_kernel_drops']} | "
              f"{r['stranger_reads_per_s']:.0f} | {r['unread']} |")
    write_report("flood", {"args": vars(args), **rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
