"""``cohaptic site``: run one site (its haptic loop process, REST API, device and peer
websockets, viewer) until Ctrl-C or SIGTERM.

Composition only: the session is loaded, a :class:`SiteRuntime` (the loop process) is
wrapped by the FastAPI app, the peer bridge and the viewer are attached when their
packages are present (the viewer in a process of its own), and uvicorn serves it on
127.0.0.1 unless told otherwise. On
SIGINT/SIGTERM uvicorn shuts down gracefully and the app's lifespan stops the viewer,
the bridge and the loop process, in that order.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import os
import signal
import socket
import sys
from typing import TYPE_CHECKING, Any

from ..engine.errors import CohapticError
from . import link_shaping, mirror_via
from .peer_args import parse_peer_items

if TYPE_CHECKING:             # imported lazily at run time: the CLI loads without them
    from ..bridge.bridge import PeerBridge
    from ..site.runtime import SiteRuntime

__all__ = ["register", "parse_peers", "parse_device", "transport_setting", "udp_port_setting"]

log = logging.getLogger("cohaptic.site")

LINK_PROFILES = link_shaping.NAMED_PROFILES


def register(subparsers: Any) -> None:
    """Add the ``site`` subcommand and its options to the CLI."""
    p = subparsers.add_parser(
        "site", help="run one site server (haptic loop, REST API, peers, device, viewer)",
        description="Run one site of a shared haptic VE. Everything binds to 127.0.0.1 "
                    "unless --api-host/--viewer-host say otherwise.")
    p.add_argument("--session", required=True, metavar="NAME|FILE",
                   help="a preset (two-user-prediction, three-user, ...) or a session TOML file")
    p.add_argument("--site", required=True, type=int, metavar="ID", help="this site's id in the session")
    p.add_argument("--api-host", default="127.0.0.1", metavar="H")
    p.add_argument("--api-port", type=int, default=None, metavar="P", help="default 8000 + site id")
    p.add_argument("--peer", action="append", default=[], metavar="ID=ws://HOST:PORT",
                   help="another site's API address (repeat per peer)")
    p.add_argument("--device", default="ws", metavar="KIND[:TARGET]",
                   help="sim: simulated user acting out the scenarios; ws: wait for a /ws/device "
                        "client (default); serial:PATH: a serial haptic device (cohaptic's "
                        "protocol); haply-2diy:PATH; inverse3:ws://HOST:PORT (the Haply "
                        "Inverse Service); touch[:NAME] (OpenHaptics); forcedimension")
    p.add_argument("--device-file", default=None, metavar="F",
                   help="TOML device file (its [device] table: axes, scale, offset, force "
                        "limit, ...; see docs/devices.md) for a device the site opens itself")
    p.add_argument("--token-file", default=None, metavar="F",
                   help="file whose first line is the session token (default: a random token, printed)")
    p.add_argument("--emulate-links", action="store_true",
                   help="apply the session's delay/jitter/loss to outgoing peer packets in the application")
    p.add_argument("--schedule", default=None, metavar="SCHEDULE.toml",
                   help="follow a gain schedule (cohaptic schedule): the measured round trip "
                        "picks the row, changes agreed by every site (docs/beyond.md §6)")
    p.add_argument("--link-profile", default=None, type=link_shaping.link_profile_arg,
                   metavar="NAME|FILE",
                   help="with --emulate-links: every link gets this network profile's delay "
                        f"and jitter (thesis Table 2.1: {', '.join(LINK_PROFILES)}), or a "
                        "measured path's (a FILE.toml from cohaptic probe), instead of the session's")
    link_shaping.add_arguments(p)
    p.add_argument("--transport", default=None, metavar="auto|udp|ws",
                   help="how peer packets travel: udp (datagrams, one per packet; a peer that "
                        "cannot is refused), ws (the websocket), auto (datagrams while they "
                        "arrive both ways, else the websocket). Default: $COHAPTIC_TRANSPORT, "
                        "else the session's [network] transport, else auto")
    p.add_argument("--udp-port", default=None, metavar="P",
                   help="the UDP port peers send datagrams to (default: the API port's number; "
                        "0: any free port)")
    p.add_argument("--udp-announce-port", default=None, metavar="P",
                   help="the UDP port peers are told to send to, when a NAT or a container's "
                        "port mapping puts it elsewhere (default: --udp-port)")
    mirror_via.add_arguments(p)
    p.add_argument("--realtime", action="store_true", help="ask for SCHED_FIFO for the haptic loop")
    p.add_argument("--realtime-bridge", action="store_true",
                   help="ask for SCHED_FIFO priority 10 (under the loop's 50) for the main "
                        "process: the peer bridge and the API (the viewer and the analysis "
                        "worker stay normal)")
    p.add_argument("--viewer-host", default="127.0.0.1", metavar="H")
    p.add_argument("--viewer-port", type=int, default=None, metavar="P", help="default 8080 + site id")
    p.add_argument("--no-viewer", action="store_true", help="do not start the 3-D viewer")
    p.add_argument("--tls-cert", default=None, metavar="F",
                   help="this site's certificate (PEM, from cohaptic certs): serve the API, "
                        "/ws/peer and /ws/device over TLS")
    p.add_argument("--tls-key", default=None, metavar="F", help="the key of --tls-cert")
    p.add_argument("--tls-ca", default=None, metavar="F",
                   help="the session CA (ca.pem): wss:// peers and peer clients must have "
                        "certificates it signed")
    p.add_argument("--site-secrets", default=None, metavar="F",
                   help="this site's pair keys (siteI.secrets, from cohaptic tokens or certs): "
                        "the peer hello proves which site this is, not only the token")
    p.add_argument("--allowed-host", action="append", default=[], metavar="NAME",
                   help="a host name the API and viewer answer to besides IP addresses and "
                        "localhost (repeat; other Host headers get 421)")
    p.set_defaults(func=run)


def parse_device(text: str) -> str:
    """``sim``, ``ws`` or a hardware device ``KIND[:TARGET]``; for hardware, its Python
    package and vendor library must be there (one line naming what to install)."""
    if text in ("sim", "ws"):
        return text
    from ..devices.registry import check_support, parse_device_spec
    check_support(parse_device_spec(text).kind)     # MissingDeviceSupport is a CohapticError
    return text


def _device_config(path: str | None, device: str) -> Any:
    """The ``--device-file``'s :class:`DeviceConfig` (None without the flag); only a
    device the site opens itself reads one, so the flag is refused with sim and ws."""
    if path is None:
        return None
    if device in ("sim", "ws"):
        raise CohapticError(f"--device-file needs a device the site opens (serial:PATH, "
                            f"haply-2diy:PATH, ...), not --device {device}")
    from ..devices.device_config import load_device_config

    return load_device_config(path)      # DeviceConfigError names the field: one line


def parse_peers(items: list[str], session: Any, site_id: int) -> dict[int, str]:
    """``--peer ID=URL`` items as {site: URL}, each a peer of ``site_id`` (else a one-line error)."""
    def url(value: str, item: str) -> str:
        if not value.startswith(("ws://", "wss://")):
            raise CohapticError(f"--peer {item!r}: expected ID=ws://HOST:PORT")
        return value.rstrip("/")

    return parse_peer_items(items, session, site_id, flag="--peer", form="ID=ws://HOST:PORT",
                            convert=url)


def _check_port(host: str, port: int, what: str) -> None:
    if not 0 < port < 65536:
        raise CohapticError(f"{what} {port} is not a valid port")
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise CohapticError(f"cannot listen on {host}:{port} ({what}): {exc.strerror}") from None


TRANSPORTS = ("auto", "udp", "ws")      # cohaptic.engine.session.TRANSPORTS, without the import


def transport_setting(flag: str | None, env: Any, session: Any = None) -> str | None:
    """``--transport``, else ``$COHAPTIC_TRANSPORT``, else the session's ``[network]
    transport`` (None when no session is given yet); a bad value is a one-line error
    naming its source."""
    for value, where in ((flag, "--transport"), (env.get("COHAPTIC_TRANSPORT") or None,
                                                 "COHAPTIC_TRANSPORT")):
        if value is not None:
            if value not in TRANSPORTS:
                raise CohapticError(f"{where} {value!r}: choose one of {', '.join(TRANSPORTS)}")
            return str(value)
    return None if session is None else str(session.transport)


def _transport_args(args: argparse.Namespace) -> tuple[str | None, int, int | None]:
    """The transport settings checked before the slow imports (bad input: one line at
    once): the mode if the flag or environment gives it, the UDP port, the announced
    port; the port is checked free here when the mode is known to use it."""
    mode = transport_setting(args.transport, os.environ)
    api_port = args.api_port if args.api_port is not None else 8000 + args.site
    udp_port = udp_port_setting(args.udp_port, api_port)
    announce = (udp_port_setting(args.udp_announce_port, 0, "--udp-announce-port", 1)
                if args.udp_announce_port is not None else None)
    if mode not in (None, "ws"):
        _check_udp_port(args.api_host, udp_port)
    return mode, udp_port, announce


def udp_port_setting(text: str | None, api_port: int, flag: str = "--udp-port",
                     lowest: int = 0) -> int:
    """``--udp-port`` (0: any free port; default: the API port's number, UDP's own space)."""
    if text is None:
        return api_port
    try:
        port = int(text)
    except ValueError:
        raise CohapticError(f"{flag} {text!r} is not a port number") from None
    if not lowest <= port < 65536:
        raise CohapticError(f"{flag} {port} is not a valid port ({lowest}..65535"
                            + ("; 0: any free port)" if lowest == 0 else ")"))
    return port


def _check_udp_port(host: str, port: int) -> None:
    """A UDP port someone holds (with SO_REUSEPORT or not) is one line at start."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError as exc:
            raise CohapticError(f"cannot listen for datagrams on {host}:{port} (--udp-port): "
                                f"{exc.strerror}") from None


