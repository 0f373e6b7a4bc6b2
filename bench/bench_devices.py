"""Device-to-force round trip at 1 kHz: over a pseudo-terminal and over the websocket.

The round trip is what a device measures by itself: from sending position ``seq`` to
receiving a force that echoes ``seq``. It includes the device's own 1 ms tick (the
emulated device, like real firmware, reads its input once per tick), the transport, and
the host's 1 kHz loop picking up the newest sample.

* ``pty``: emulated serial device <-> :class:`SerialDevice` <-> a 1 kHz loop thread that
  reads ``latest()`` and calls ``command_force()`` (what the site's haptic loop does),
  for both protocols.
* ``pty_site``: the same emulated device on a real ``cohaptic site --device serial:PTY``.
* ``ws``: ``cohaptic-client`` logic (:class:`HandClient`, 1 kHz) <-> a real
  ``cohaptic site --device ws``; and ``ws_standin``: the same client against a minimal
  in-process site that answers at a 1 kHz tick (the client's and websocket's share).
* ``adapter_*``: each maker's device through its adapter (the real HaplyHAPI,
  websocket JSON, pyOpenHaptics, forcedimension-core) against its device in software
  (2DIY board on a pty, stand-in Inverse Service, stand-in libHD/libdrd), with the same
  1 kHz loop thread. ``host``: from the adapter taking a reading to writing the force
  computed from it; for the 2DIY also ``device``: from the board sending its angles to
  receiving the torques computed from them (target p99 <= 2 ms with ``--realtime``).

    .venv/bin/python -m bench.bench_devices [--seconds S] [--realtime] [--only NAME,...]

``--realtime`` runs the benchmark process (its loop, adapter and emulator threads)
under SCHED_FIFO, as ``cohaptic site --realtime`` runs the site's loop.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Iterator

import httpx

from bench.common import percentiles, write_report
from cohaptic.client_sim.serial_emulator import SerialEmulator
from cohaptic.devices.device_config import DeviceConfig
from cohaptic.devices.serial_device import SerialDevice
from cohaptic.devices.ws_protocol import encode_force, encode_welcome, parse_device_message
from cohaptic.engine.users import SimulatedHand, hold

RATE_HZ = 1000.0
TOKEN = "bench-token-0123456789"
WARM_UP_S = 1.0
STIFFNESS_N_PER_M = 300.0    # the "VE": a spring toward the origin


def _tick_loop(dev, stop: threading.Event, force_of) -> None:
    """A 1 kHz loop on absolute deadlines, like the site's haptic loop: each tick the
    force ``force_of(sample)`` from the newest reading, tagged with its number."""
    period = 1.0 / RATE_HZ
    next_s = time.monotonic()
    while not stop.is_set():
        next_s += period
        delay = next_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        s = dev.latest()
        if s is not None:
            dev.command_force(force_of(s), s.seq)


def _site_loop(dev: SerialDevice, stop: threading.Event) -> None:
    """The loop against a spring toward the origin (the "VE")."""
    _tick_loop(dev, stop, lambda s: (-STIFFNESS_N_PER_M * s.position_m[0],
                                     -STIFFNESS_N_PER_M * s.position_m[1], 0.0))


def _ms(samples_s: list[float]) -> dict[str, float]:
    return {k: (v * 1e3 if k != "n" else v) for k, v in percentiles(samples_s).items()}


def _measure(emu: SerialEmulator, seconds: float) -> list[float]:
    time.sleep(WARM_UP_S)
    emu.stats.round_trips_s.clear()
    time.sleep(seconds)
    return list(emu.stats.round_trips_s)


def _emulator(cfg: DeviceConfig, **kw) -> SerialEmulator:
    return SerialEmulator(config=cfg, hand=SimulatedHand(position_m=(0.0, -0.05, 0.0)),
                          behaviour=hold((0.0, -0.05, 0.0)), record_round_trips=True, **kw).start()


def bench_pty(protocol: str, seconds: float) -> dict[str, object]:
    cfg = DeviceConfig(protocol=protocol, rate_hz=RATE_HZ, max_force_n=5.0)
    emu = _emulator(cfg)
    dev = SerialDevice(emu.path, cfg).start()
    stop = threading.Event()
    loop = threading.Thread(target=_site_loop, args=(dev, stop), daemon=True)
    try:
        dev.wait_connected(5.0)
        loop.start()
        frames0, t0 = dev.status()["frames"], time.monotonic()
        rtts = _measure(emu, seconds)
        rx_hz = (dev.status()["frames"] - frames0) / (time.monotonic() - t0)
    finally:
        stop.set()
        loop.join(2)
        dev.stop()
        emu.stop()
    return {"round_trip_ms": _ms(rtts), "rx_hz": rx_hz, "rejected": dev.status()["rejected"]}


# --------------------------------------------------------------------------- real site
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def real_site(device: str) -> Iterator[int]:
    """A ``cohaptic site`` process (two-user-prediction, site 1) on a free loopback port."""
    port = _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        token = Path(tmp) / "token"
        token.write_text(TOKEN + "\n")
        log = open(Path(tmp) / "site.log", "wb")
        proc = subprocess.Popen([sys.executable, "-m", "cohaptic.cli", "site", "--session",
                                 "two-user-prediction", "--site", "1", "--api-port", str(port),
                                 "--device", device, "--token-file", str(token), "--no-viewer"],
                                stdout=log, stderr=subprocess.STDOUT, process_group=0)
        try:
            deadline = time.monotonic() + 60.0
            while True:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("site did not start:\n" + (Path(tmp) / "site.log").read_text())
                with contextlib.suppress(httpx.HTTPError):
                    if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1.0).status_code == 200:
                        break
                time.sleep(0.1)
            yield port
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
            log.close()


def bench_pty_site(seconds: float) -> dict[str, object]:
    link = os.path.join(tempfile.mkdtemp(), "ttyBENCH")
    emu = _emulator(DeviceConfig(rate_hz=RATE_HZ), link=link)
    try:
        with real_site(f"serial:{link}"):
            deadline = time.monotonic() + 30.0
            while emu.stats.forces < 100 and time.monotonic() < deadline:
                time.sleep(0.05)
            rtts = _measure(emu, seconds)
    finally:
        emu.stop()
    return {"site": "cohaptic site --device serial:PTY", "round_trip_ms": _ms(rtts)}


# --------------------------------------------------------------------------- websocket
async def _standin_site(port_box: list[int], stop: asyncio.Event) -> None:
    """Answers at a 1 kHz tick with a force from the newest sample (the site's shape)."""
    from websockets.asyncio.server import serve

    async def handler(ws) -> None:
        parse_device_message(await ws.recv())
        await ws.send(encode_welcome(site=1, control_period_s=1e-3, max_force_n=5.0))
        newest = [None]

        async def rx() -> None:
            async for raw in ws:
                newest[0] = parse_device_message(raw)

        task = asyncio.create_task(rx())
        period, next_s, last_seq = 1.0 / RATE_HZ, time.monotonic(), -1
        try:
            while not task.done():
                next_s += period
                await asyncio.sleep(max(0.0, next_s - time.monotonic()))
                s = newest[0]
                if s is not None and s.seq != last_seq:
                    last_seq = s.seq
                    x = s.position_m
                    await ws.send(encode_force(seq=s.seq, t_s=s.t_s, force_n=(
                        -STIFFNESS_N_PER_M * x[0], -STIFFNESS_N_PER_M * x[1], 0.0)))
        except Exception:  # noqa: BLE001 - the client went away
            pass
        finally:
            task.cancel()

    async with serve(handler, "127.0.0.1", 0, compression=None) as server:
        port_box.append(server.sockets[0].getsockname()[1])
        await stop.wait()


async def _run_client(url: str, seconds: float) -> dict[str, object]:
    from cohaptic.client_sim.hand_client import ClientOptions, HandClient

    client = HandClient(ClientOptions(site_url=url, token=TOKEN, behaviour="hold", rate_hz=RATE_HZ,
                                      record_round_trips=True, duration_s=seconds + WARM_UP_S))
    stats = await client.run()
    skip = int(WARM_UP_S * RATE_HZ * len(stats.round_trips_s) / max(1, stats.samples_sent))
    return {"round_trip_ms": _ms(stats.round_trips_s[skip:]),
            "samples_per_s": stats.samples_sent / (seconds + WARM_UP_S),
            "held_back_per_s": stats.samples_skipped / (seconds + WARM_UP_S),
            "forces_per_s": stats.forces_received / (seconds + WARM_UP_S)}


async def _bench_ws_standin(seconds: float) -> dict[str, object]:
    stop, port_box = asyncio.Event(), []
    site = asyncio.create_task(_standin_site(port_box, stop))
    while not port_box:
        await asyncio.sleep(0.01)
    result = await _run_client(f"ws://127.0.0.1:{port_box[0]}/ws/device", seconds)
    stop.set()
    await site
    return {"site": "in-process stand-in answering at 1 kHz", **result}


def bench_ws(seconds: float) -> dict[str, object]:
    with real_site("ws") as port:
        result = asyncio.run(_run_client(f"ws://127.0.0.1:{port}/ws/device", seconds))
    return {"site": "cohaptic site --device ws", **result}


# --------------------------------------------------------------------------- adapters
PROBE_MOD = 500


def _probe_loop(dev, stop: threading.Event) -> None:
    """The loop with its force encoding which reading it was computed from (the
    adapter's seq = the board's reply count): fx = (seq mod 500) mN."""
    _tick_loop(dev, stop, lambda s: ((s.seq % PROBE_MOD) * 1e-3, 0.0, 0.0))


def _adapter_run(dev, seconds: float, loop_fn=None, on_start=None, on_end=None) -> dict[str, object]:
    stop = threading.Event()
    loop = threading.Thread(target=loop_fn or _site_loop, args=(dev, stop), daemon=True)
    dev.start()
    try:
        if not dev.wait_connected(10.0):
            raise RuntimeError(f"{dev.kind} did not connect: {dev.status()['last_error']}")
        loop.start()
        time.sleep(WARM_UP_S)
        dev.force_latencies_s.clear()
        if on_start:
            on_start()
        frames0, t0 = dev.status()["frames"], time.monotonic()
        time.sleep(seconds)
        lat = list(dev.force_latencies_s)
        if on_end:
            on_end()
        rx_hz = (dev.status()["frames"] - frames0) / (time.monotonic() - t0)
    finally:
        stop.set()
        loop.join(2)
        dev.stop()
    return {"host_ms": _ms(lat), "rx_hz": rx_hz, "rejected": dev.status()["rejected"]}


def _board_process(conn, realtime: bool) -> None:
    """The emulated 2DIY in a process of its own, as a board is its own hardware."""
    from cohaptic.client_sim.haply_emulator import HaplyBoardEmulator
    from cohaptic.devices.haply_2diy import HAPLY_HOME_M

    if realtime:
        _realtime()
    cfg = DeviceConfig(rate_hz=RATE_HZ, max_force_n=5.0, offset_m=(0.0, -HAPLY_HOME_M[1], 0.0))
    still = SimulatedHand(mass_kg=1e9, position_m=(0.0, 0.0, 0.0))   # the probe needs a still hand
    emu = HaplyBoardEmulator(config=cfg, hand=still, behaviour=hold((0.0, 0.0, 0.0)),
                             probe_mod=PROBE_MOD).start()
    conn.send(emu.path)
    conn.recv()
    emu.stats.reply_to_torque_s.clear()
    conn.recv()
    conn.send(list(emu.stats.reply_to_torque_s))
    conn.recv()                      # the host has stopped: now unplug
    emu.stop()


def bench_adapter_haply(seconds: float, realtime: bool = False) -> dict[str, object]:
    import multiprocessing as mp

    from cohaptic.devices.haply_2diy import HAPLY_HOME_M, Haply2DIY

    cfg = DeviceConfig(rate_hz=RATE_HZ, max_force_n=5.0, offset_m=(0.0, -HAPLY_HOME_M[1], 0.0))
    ours, theirs = mp.get_context("spawn").Pipe()
    board = mp.get_context("spawn").Process(target=_board_process, args=(theirs, realtime), daemon=True)
    board.start()
    try:
        path = ours.recv()
        r = _adapter_run(Haply2DIY(path, cfg, record_latency=True), seconds, _probe_loop,
                         on_start=lambda: ours.send("start"), on_end=lambda: ours.send("end"))
        r["device_ms"] = _ms(ours.recv())
        ours.send("bye")
    finally:
        board.join(5)
        if board.is_alive():
            board.kill()
    return {"device": "HaplyHAPI <-> emulated 2DIY board on a pty (own process)", **r}


def bench_adapter_inverse3(seconds: float) -> dict[str, object]:
    from cohaptic.client_sim.inverse_service_standin import InverseServiceStandIn
    from cohaptic.devices.inverse3 import Inverse3

    cfg = DeviceConfig(dof=3, rate_hz=RATE_HZ, max_force_n=5.0)
    svc = InverseServiceStandIn(config=cfg, hand=SimulatedHand(position_m=(0.0, 0.0, 0.0))).start()
    try:
        r = _adapter_run(Inverse3(svc.url, cfg, record_latency=True), seconds)
    finally:
        svc.stop()
    return {"device": "websocket JSON <-> stand-in Inverse Service", **r}


def _standins() -> Path:
    """Build the stand-in vendor libraries once and point the wrappers at them."""
    import ctypes

    from cohaptic.client_sim.vendor_standins import StandinHand, build_libdrd, build_libhd
    d = Path(tempfile.mkdtemp(prefix="cohaptic-standins-"))
    hd = build_libhd(d / "openhaptics")
    os.environ["FDSDK"] = str(build_libdrd(d / "fdsdk"))
    os.environ.update(StandinHand.in_folder(d).env())
    ctypes.CDLL(str(hd / "libHD.so"), mode=ctypes.RTLD_GLOBAL)   # found by its soname
    return d


def bench_adapter_touch(seconds: float) -> dict[str, object]:
    from cohaptic.devices.openhaptics import GeomagicTouch

    cfg = DeviceConfig(dof=3, scale=(0.001, 0.001, 0.001), max_force_n=3.0)
    return {"device": "pyOpenHaptics <-> stand-in libHD (1 kHz servo thread)",
            **_adapter_run(GeomagicTouch("Default Device", cfg, record_latency=True), seconds)}


def bench_adapter_forcedimension(seconds: float) -> dict[str, object]:
    from cohaptic.devices.forcedimension import ForceDimension

    cfg = DeviceConfig(dof=3, rate_hz=RATE_HZ, max_force_n=5.0)
    return {"device": "forcedimension-core <-> stand-in libdrd (polled at 1 kHz)",
            **_adapter_run(ForceDimension("", cfg, record_latency=True), seconds)}


def _realtime() -> str:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except (PermissionError, OSError, AttributeError) as exc:
        return f"refused ({exc})"
    return "SCHED_FIFO 50"


def _load() -> dict[str, float]:
    one, five, _ = os.getloadavg()
    return {"loadavg_1min": one, "loadavg_5min": five, "cpus": os.cpu_count() or 0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--realtime", action="store_true", help="run under SCHED_FIFO (needs CAP_SYS_NICE)")
    ap.add_argument("--only", default="", help="comma-separated run names (default: all)")
    args = ap.parse_args(argv)
    results: dict[str, object] = {"rate_hz": RATE_HZ, "seconds": args.seconds, "load_before": _load()}
    if args.realtime:
        results["realtime"] = _realtime()
        print(f"realtime: {results['realtime']}", flush=True)
    runs = [(f"pty_{p}", lambda p=p: bench_pty(p, args.seconds)) for p in ("binary", "text")]
    runs += [("pty_site", lambda: bench_pty_site(args.seconds)),
             ("ws_standin", lambda: asyncio.run(_bench_ws_standin(args.seconds))),
             ("ws", lambda: bench_ws(args.seconds)),
             ("adapter_haply_2diy", lambda: bench_adapter_haply(args.seconds, args.realtime)),
             ("adapter_inverse3", lambda: bench_adapter_inverse3(args.seconds)),
             ("adapter_touch", lambda: bench_adapter_touch(args.seconds)),
             ("adapter_forcedimension", lambda: bench_adapter_forcedimension(args.seconds))]
    only = {n for n in args.only.split(",") if n}
    if any(n.startswith(("adapter_touch", "adapter_forcedimension")) for n, _ in runs
           if not only or n in only):
        _standins()
    for name, run in runs:
        if only and name not in only:
            continue
        r = run()
        results[name] = r
        for key, what in (("round_trip_ms", "device-to-force round trip"), ("device_ms", "device-to-force (device)"),
                          ("host_ms", "device-to-force (host)")):
            if key in r:
                rt = r[key]
                extra = f", {r.get('site') or r.get('device')}" if key != "host_ms" or "device_ms" not in r else ""
                print(f"{name:22s}: {what:27s} p50 {rt['p50']:7.3f} ms  p99 {rt['p99']:8.3f} ms"
                      f"  (n={rt['n']}{extra})", flush=True)
    results["load_after"] = _load()
    print(f"load average: {results['load_before']['loadavg_1min']:.1f} before, "
          f"{results['load_after']['loadavg_1min']:.1f} after, on {os.cpu_count()} CPUs")
    write_report("devices", results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
