"""``cohaptic-client``: a simulated user on a site's websocket, or an emulated serial device.

    cohaptic-client --site ws://HOST:PORT --token-file F [--behavior NAME] [--rate-hz R] [--dof 2|3]
    cohaptic-client --serial-emulator [--protocol binary|text] [--device-file F] [--link PATH]
    cohaptic-client --emulate haply-2diy|inverse3 [--session S --site-id N] [--device-file F]

Both run until Ctrl-C (or ``--duration-s``) and end with a one-line summary.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import signal
import statistics
import sys
import threading
import time
from pathlib import Path

from cohaptic.engine.errors import CohapticError

from .behaviours import BEHAVIOURS

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cohaptic-client",
        description="A simulated user's hand and device: streams positions to a cohaptic site "
                    "(/ws/device) and renders the forces it sends back; or, with --serial-emulator, "
                    "a serial haptic device on a pseudo-terminal.")
    mode = p.add_argument_group("websocket client")
    mode.add_argument("--site", metavar="URL", help="the site's device endpoint, e.g. ws://127.0.0.1:8765/ws/device "
                      "(the path /ws/device is added if missing)")
    mode.add_argument("--token-file", metavar="F", help="file holding the site's device token")
    mode.add_argument("--name", default="cohaptic-client", help="device name shown by the site")
    mode.add_argument("--max-force-n", type=float, default=None, help="the simulated device's force limit")
    emu = p.add_argument_group("serial device emulator")
    emu.add_argument("--serial-emulator", action="store_true",
                     help="open a pseudo-terminal, print its path, and behave as a serial device")
    emu.add_argument("--protocol", choices=("binary", "text"), default=None,
                     help="serial protocol (default: the device file's, else binary)")
    emu.add_argument("--device-file", metavar="F", help="TOML device file (axes, units, limits, rate)")
    emu.add_argument("--link", metavar="PATH", help="also make PATH a symlink to the pty (a stable name)")
    emu.add_argument("--inject", metavar="FAULTS", default="",
                     help="comma-separated faults to inject periodically: garbage, bad-crc, truncated, "
                          "nan, out-of-range")
    emu.add_argument("--inject-every-s", type=float, default=1.0, help="period of --inject (s)")
    emu.add_argument("--emulate", choices=("haply-2diy", "inverse3"), default=None,
                     help="emulate a maker's device instead: haply-2diy (a 2DIY board on a "
                          "pseudo-terminal, prints its path) or inverse3 (a stand-in Inverse "
                          "Service, prints its ws:// URL)")
    emu.add_argument("--port", type=int, default=0, help="--emulate inverse3: port to serve on (0: free)")
    emu.add_argument("--site-id", type=int, default=None, help="site the emulated user belongs to "
                     "(for scenario behaviours and the rest position)")
    both = p.add_argument_group("both")
    both.add_argument("--behavior", "--behaviour", dest="behaviour", default="sine", choices=BEHAVIOURS,
                      help="what the simulated person does (default: sine)")
    both.add_argument("--trace", metavar="CSV", help="trace for --behavior replay")
    both.add_argument("--script", metavar="TOML", help="steps for --behavior script")
    both.add_argument("--session", metavar="PRESET|FILE", default=None,
                      help="session (for scenario behaviours, hand mass and where the box is)")
    both.add_argument("--rate-hz", type=float, default=None, help="device rate (default 1000)")
    both.add_argument("--dof", type=int, choices=(2, 3), default=None, help="degrees of freedom (default 2)")
    both.add_argument("--duration-s", type=float, default=None, help="stop after this long")
    both.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def _session(arg: str | None):
    if arg is None:
        return None
    from cohaptic.engine.session import load_session
    return load_session(arg)


def _device_url(url: str) -> str:
    head, sep, rest = url.partition("://")
    if sep and "/" not in rest:
        return url + "/ws/device"
    return url


def _read_token(path: str | None) -> str:
    if not path:
        raise CohapticError("--token-file is required with --site")
    try:
        text = Path(path).read_text()
        token = text.splitlines()[0].strip() if text.strip() else ""   # the site's rule: line 1
    except OSError as exc:
        raise CohapticError(f"cannot read --token-file {path}: {exc.strerror}") from None
    if not token:
        raise CohapticError(f"--token-file {path} is empty")
    return token


# --------------------------------------------------------------------------- websocket client
def run_client(args: argparse.Namespace) -> int:
    from .hand_client import ClientOptions, HandClient, install_signal_handlers

    opts = ClientOptions(
        site_url=_device_url(args.site), token=_read_token(args.token_file), behaviour=args.behaviour,
        rate_hz=args.rate_hz or 1000.0, dof=args.dof or 2, session=_session(args.session),
        name=args.name, trace=args.trace, script=args.script, duration_s=args.duration_s,
        record_round_trips=True,
        **({"max_force_n": args.max_force_n} if args.max_force_n is not None else {}))

    async def go():
        client = HandClient(opts)
        install_signal_handlers(client)
        return await client.run()

    stats = asyncio.run(go())
    rtt = sorted(stats.round_trips_s)
    rtt_text = (f", round trip p50 {1e3 * statistics.median(rtt):.2f} ms p99 "
                f"{1e3 * rtt[int(0.99 * (len(rtt) - 1))]:.2f} ms" if rtt else "")
    print(f"cohaptic-client: site {stats.site_id}, {stats.connects} connection(s), "
          f"{stats.samples_sent} samples sent, {stats.samples_skipped} held back (site behind), "
          f"{stats.forces_received} forces received, "
          f"{stats.forces_rejected} rejected, max force rendered {stats.max_rendered_force_n:.3g} N"
          f"{rtt_text}", flush=True)
    return 0


# --------------------------------------------------------------------------- serial emulator
def run_emulator(args: argparse.Namespace) -> int:
    import dataclasses

    from cohaptic.devices.device_config import DeviceConfig, load_device_config
    from cohaptic.engine.users import SimulatedHand

    from .behaviours import make_behaviour
    from .serial_emulator import FAULTS, SerialEmulator

    cfg = load_device_config(args.device_file) if args.device_file else DeviceConfig()
    changes = {k: v for k, v in (("protocol", args.protocol), ("rate_hz", args.rate_hz),
                                 ("dof", args.dof)) if v is not None}
    cfg = dataclasses.replace(cfg, **changes) if changes else cfg
    faults = [f for f in args.inject.split(",") if f]
    for f in faults:
        if f not in FAULTS:
            raise CohapticError(f"--inject: unknown fault {f!r}; choose from {', '.join(FAULTS)}")
    session = _session(args.session)
    site_id = args.site_id if args.site_id is not None else (session.site_ids[0] if session else None)
    behaviour = make_behaviour(args.behaviour, session=session, site_id=site_id,
                               trace=args.trace, script=args.script)
    start = behaviour.command(0.0).intent_position_m
    mass = session.site(site_id).hand_mass_kg if session and site_id in session.site_ids else None
    hand = SimulatedHand(position_m=start, control_period_s=1.0 / cfg.rate_hz,
                         **({"mass_kg": mass} if mass else {}))
    emu = SerialEmulator(config=cfg, behaviour=behaviour, hand=hand, link=args.link)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    emu.start()
    print(f"{emu.path}", flush=True)
    print(f"cohaptic-client: serial emulator on {emu.path} ({cfg.protocol} protocol, {cfg.dof}-DOF, "
          f"{cfg.rate_hz:g} Hz); Ctrl-C to unplug", file=sys.stderr, flush=True)
    tick_s = args.inject_every_s if faults else 0.2
    deadline = time.monotonic() + args.duration_s if args.duration_s is not None else math.inf
    k = 0
    try:
        while not done.wait(max(0.0, min(tick_s, deadline - time.monotonic()))):
            if time.monotonic() >= deadline:
                break
            if faults:
                emu.inject(faults[k % len(faults)])
                k += 1
    finally:
        emu.stop()
    s = emu.stats
    print(f"cohaptic-client: emulator sent {s.sent} positions ({s.dropped} dropped), received "
          f"{s.forces} forces, rejected {emu.rejected or 'none'}", file=sys.stderr, flush=True)
    return 0


def run_vendor_emulator(args: argparse.Namespace) -> int:
    """``--emulate KIND``: a maker's device in software, mapped like the site maps it."""
    from cohaptic.devices.device_config import load_device_config
    from cohaptic.devices.registry import default_config
    from cohaptic.engine.scenarios import rest_position
    from cohaptic.engine.users import SimulatedHand

    from .behaviours import make_behaviour

    session = _session(args.session)
    site_id = args.site_id if args.site_id is not None else (session.site_ids[0] if session else None)
    rest = rest_position(session, site_id) if session is not None else (0.0, 0.0, 0.0)
    cfg = load_device_config(args.device_file) if args.device_file else default_config(args.emulate, rest)
    behaviour = make_behaviour(args.behaviour, session=session, site_id=site_id,
                               trace=args.trace, script=args.script)
    rate = args.rate_hz or 1000.0
    mass = session.site(site_id).hand_mass_kg if session and site_id in session.site_ids else None
    hand = SimulatedHand(position_m=behaviour.command(0.0).intent_position_m, control_period_s=1.0 / rate,
                         **({"mass_kg": mass} if mass else {}))
    if args.emulate == "haply-2diy":
        from .haply_emulator import HaplyBoardEmulator
        emu = HaplyBoardEmulator(config=cfg, behaviour=behaviour, hand=hand, link=args.link, rate_hz=rate)
        where = emu.path
    else:
        from .inverse_service_standin import InverseServiceStandIn
        emu = InverseServiceStandIn(config=cfg, behaviour=behaviour, hand=hand, port=args.port, rate_hz=rate)
        where = emu.url
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    emu.start()
    print(where, flush=True)
    print(f"cohaptic-client: emulated {args.emulate} on {where} ({rate:g} Hz); Ctrl-C to unplug",
          file=sys.stderr, flush=True)
    done.wait(args.duration_s)
    emu.stop()
    counts = {k: v for k, v in vars(emu.stats).items() if not isinstance(v, list)}
    print(f"cohaptic-client: {args.emulate} emulator: {counts}", file=sys.stderr, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        if args.emulate:
            return run_vendor_emulator(args)
        if args.serial_emulator:
            return run_emulator(args)
        if not args.site:
            build_parser().error("give --site URL (websocket client) or --serial-emulator")
        return run_client(args)
    except CohapticError as exc:
        print(f"cohaptic-client: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