def _spin_s() -> float:
    """The loop's busy-wait before each deadline: ``COHAPTIC_LOOP_SPIN_US`` (a tuning
    knob for benchmarks; by default none, :data:`cohaptic.site.loop.clock.DEFAULT_SPIN_S`)."""
    from ..site.loop.haptic_loop import DEFAULT_SPIN_S

    raw = os.environ.get("COHAPTIC_LOOP_SPIN_US")
    if raw is None:
        return DEFAULT_SPIN_S
    try:
        us = float(raw)
    except ValueError:
        raise CohapticError(f"COHAPTIC_LOOP_SPIN_US={raw!r} is not a number") from None
    if not 0.0 <= us <= 1000.0:
        raise CohapticError(f"COHAPTIC_LOOP_SPIN_US={raw!r}: must be in [0, 1000] µs")
    return us * 1e-6


def _make_bridge(runtime: "SiteRuntime", peers: dict[int, str], token: str, emulate: bool,
                 profile: str | None, on_session_change: Any,
                 shaping: tuple[dict[int, Any], str | None] = ({}, None),
                 ssl_context: Any = None, site_secrets: Any = None,
                 certificate_names: bool = False,
                 transport: tuple[str, str, int, int | None] = ("ws", "127.0.0.1", 0, None)) -> Any:
    try:
        from ..bridge import PeerBridge
    except ImportError as exc:
        log.warning("site %d: peer bridge unavailable (%s); running without peers", runtime.site_id, exc)
        if peers:
            print(f"warning: no peer bridge installed; ignoring --peer {', '.join(map(str, peers))}",
                  file=sys.stderr)
        return None
    try:
        return PeerBridge(runtime, peers=peers, token=token, emulate_links=emulate,
                          profile=profile, impairments=shaping[0], shaped_by=shaping[1],
                          on_session_change=on_session_change, ssl_context=ssl_context,
                          site_secrets=site_secrets, certificate_names=certificate_names,
                          transport=transport[0], udp_host=transport[1], udp_port=transport[2],
                          udp_announce_port=transport[3])
    except ValueError as exc:
        raise CohapticError(str(exc)) from None


