"""Benchmark of one site's haptic loop in a real ``cohaptic site`` process.

Per configuration (without / with ``--realtime``, and with ``--realtime
--realtime-bridge``, the main process too): a site with ``--device ws``, a
websocket device client streaming samples at 1 kHz, and a client doing
``--api-rps`` GETs of ``/api/state`` and ``/api/metrics`` per second, in a process of its
own (sharing the device client's event loop, the HTTP client's own parsing, about a
millisecond per request, showed up as device-to-force latency the site did not add).
Reported:

* loop lateness p50/p99/p99.9/max and the share of ticks > 1 ms late, since the end of
  the first second (the loop's own histogram, 10 µs bins), and the loop's tick rate;
* CPU of the site (main process and loop process, psutil), as a share of one core;
* device-to-force latency: from sending a sample to receiving the first force that
  echoes its ``seq`` (one clock, the client's);
* the bare reference loop (:mod:`bench.bare_loop`) run beside each configuration, with
  the site's since-start p99 as a ratio to the bare loop's.

Targets: p99 <= 0.5 ms and <= 1 % late without --realtime, p99 <= 0.1 ms
with it, <= 30 % of a core per site, device-to-force p99 <= 2 ms.

    .venv/bin/python -m bench.bench_loop [--seconds 10] [--api-rps 100] [--session NAME]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import psutil
import websockets

from bench.bare_loop import BareLoop
from bench.common import percentiles, write_report
from cohaptic.devices.ws_protocol import encode_hello, encode_sample

REPO = Path(__file__).resolve().parents[1]
TOKEN = "bench-token-0123456789"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_site(tmp: Path, session: str, realtime: bool | str, spin_us: float | None,
                device: str = "ws") -> tuple[subprocess.Popen, int]:
    port = _free_port()
    tok = tmp / "token"
    tok.write_text(TOKEN + "\n")
    args = [sys.executable, "-m", "cohaptic.cli", "site", "--session", session, "--site", "1",
            "--api-port", str(port), "--device", device, "--token-file", str(tok), "--no-viewer"]
    if realtime:
        args.append("--realtime")
    if realtime == "bridge":         # the main process (device websocket, API) too
        args.append("--realtime-bridge")
    env = dict(os.environ)
    if spin_us is not None:
        env["COHAPTIC_LOOP_SPIN_US"] = str(spin_us)
    log = (tmp / f"site-{port}.log").open("wb")
    proc = subprocess.Popen(args, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1).status_code == 200:
                return proc, port
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit(f"site did not start:\n{(tmp / f'site-{port}.log').read_text()}")


async def _device(port: int, seconds: float) -> list[float]:
    """Stream samples at ~1 kHz; latency of the first force echoing each sample's seq."""
    sent: dict[int, float] = {}
    lat: list[float] = []
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/device") as ws:
        await ws.send(encode_hello(token=TOKEN, name="bench", dof=2,
                                   workspace_m=((-0.2, -0.2, 0.0), (0.2, 0.2, 0.0)),
                                   max_force_n=5.0, rate_hz=1000.0))
        json.loads(await ws.recv())

        async def receive() -> None:
            last = -1
            async for raw in ws:
                msg = json.loads(raw)
                if msg.get("type") == "force" and msg["seq"] > last:
                    last = msg["seq"]
                    t = sent.pop(msg["seq"], None)
                    if t is not None:
                        lat.append(time.perf_counter() - t)

        rx = asyncio.create_task(receive())
        t0 = time.perf_counter()
        seq = 0
        while time.perf_counter() - t0 < seconds:
            seq += 1
            x = -0.05 + 0.01 * ((seq % 2000) / 2000.0)
            sent[seq] = time.perf_counter()
            await ws.send(encode_sample(seq=seq, t_s=seq * 1e-3, position_m=(x, 0.0, 0.0)))
            await asyncio.sleep(max(0.0, t0 + seq * 1e-3 - time.perf_counter()))
        rx.cancel()
    return lat


async def _api_load(port: int, rps: float, seconds: float) -> dict[str, Any]:
    times: list[float] = []
    errors = 0
    if rps <= 0:
        return {"requests": 0}
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=5) as client:
        t0 = time.perf_counter()
        k = 0
        while time.perf_counter() - t0 < seconds:
            k += 1
            s = time.perf_counter()
            try:
                (await client.get("/api/state" if k % 2 else "/api/metrics")).raise_for_status()
                times.append(time.perf_counter() - s)
            except httpx.HTTPError:
                errors += 1
            await asyncio.sleep(max(0.0, t0 + k / rps - time.perf_counter()))
    return {"requests": len(times), "errors": errors,
            "latency_ms": {k: v * 1e3 if k != "n" else v for k, v in percentiles(times).items()}}


def _api_load_process(port: int, rps: float, seconds: float, ready: Any, out: Any) -> None:
    """:func:`_api_load` in a process of its own (spawned): ready once imported."""
    ready.set()
    out.put(asyncio.run(_api_load(port, rps, seconds)))


