"""Device-to-force round trip at 1 kHz: over a pseudo-terminal and over the websocket.

The round trip is what a device measures by itself: from sending position ``seq`` to
receiving a force that echoes ``seq``. It includes the device's own 1 ms tick (the
emulated device, like real firmware, reads its input once per tick), the transport, and
the host's 1 kHz loop picking up the newest sample.

* ``pty``: emulated serial device <-> :class:`SerialDevice` <-> a 1 kHz loop thread that
  reads ``latest()`` and calls ``command_force()`` (what the site's haptic loop does),
  for both protocols.
* ``ws``: ``cohaptic-client`` logic (:class:`HandClient`, 1 kHz) <-> a site's
  ``/ws/device``. The real site server is used when ``server.commands.site`` exists
  (``--device ws``); otherwise a stand-in that answers at a 1 kHz tick from the newest
  sample, and the report says which.

    .venv/bin/python -m bench.bench_devices [--seconds S]
"""

from __future__ import annotations

import argparse
import asyncio
import threading
import time

from bench.common import percentiles, write_report
from client_sim.serial_emulator import SerialEmulator
from server.devices.device_config import DeviceConfig
from server.devices.serial_device import SerialDevice
from server.devices.ws_protocol import encode_force, encode_welcome, parse_device_message
from server.engine.users import SimulatedHand, hold

RATE_HZ = 1000.0
STIFFNESS_N_PER_M = 300.0    # the "VE": a spring toward the origin


def _site_loop(dev: SerialDevice, stop: threading.Event) -> None:
    """A 1 kHz loop on absolute deadlines, like the site's haptic loop."""
    period = 1.0 / RATE_HZ
    next_s = time.monotonic()
    while not stop.is_set():
        next_s += period
        delay = next_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        s = dev.latest()
        if s is not None:
            x = s.position_m
            dev.command_force((-STIFFNESS_N_PER_M * x[0], -STIFFNESS_N_PER_M * x[1], 0.0), s.seq)


def bench_pty(protocol: str, seconds: float) -> dict[str, object]:
    cfg = DeviceConfig(protocol=protocol, rate_hz=RATE_HZ, max_force_n=5.0)
    emu = SerialEmulator(config=cfg, hand=SimulatedHand(position_m=(0.01, 0.0, 0.0)),
                         behaviour=hold((0.01, 0.0, 0.0)), record_round_trips=True).start()
    dev = SerialDevice(emu.path, cfg).start()
    stop = threading.Event()
    loop = threading.Thread(target=_site_loop, args=(dev, stop), daemon=True)
    try:
        dev.wait_connected(5.0)
        loop.start()
        time.sleep(0.5)                       # warm-up
        emu.stats.round_trips_s.clear()
        frames0, t0 = dev.status()["frames"], time.monotonic()
        time.sleep(seconds)
        rx_hz = (dev.status()["frames"] - frames0) / (time.monotonic() - t0)
        rtts = list(emu.stats.round_trips_s)
    finally:
        stop.set()
        loop.join(2)
        dev.stop()
        emu.stop()
    return {"round_trip_ms": {k: (v * 1e3 if k != "n" else v) for k, v in percentiles(rtts).items()},
            "rx_hz": rx_hz, "rejected": dev.status()["rejected"]}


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


async def _bench_ws_standin(seconds: float) -> dict[str, object]:
    from client_sim.hand_client import ClientOptions, HandClient

    stop, port_box = asyncio.Event(), []
    site = asyncio.create_task(_standin_site(port_box, stop))
    while not port_box:
        await asyncio.sleep(0.01)
    client = HandClient(ClientOptions(site_url=f"ws://127.0.0.1:{port_box[0]}/ws/device", token="x",
                                      behaviour="hold", rate_hz=RATE_HZ, record_round_trips=True,
                                      duration_s=seconds + 0.5))
    stats = await client.run()
    stop.set()
    await site
    rtts = stats.round_trips_s[int(0.5 * RATE_HZ):]
    return {"site": "stand-in (no server.commands.site yet)",
            "round_trip_ms": {k: (v * 1e3 if k != "n" else v) for k, v in percentiles(rtts).items()},
            "samples_per_s": stats.samples_sent / (seconds + 0.5)}


def bench_ws(seconds: float) -> dict[str, object]:
    return asyncio.run(_bench_ws_standin(seconds))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args(argv)
    results: dict[str, object] = {"rate_hz": RATE_HZ, "seconds": args.seconds}
    for protocol in ("binary", "text"):
        r = bench_pty(protocol, args.seconds)
        results[f"pty_{protocol}"] = r
        rt = r["round_trip_ms"]
        print(f"pty {protocol:6s}: round trip p50 {rt['p50']:.3f} ms  p99 {rt['p99']:.3f} ms  "
              f"(n={rt['n']}, rx {r['rx_hz']:.0f} Hz)")
    r = bench_ws(args.seconds)
    results["ws"] = r
    rt = r["round_trip_ms"]
    print(f"ws        : round trip p50 {rt['p50']:.3f} ms  p99 {rt['p99']:.3f} ms  (n={rt['n']}, {r['site']})")
    write_report("devices", results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
