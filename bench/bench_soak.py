"""Soak: a three-site mesh under a steady drizzle of hostile and unlucky input, bounded.

Starts the three sites of ``cohaptic demo`` (three-user session, ``--device sim``,
``--emulate-links``, no viewer) on free loopback ports and, for ``--seconds`` (120), runs
a cycle every 10 s against them: 200 peer handshakes with a wrong token, one frame over
the 64 KiB limit (closed 1009), 50 half-open HTTP connections, 5 large bodies without a
token, a gain change with a 401-digit integer, and a hostile peer with the token sending
copies at 1e9 m for 1 s. Once a second it samples every site: memory (site and loop
processes, RSS), loop rate and lateness, box positions, link weights, rejection counts.

It reports per site the memory at start and end and its slope over the second half
(target: flat, |slope| < 1 MB/min), the loop's slowest rate and worst window p99, whether
every box stayed in the workspace, the share of samples with every link engaged, every
rejection count, and how many "refused a peer" log lines the refusals cost (target: at
most one per reason per 10 s).

``.venv/bin/python -m bench.bench_soak [--seconds 120]``; JSON to ``bench/results/soak.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.common import write_report

SESSION = "three-user"
IDS = (1, 2, 3)
TOKEN = "soak-token-0123456789"
CYCLE_S = 10.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(tmp: Path, ports: dict[int, int]) -> dict[int, subprocess.Popen]:
    (tmp / "token").write_text(TOKEN + "\n")
    procs = {}
    for i in IDS:
        args = [sys.executable, "-m", "cohaptic.cli", "site", "--session", SESSION, "--site", str(i),
                "--api-port", str(ports[i]), "--device", "sim", "--token-file", str(tmp / "token"),
                "--emulate-links", "--no-viewer"]
        for j in IDS:
            if j != i:
                args += ["--peer", f"{j}=ws://127.0.0.1:{ports[j]}"]
        log = (tmp / f"site{i}.log").open("wb")
        procs[i] = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, cwd=tmp,
                                    process_group=0, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return procs


async def _wait_ready(client: httpx.AsyncClient, ports: dict[int, int]) -> None:
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:
        try:
            views = [(await client.get(f"http://127.0.0.1:{p}/api/state")).json() for p in ports.values()]
            if all(pp["age_s"] >= 0 and pp["age_s"] < 0.2 for v in views for pp in v["peers"]):
                return
        except (httpx.HTTPError, KeyError, ValueError):
            pass
        await asyncio.sleep(0.5)
    raise RuntimeError("the mesh did not come up within 120 s")


def _rss_mb(pid: int) -> float:
    import psutil

    try:
        p = psutil.Process(pid)
        return sum(q.memory_info().rss for q in [p, *p.children(recursive=True)]) / 2**20
    except psutil.Error:
        return float("nan")


# ---------------------------------------------------------------- the drizzle
async def _wrong_tokens(port: int, n: int) -> None:
    import websockets

    from cohaptic.bridge.handshake import encode_hello

    async def one() -> None:
        try:
            async with websockets.connect(f"ws://127.0.0.1:{port}/ws/peer", open_timeout=5) as ws:
                await ws.send(encode_hello(1, "0" * 16, "wrong-token-000", SESSION))
                await asyncio.wait_for(ws.recv(), 5)
        except Exception:
            pass

    for k in range(0, n, 20):
        await asyncio.gather(*(one() for _ in range(min(20, n - k))))


async def _oversized(port: int) -> None:
    import websockets

    try:
        async with websockets.connect(f"ws://127.0.0.1:{port}/ws/peer", max_size=None) as ws:
            await ws.send(b"\x00" * (128 * 1024))
            await asyncio.wait_for(ws.recv(), 5)
    except Exception:
        pass


def _half_open(port: int, n: int) -> list[socket.socket]:
    socks = []
    for k in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=5,   # a stranger: another
                                     source_address=("127.0.0.2", 0))   # address than the probes
        if k % 2:
            s.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        socks.append(s)
    return socks


def _bodies(port: int) -> None:
    for _ in range(5):
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.sendall(b"PUT /api/session/gains HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 10000000\r\n\r\n")
            s.recv(1024)
    body = json.dumps({"site": 1, "peer": 2, "copy_stiffness_n_per_m": int("9" * 401)})
    httpx.put(f"http://127.0.0.1:{port}/api/session/gains", content=body, timeout=10,
              headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})


async def _hostile(port: int, seconds: float) -> int:
    import websockets

    from cohaptic.bridge.frames import encode_packet_frame
    from cohaptic.bridge.handshake import encode_hello
    from cohaptic.engine.packet import PeerPacket

    async with httpx.AsyncClient() as c:
        fp = (await c.get(f"http://127.0.0.1:{port}/api/session")).json()["fingerprint"]
    sent, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < seconds:
        try:
            async with websockets.connect(f"ws://127.0.0.1:{port}/ws/peer") as ws:
                await ws.send(encode_hello(1, fp, TOKEN, SESSION, 777))
                await ws.recv()
                while time.monotonic() - t0 < seconds:
                    sent += 1
                    far = (1e9, 0.0, 0.0)
                    pkt = PeerPacket(1, 10**6 + sent, 0.0, far, (0.0, 0.0, 0.0), far, (0.0, 0.0, 0.0))
                    await ws.send(encode_packet_frame(sent, time.monotonic(), -1.0, 0.0, pkt.to_bytes(), 777))
                    await asyncio.sleep(0.008)
        except Exception:
            await asyncio.sleep(0.05)
    return sent


async def _drizzle(ports: dict[int, int], stop: asyncio.Event, sent: dict[str, int]) -> None:
    k = 0
    while not stop.is_set():
        target = ports[IDS[1 + k % 2]]          # sites 2 and 3 in turn (site 1 dials them)
        socks = await asyncio.to_thread(_half_open, target, 50)
        await _wrong_tokens(target, 200)
        await _oversized(target)
        await asyncio.to_thread(_bodies, target)
        sent["hostile_frames"] += await _hostile(target, 1.0)
        for s in socks:
            s.close()
        sent["cycles"] += 1
        k += 1
        try:
            await asyncio.wait_for(stop.wait(), CYCLE_S)
        except asyncio.TimeoutError:
            pass


# ---------------------------------------------------------------- sampling
async def _sample(client: httpx.AsyncClient, ports: dict[int, int], procs, limits) -> dict[int, dict]:
    out = {}
    lo, hi = limits.workspace_min_m, limits.workspace_max_m
    for i, port in ports.items():
        try:
            st = (await client.get(f"http://127.0.0.1:{port}/api/state")).json()
            mt = (await client.get(f"http://127.0.0.1:{port}/api/metrics")).json()
        except (httpx.HTTPError, ValueError):
            out[i] = {"ok": False}
            continue
        box = st["box_pos"]
        out[i] = {"ok": True, "rss_mb": _rss_mb(procs[i].pid), "rate_hz": mt["loop"]["rate_hz"],
                  "p99_ms": mt["loop"]["lateness_p99_ms"],
                  "inside": all(a <= c <= b for c, a, b in zip(box, lo, hi)),
                  "box_abs_m": max(abs(c) for c in box),
                  "engaged": all(p["weight"] == 1.0 for p in st["peers"]),
                  "rejected": mt["rejected"]}
    return out


async def _run(seconds: float) -> dict[str, Any]:
    from cohaptic.engine import load_session
    from cohaptic.engine.limits import limits_for

    limits = limits_for(load_session(SESSION))
    tmp = Path(tempfile.mkdtemp(prefix="cohaptic-soak-"))
    ports = {i: _free_port() for i in IDS}
    procs = _start(tmp, ports)
    samples: list[tuple[float, dict[int, dict]]] = []
    sent = {"hostile_frames": 0, "cycles": 0}
    try:
        async with httpx.AsyncClient(timeout=10.0) as client:
            await _wait_ready(client, ports)
            stop = asyncio.Event()
            task = asyncio.create_task(_drizzle(ports, stop, sent))
            t0 = time.monotonic()
            while (now := time.monotonic()) - t0 < seconds:
                samples.append((now - t0, await _sample(client, ports, procs, limits)))
                await asyncio.sleep(max(0.0, 1.0 - (time.monotonic() - now)))
            stop.set()
            await task
            await asyncio.sleep(CYCLE_S / 2)          # the last attack's aftermath
            samples.append((time.monotonic() - t0, await _sample(client, ports, procs, limits)))
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
    logs = {i: (tmp / f"site{i}.log").read_text(errors="replace") for i in IDS}
    shutil.rmtree(tmp, ignore_errors=True)
    return _summarise(seconds, samples, sent, logs)


def _summarise(seconds: float, samples, sent, logs) -> dict[str, Any]:
    sites = {}
    for i in IDS:
        rows = [(t, s[i]) for t, s in samples if s[i].get("ok")]
        t = np.array([r[0] for r in rows])
        rss = np.array([r[1]["rss_mb"] for r in rows])
        half = t >= t[-1] / 2 if len(t) else t
        slope = float(np.polyfit(t[half], rss[half], 1)[0] * 60.0) if half.sum() >= 3 else float("nan")
        last = rows[-1][1]["rejected"] if rows else {}
        refusals = sum(v for k, v in last.items() if k.startswith("peer:refused_"))
        sites[str(i)] = {
            "samples": len(rows), "missed_samples": len(samples) - len(rows),
            "rss_mb_start": float(rss[0]), "rss_mb_end": float(rss[-1]),
            "rss_slope_mb_per_min_second_half": slope,
            "loop_rate_hz_min": float(min(r[1]["rate_hz"] for r in rows)),
            "lateness_p99_ms_median": float(np.median([r[1]["p99_ms"] for r in rows])),
            "lateness_p99_ms_max": float(max(r[1]["p99_ms"] for r in rows)),
            "boxes_always_inside": all(r[1]["inside"] for r in rows),
            "box_abs_max_m": float(max(r[1]["box_abs_m"] for r in rows)),
            "engaged_share": float(np.mean([r[1]["engaged"] for r in rows])),
            "engaged_at_end": bool(rows[-1][1]["engaged"]),
            "rejected": last,
            "refusals_counted": refusals,
            "refusal_log_lines": logs[i].count("refused a peer"),
        }
    return {"seconds": seconds, "sent": sent, "sites": sites}


def _print(r: dict[str, Any]) -> None:
    print(f"soak {r['seconds']:.0f} s, {r['sent']['cycles']} cycles, "
          f"{r['sent']['hostile_frames']} hostile frames")
    for i, s in r["sites"].items():
        print(f"  site {i}: RSS {s['rss_mb_start']:.0f} -> {s['rss_mb_end']:.0f} MB "
              f"(slope {s['rss_slope_mb_per_min_second_half']:+.2f} MB/min), loop >= "
              f"{s['loop_rate_hz_min']:.0f} Hz, p99 median {s['lateness_p99_ms_median']:.2f} ms "
              f"max {s['lateness_p99_ms_max']:.1f} ms, boxes inside {s['boxes_always_inside']} "
              f"(max |x| {s['box_abs_max_m'] * 1e3:.1f} mm), engaged {s['engaged_share']:.0%} "
              f"(at end {s['engaged_at_end']}), refusals {s['refusals_counted']} -> "
              f"{s['refusal_log_lines']} log lines")
        print(f"          rejected: {s['rejected']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0)
    args = ap.parse_args(argv if argv is not None else sys.argv[1:] if __name__ == "__main__" else [])
    r = asyncio.run(_run(args.seconds))
    _print(r)
    write_report("soak", r)
    ok = all(s["boxes_always_inside"] and s["engaged_at_end"] for s in r["sites"].values())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