@contextlib.contextmanager
def _client_fifo(on: bool) -> Any:
    """With ``--realtime-bridge``, the device client (this process) under SCHED_FIFO 10
    too, as a haptic device's driver would be: otherwise the latency measured is this
    client's own wait for a core on a loaded machine."""
    if not on:
        yield
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except OSError:
        pass
    try:
        yield
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def run_config(session: str, realtime: bool | str, seconds: float, api_rps: float,
               spin_us: float | None, loaded: bool = True) -> dict[str, Any]:
    """One site; ``loaded``: a 1 kHz websocket device and ``api_rps`` API GETs/s, else
    the simulated user and no clients (the loop alone)."""
    with tempfile.TemporaryDirectory() as tmp:
        proc, port = _start_site(Path(tmp), session, realtime, spin_us,
                                 device="ws" if loaded else "sim")
        try:
            m0 = httpx.get(f"http://127.0.0.1:{port}/api/metrics").json()
            procs = [psutil.Process(proc.pid), psutil.Process(m0["loop"]["loop_pid"])]
            for p in procs:
                p.cpu_percent(None)
            time.sleep(1.2)            # past the loop's warm-up window
            tick0, w0 = m0["loop"]["ticks"], time.monotonic()
            tick0 = httpx.get(f"http://127.0.0.1:{port}/api/state").json()["tick"]

            w0 = time.monotonic()
            bare = BareLoop(seconds, realtime=bool(realtime),
                            spin_s=spin_us * 1e-6 if spin_us is not None else None).start()
            if loaded:
                ctx = multiprocessing.get_context("spawn")
                ready, out = ctx.Event(), ctx.Queue()
                loader = ctx.Process(target=_api_load_process,
                                     args=(port, api_rps, seconds, ready, out))
                loader.start()
                ready.wait(60.0)
                with _client_fifo(realtime == "bridge"):
                    lat = asyncio.run(_device(port, seconds))
                api = out.get(timeout=60.0)
                loader.join(10.0)
            else:
                time.sleep(seconds)
                lat, api = [], {"requests": 0}
            cpu = [p.cpu_percent(None) for p in procs]
            m = httpx.get(f"http://127.0.0.1:{port}/api/metrics").json()
            tick1, w1 = m["loop"]["ticks"], time.monotonic()
            bare_result = bare.result()
        finally:
            proc.terminate()
            proc.wait(15)
    total = m["loop"]["total"]
    return {
        "realtime_requested": realtime,
        "realtime_granted": m["loop"]["realtime"],
        "loop_nice": m["loop"].get("nice"),
        "spin_us": spin_us if spin_us is not None else 200.0,
        "tick_rate_hz": (tick1 - tick0) / (w1 - w0),
        "lateness_ms": {"p50": total["p50_ms"], "p99": total["p99_ms"], "p99.9": total["p999_ms"],
                        "max": total["max_ms"]},
        "ticks_measured": total["ticks"],
        "late_share": total["late_ticks"] / max(1, total["ticks"]),
        "resyncs": m["loop"]["resyncs"],
        "cpu_core_share": {"main": cpu[0] / 100.0, "loop": cpu[1] / 100.0,
                           "site": (cpu[0] + cpu[1]) / 100.0},
        "device_to_force_ms": ({k: (v * 1e3 if k != "n" else v) for k, v in percentiles(lat).items()}
                               if lat else None),
        "clients": "ws device 1 kHz + API" if loaded else "none (sim user)",
        "api": api,
        "rejected": m["rejected"],
        "load_average": os.getloadavg(),
        "bare_loop": bare_result,
        "lateness_p99_ratio_to_bare": (total["p99_ms"] / bare_result["lateness_total_ms"]["p99"]
                                       if bare_result["lateness_total_ms"]["p99"] else None),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--api-rps", type=float, default=100.0)
    ap.add_argument("--session", default="three-user")
    ap.add_argument("--spin-us", type=float, default=None, help="loop busy-wait (default 200)")
    args = ap.parse_args(argv)
    results: dict[str, Any] = {"session": args.session, "seconds": args.seconds,
                               "api_rps": args.api_rps, "cpus": os.cpu_count()}
    for name, rt, loaded in (("normal", False, True), ("realtime", True, True),
                             ("realtime_bridge", "bridge", True),
                             ("alone", False, False), ("alone_realtime", True, False)):
        r = run_config(args.session, rt, args.seconds, args.api_rps, args.spin_us, loaded)
        results[name] = r
        lat = r["lateness_ms"]
        d2f = r["device_to_force_ms"] or {"p50": float("nan"), "p99": float("nan")}
        print(f"{name:14s} rate {r['tick_rate_hz']:7.1f} Hz  lateness p50 {lat['p50']:.3f} "
              f"p99 {lat['p99']:.3f} p99.9 {lat['p99.9']:.3f} max {lat['max']:.3f} ms  "
              f"late>1ms {100 * r['late_share']:.2f} %  cpu {100 * r['cpu_core_share']['site']:.0f} % "
              f"(loop {100 * r['cpu_core_share']['loop']:.0f} %)  device->force p50 "
              f"{d2f['p50']:.2f} p99 {d2f['p99']:.2f} ms  (realtime granted: {r['realtime_granted']}, "
              f"load {r['load_average'][0]:.1f})")
        b = r["bare_loop"]["lateness_total_ms"]
        print(f"{'':14s} bare loop beside it: p99 {b['p99']:.3f} max {b['max']:.3f} ms; "
              f"site p99 / bare p99 = {r['lateness_p99_ratio_to_bare'] or float('nan'):.2f}")
    write_report("loop", results)


if __name__ == "__main__":
    main()