def _make_viewer(runtime: "SiteRuntime", host: str, port: int, control: Any, token: str,
                 bridge: "PeerBridge | None" = None,
                 allowed_hosts: frozenset[str] = frozenset()) -> Any:
    """The viewer in its own process (:class:`cohaptic.viewer.process.ViewerProcess`);
    this process never imports viser, it only checks that the viewer process can."""
    import importlib.util

    if importlib.util.find_spec("viser") is None:
        log.warning("site %d: viewer unavailable (viser is not installed); running without it",
                    runtime.site_id)
        return None
    from ..viewer.process import ViewerProcess

    return ViewerProcess(runtime, host=host, port=port, session_control=control, token=token,
                         bridge=bridge, allowed_hosts=allowed_hosts)


def _load_schedule(path: str, session: Any) -> Any:
    """``--schedule``: the table, refused (exit 2) if it is not this session's."""
    from ..analysis.schedule_table import load_schedule

    schedule = load_schedule(path)
    schedule.check_session(session)
    return schedule


def _schedule_follower(schedule: Any, runtime: Any, ctx: Any) -> Any:
    """The ``--schedule`` follower of this site, reading the bridge's measured delays."""
    from ..site.schedule_live import LiveFollower

    def measured() -> list[float]:
        rows = ctx.bridge.peers_status() if ctx.bridge is not None else []
        return [r["rtt_low_ms"] / 1e3 for r in rows if r["connected"] and r["rtt_low_ms"]]

    return LiveFollower(schedule, runtime.site_id, lambda: runtime.session, measured,
                        ctx.session_control.change_session)


def check_servable(session: Any) -> None:
    """A session that live sites can't run as it says is one line at start, not a silent
    plain star: relayed hands exist in the simulator and the model, not on the wire."""
    if session.relay_via is not None:
        raise CohapticError(f"session {session.name!r}: a star whose hub relays hands "
                            f"(relay_via = {session.relay_via}) runs in the simulator and the "
                            "model only; the peer packet has no room for relayed hands yet")


def run(args: argparse.Namespace) -> int:
    """Run ``cohaptic site`` with the parsed ``args``; the exit status."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    faulthandler.register(signal.SIGUSR1, all_threads=True)   # kill -USR1 <pid>: dump stacks
    early_mode, udp_port, announce = _transport_args(args)
    import uvicorn

    from ..engine import load_session
    from ..site.api.http_limits import SourceLimits, uvicorn_limits
    from ..security.hosts import normalise_hosts
    from ..security.site_secrets import load_site_secrets
    from ..site.api.app import SiteContext, create_app
    from ..site.runtime import SiteRuntime
    from ..site.session_control import SessionControl
    from ..security.tls import TlsFiles, client_context, uvicorn_tls_options
    from ..security.tokens import load_token

    session = load_session(args.session)
    if args.site not in session.site_ids:
        raise CohapticError(f"--site {args.site}: session {session.name!r} has sites "
                            f"{', '.join(map(str, session.site_ids))}")
    check_servable(session)
    if args.link_profile is not None and not args.emulate_links:
        raise CohapticError(f"--link-profile {args.link_profile} needs --emulate-links "
                            "(the profile replaces the emulated links' delay and jitter)")
    device = parse_device(args.device)
    device_config = _device_config(args.device_file, device)
    peers = parse_peers(args.peer, session, args.site)
    shaping = link_shaping.link_shaping(args, session, args.site)
    token, generated = load_token(args.token_file)
    tls = TlsFiles.from_args(args.tls_cert, args.tls_key, args.tls_ca)
    site_secrets = (load_site_secrets(args.site_secrets, args.site)
                    if args.site_secrets is not None else None)
    if tls is None and any(u.startswith("wss://") for u in peers.values()):
        raise CohapticError("a wss:// --peer needs --tls-cert/--tls-key/--tls-ca (the "
                            "session's certificates: cohaptic certs)")
    api_port = args.api_port if args.api_port is not None else 8000 + args.site
    viewer_port = args.viewer_port if args.viewer_port is not None else 8080 + args.site
    _check_port(args.api_host, api_port, "--api-port")
    if not args.no_viewer:
        _check_port(args.viewer_host, viewer_port, "--viewer-port")
    transport = early_mode or str(session.transport)
    if early_mode is None and transport != "ws":
        _check_udp_port(args.api_host, udp_port)
    vias = mirror_via.parse_vias(args, session, args.site, transport)
    schedule = _load_schedule(args.schedule, session) if args.schedule is not None else None

    runtime = SiteRuntime(session, args.site, device=device, realtime=args.realtime,
                          spin_s=_spin_s(), device_config=device_config)
    ctx = SiteContext(runtime=runtime, token=token)
    ctx.peer_cert_required = tls is not None and tls.ca is not None
    ctx.source_limits = SourceLimits()
    ctx.allowed_hosts = normalise_hosts(args.allowed_host)
    ctx.session_control = SessionControl(runtime, lambda: ctx.bridge)
    ctx.bridge = _make_bridge(runtime, peers, token, args.emulate_links,
                              link_shaping.named_profile(args.link_profile),
                              ctx.session_control.apply_remote,
                              shaping, client_context(tls) if tls else None,
                              site_secrets, ctx.peer_cert_required,
                              (transport, args.api_host, udp_port, announce))
    mirror_via.attach(ctx.bridge, vias, session)
    if schedule is not None:
        ctx.schedule_follower = _schedule_follower(schedule, runtime, ctx)
    if not args.no_viewer:
        ctx.viewer = _make_viewer(runtime, args.viewer_host, viewer_port, ctx.session_control,
                                  token, ctx.bridge, ctx.allowed_hosts)
    app = create_app(ctx)
    if ctx.bridge is not None:       # one recording across the session (POST a trial)
        from ..site.trials import TrialRecorder

        app.state.trials = TrialRecorder(runtime, ctx.recordings_dir, lambda: ctx.bridge)
        ctx.bridge.on_trial = app.state.trials.on_message

    print(f"cohaptic site {args.site} of session {session.name!r} ({session.scheme}, "
          f"fingerprint {session.fingerprint()})")
    scheme = "https" if tls is not None else "http"
    print(f"  api:    {scheme}://{args.api_host}:{api_port}/api/health   (docs: /docs)"
          + (f"   TLS: {tls.cert}" + (f", peers checked against {tls.ca}" if tls.ca else "")
             if tls is not None else ""))
    if ctx.viewer is not None:
        from ..viewer.access import viewer_key
        print(f"  viewer: http://{args.viewer_host}:{viewer_port}/   (read-only until unlocked "
              f"with the token or the viewer key {viewer_key(token)})")
    print(f"  device: {device}; peers: "
          + (", ".join(f"{j}={u}" for j, u in peers.items()) or "none"))
    if ctx.bridge is not None:
        port = ctx.bridge.transports.port
        print(f"  transport: {transport}" + (f" (datagrams on udp {args.api_host}:{port})"
                                             if port is not None else ""))
    if generated:
        print(f"  token:  {token}")
    sys.stdout.flush()
    tls_options = uvicorn_tls_options(tls)
    limits = uvicorn_limits(runtime.rejected, ctx.source_limits, tls_options.pop("ws", None))
    config = uvicorn.Config(app, host=args.api_host, port=api_port, log_level="warning",
                            ws_max_size=64 * 1024, lifespan="on", **tls_options,
                            proxy_headers=False,   # no proxy in front: not parsed per request
                            access_log=False,      # off at log level warning, still paid per request
                            **limits)
    server = _server_class(realtime_bridge=args.realtime_bridge)(config)
    _raise_main_priority()           # after the imports: a starting site does not outrank running ones
    if args.realtime_bridge:         # from the start of serving; the processes spawned while
        _request_main_fifo(reset_on_fork=True)    # it starts up do not inherit it
    server.run()
    return 0


def _raise_main_priority() -> None:
    """The main process (bridge, API) one rung below the loop on the priority ladder
    (:data:`cohaptic.site.scheduling.MAIN_NICE`), once its imports are done (seconds of CPU
    that, at −5, made the event loops of the sites already running wait up to 29 ms)
    and before it serves. Its children reset themselves (the loop up to nice −10, the
    viewer and the analysis worker down to +5 and 0). Refused without CAP_SYS_NICE: said
    once, and the site runs at its nice."""
    from ..site.scheduling import MAIN_NICE, set_nice

    if not set_nice(MAIN_NICE):
        log.info("main process: nice %d refused (needs CAP_SYS_NICE); running at nice %d",
                 MAIN_NICE, os.getpriority(os.PRIO_PROCESS, 0))


MAIN_FIFO_PRIORITY = 10      # under the haptic loop's 50: the loop always wins a core


def _request_main_fifo(*, reset_on_fork: bool) -> bool:
    """``--realtime-bridge``: SCHED_FIFO for the serving thread (the event loop: bridge,
    device websocket, API), taken after the imports, first with ``SCHED_RESET_ON_FORK``
    (the loop, viewer and analysis processes it spawns start normal, so none imports
    for seconds at FIFO priority, holding a core from the other sites' main processes),
    then without it, so the request pool's threads inherit it. On a loaded
    machine the bridge's frames wait for a core as long as any other task's time slice;
    measured in ``bench.bench_mesh``, that, not the bridge's own work, sets its added
    latency. The loop asks for its own FIFO with ``--realtime``; the viewer and the analysis
    worker also reset themselves (:func:`cohaptic.site.scheduling.normal_scheduling`) should
    one be restarted later."""
    policy = os.SCHED_FIFO | (os.SCHED_RESET_ON_FORK if reset_on_fork else 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(MAIN_FIFO_PRIORITY))
    except (PermissionError, OSError, AttributeError) as exc:
        print(f"warning: --realtime-bridge: SCHED_FIFO refused ({exc}); the bridge runs with "
              "the normal scheduler", file=sys.stderr)
        return False
    return True


def _server_class(realtime_bridge: bool = False) -> Any:
    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn, minus re-raising the caught signal after the graceful shutdown: a
        site stopped by SIGINT/SIGTERM has shut down cleanly and exits with 0. With
        ``--realtime-bridge``: once started (the loop and viewer processes spawned), the
        threads started from now on (the request pool) inherit SCHED_FIFO too."""

        async def startup(self, sockets: Any = None) -> None:
            await super().startup(sockets=sockets)
            if realtime_bridge:
                _request_main_fifo(reset_on_fork=False)

        def handle_exit(self, sig: int, frame: Any) -> None:
            if self.should_exit and sig == signal.SIGINT:
                self.force_exit = True
            self.should_exit = True

    return Server
