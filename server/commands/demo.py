"""``cohaptic demo``: the three-user session as three site processes on this machine.

Each site is a real ``cohaptic site`` with a simulated user (``--device sim``) and the
thesis's delays applied in the application (``--emulate-links``: 176/80/112 ms, Ch 8),
sharing a random token in a private temporary file; ``--tls`` links them over ``wss://``
with a session CA. Supervision is this command's job: each child has its own process group
inside the demo's session (one scheduler autogroup, so the loops' nice −10 ranks them ahead
of every viewer); on Ctrl-C, SIGTERM, SIGHUP, a child's death or ``--duration-s`` each group
gets SIGTERM, then SIGKILL after the grace period, and every child is waited for. Each child
also asks for SIGTERM should the demo be killed (PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import argparse
import ctypes
import importlib.util
import os
import random
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from ..engine.errors import CohapticError

__all__ = ["register", "run", "SiteCommand", "ProcessGroupSupervisor", "site_commands",
           "free_port_block"]

SESSION = "three-user"
SITE_IDS = (1, 2, 3)
HEALTH_TIMEOUT_S = 90.0
STOP_GRACE_S = 8.0
_PR_SET_PDEATHSIG = 1


def register(subparsers: Any) -> None:
    """Add the ``demo`` subcommand and its options to the CLI."""
    p = subparsers.add_parser(
        "demo", help="run the three-user session as three local sites with emulated links",
        description="Start three `cohaptic site` processes for the three-user session "
                    "(simulated users, link emulation at the thesis's delays), print their "
                    "URLs, and stop them all cleanly on Ctrl-C or SIGTERM.")
    p.add_argument("--session", default=SESSION, metavar="NAME|FILE",
                   help="the session its sites run, one site per [[sites]] (default "
                        f"{SESSION}; e.g. four-user)")
    p.add_argument("--headless", action="store_true", help="no 3-D viewers (--no-viewer)")
    p.add_argument("--duration-s", type=float, default=None, metavar="D",
                   help="stop after D seconds of running (default: until Ctrl-C)")
    p.add_argument("--api-port-base", type=int, default=8001, metavar="P",
                   help="site i serves its API on P + i - 1 (default 8001)")
    p.add_argument("--viewer-port-base", type=int, default=8081, metavar="P",
                   help="site i serves its viewer on P + i - 1 (default 8081)")
    p.add_argument("--transport", default=None, metavar="auto|udp|ws",
                   help="how the sites carry peer packets (cohaptic site --transport; default: "
                        "$COHAPTIC_TRANSPORT, else auto)")
    p.add_argument("--tls", action="store_true",
                   help="TLS between the sites: a session CA and certificates are made, peers "
                        "link over wss:// and the APIs serve https")
    p.set_defaults(func=run)


@dataclass(frozen=True)
class SiteCommand:
    site_id: int
    api_port: int
    viewer_port: int | None
    argv: tuple[str, ...]
    tls: bool = False

    @property
    def api_url(self) -> str:
        """The site's REST API base URL."""
        return f"{'https' if self.tls else 'http'}://127.0.0.1:{self.api_port}"


def site_commands(token_file: Path, api_base: int, viewer_base: int | None,
                  certs_dir: Path | None = None, transport: str | None = None,
                  session: str = SESSION) -> list[SiteCommand]:
    """The ``cohaptic site`` command lines of the three sites (full mesh, loopback); with
    ``certs_dir`` (``cohaptic certs`` output) over TLS; ``transport`` passed on when given
    (each site's datagrams on the UDP port of its API port's number)."""
    from ..engine.session import load_session

    s_cfg = load_session(session)
    out = []
    for i in s_cfg.site_ids:
        api = api_base + i - 1
        argv = [sys.executable, "-m", "cohaptic.cli", "site", "--session", session,
                "--site", str(i), "--api-port", str(api), "--device", "sim",
                "--token-file", str(token_file), "--emulate-links"]
        if transport is not None:
            argv += ["--transport", transport]
        if certs_dir is not None:
            argv += ["--tls-cert", str(certs_dir / f"site{i}.pem"),
                     "--tls-key", str(certs_dir / f"site{i}.key"),
                     "--tls-ca", str(certs_dir / "ca.pem")]
        scheme = "ws" if certs_dir is None else "wss"
        for j in s_cfg.peers(i):
            argv += ["--peer", f"{j}={scheme}://127.0.0.1:{api_base + j - 1}"]
        viewer = viewer_base + i - 1 if viewer_base is not None else None
        argv += ["--no-viewer"] if viewer is None else ["--viewer-port", str(viewer)]
        out.append(SiteCommand(i, api, viewer, tuple(argv), tls=certs_dir is not None))
    return out


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM if the demo dies (Linux; best effort)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


class ProcessGroupSupervisor:
    """Children in their own process groups (in our session, so in our autogroup), stopped
    group-wide: TERM, wait, KILL, wait."""

    def __init__(self, grace_s: float = STOP_GRACE_S) -> None:
        self.grace_s = grace_s
        self.children: list[tuple[str, subprocess.Popen[bytes]]] = []

    def spawn(self, name: str, argv: Sequence[str], log_path: Path) -> subprocess.Popen[bytes]:
        """Start ``argv`` in its own process group, output to ``log_path``; kept for stopping.
        ``process_group=0``, not a new session: one autogroup for the whole demo, where the
        sites' priority ladder (loop −10, main −5, viewer +5) holds across sites."""
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(list(argv), stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, process_group=0,
                                    preexec_fn=_die_with_parent,
                                    env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.children.append((name, proc))
        return proc

    def exited(self) -> list[tuple[str, int]]:
        """Children that have already exited, with their exit codes."""
        return [(n, p.returncode) for n, p in self.children if p.poll() is not None]

    @staticmethod
    def _signal_group(proc: subprocess.Popen[bytes], sig: int) -> None:
        try:
            os.killpg(proc.pid, sig)      # pgid == pid: process_group=0
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self) -> dict[str, int]:
        """Stop every child and its group; returns exit codes by name."""
        for _, proc in self.children:
            self._signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        for _, proc in self.children:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for _, proc in self.children:
            # the leader may be gone while members of its group linger: kill the group
            self._signal_group(proc, signal.SIGKILL)
            proc.wait()
        return {n: p.returncode for n, p in self.children}


def _check_free(port: int, what: str) -> None:
    if not 0 < port < 65536:
        raise CohapticError(f"{what} {port} is not a valid port")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise CohapticError(f"port {port} ({what}) is not free: {exc.strerror}") from None


def free_port_block(n: int = 3, *, rng: random.Random | None = None) -> int:
    """A base port ``P`` with ``P … P + n − 1`` free on 127.0.0.1 (for ``--api-port-base``
    in tests and benchmarks)."""
    rng = rng or random.Random()
    for _ in range(500):
        base = rng.randrange(20000, 60000)
        socks: list[socket.socket] = []
        try:
            for k in range(n):
                s = socket.socket()
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise CohapticError(f"found no {n} consecutive free ports on 127.0.0.1")


def _healthy(url: str, ca: Path | None = None) -> bool:
    import ssl

    context = ssl.create_default_context(cafile=str(ca)) if ca is not None else None
    try:
        with urllib.request.urlopen(url + "/api/health", timeout=1.0, context=context) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def run(args: argparse.Namespace) -> int:
    """Run ``cohaptic demo`` with the parsed ``args``; the exit status."""
    if args.duration_s is not None and not args.duration_s > 0:
        raise CohapticError(f"--duration-s must be > 0, got {args.duration_s:g}")
    headless = args.headless or importlib.util.find_spec("cohaptic.viewer") is None
    if args.transport is not None and args.transport not in ("auto", "udp", "ws"):
        raise CohapticError(f"--transport {args.transport!r}: choose one of auto, udp, ws")
    from ..engine.session import load_session
    from .site import check_servable

    demo_session = load_session(args.session)
    check_servable(demo_session)
    site_ids = demo_session.site_ids
    for i in site_ids:
        _check_free(args.api_port_base + i - 1, f"API of site {i}")
        if not headless:
            _check_free(args.viewer_port_base + i - 1, f"viewer of site {i}")

    stop = threading.Event()
    why: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        why.append(signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    workdir = Path(tempfile.mkdtemp(prefix="cohaptic-demo-"))
    token = secrets.token_urlsafe(24)
    token_file = workdir / "token"
    token_file.touch(mode=0o600)
    token_file.write_text(token + "\n")
    certs_dir: Path | None = None
    if args.tls:
        from ..security.certificates import make_session_certificates

        certs_dir = workdir / "certs"
        make_session_certificates(certs_dir, site_ids)
    sites = site_commands(token_file, args.api_port_base,
                          None if headless else args.viewer_port_base, certs_dir, args.transport,
                          args.session)
    sup = ProcessGroupSupervisor()
    code = 0
    try:
        for s in sites:
            proc = sup.spawn(f"site {s.site_id}", s.argv, workdir / f"site{s.site_id}.log")
            print(f"started site {s.site_id} (pid {proc.pid}), log {workdir}/site{s.site_id}.log")
        sys.stdout.flush()
        ca = certs_dir / "ca.pem" if certs_dir is not None else None
        code = _wait_ready(sites, sup, stop, workdir, ca)
        if code == 0 and not stop.is_set():
            _print_urls(sites, token, args.duration_s, ca, args.session)
            code = _run_until_stopped(sup, stop, args.duration_s, workdir)
    finally:
        codes = sup.stop()
        token_file.unlink(missing_ok=True)
        if certs_dir is not None:            # the keys go with the sites
            shutil.rmtree(certs_dir, ignore_errors=True)
        for s, h in previous.items():
            signal.signal(s, h)
    reason = why[0] if why else ("duration" if code == 0 else "failure")
    print(f"demo stopped ({reason}); sites exited with "
          + ", ".join(f"{n}: {c}" for n, c in codes.items()))
    return code


def _report_dead(sup: ProcessGroupSupervisor, workdir: Path, when: str) -> bool:
    """Say which sites have exited (with the end of their logs); True if any has."""
    dead = sup.exited()
    for name, rc in dead:
        log = workdir / f"site{name.split()[-1]}.log"
        print(f"{name} exited {when} with {rc}:\n{_tail(log)}", file=sys.stderr)
    return bool(dead)


def _wait_ready(sites: list[SiteCommand], sup: ProcessGroupSupervisor, stop: threading.Event,
                workdir: Path, ca: Path | None = None) -> int:
    deadline = time.monotonic() + HEALTH_TIMEOUT_S
    pending = {s.site_id: s for s in sites}
    while pending and not stop.is_set():
        if _report_dead(sup, workdir, "during start"):
            return 1
        for sid, s in list(pending.items()):
            if _healthy(s.api_url, ca):
                del pending[sid]
        if time.monotonic() > deadline:
            print(f"sites {sorted(pending)} not healthy within {HEALTH_TIMEOUT_S:g} s",
                  file=sys.stderr)
            return 1
        stop.wait(0.2)
    return 0


def _print_urls(sites: list[SiteCommand], token: str, duration_s: float | None,
                ca: Path | None = None, session: str = SESSION) -> None:
    from ..engine.session import load_session
    from ..viewer.access import viewer_key

    rtts = "/".join(f"{ln.rtt_s * 1e3:g}" for ln in load_session(session).links)
    print(f"\ncohaptic demo: {session} session, links emulated at {rtts} ms round trip"
          + (", over TLS (wss://)" if ca is not None else ""))
    for s in sites:
        print(f"  site {s.site_id}: dashboard {s.api_url}/   api {s.api_url}/api/state   "
              f"docs {s.api_url}/docs" + (f"   viewer http://127.0.0.1:{s.viewer_port}/"
                                           if s.viewer_port is not None else ""))
    print(f"  token (for PUT /api/session/...): {token}")
    if any(s.viewer_port is not None for s in sites):
        print(f"  the viewers are read-only until unlocked (Access, at the top of the panel) "
              f"with the token or the viewer key {viewer_key(token)}")
    if ca is not None:
        print(f"  session CA: {ca}   (e.g. curl --cacert {ca} {sites[0].api_url}/api/peers)")
    print("ready: " + (f"stopping in {duration_s:g} s" if duration_s else "Ctrl-C stops all sites"))
    sys.stdout.flush()


def _run_until_stopped(sup: ProcessGroupSupervisor, stop: threading.Event,
                       duration_s: float | None, workdir: Path) -> int:
    end = time.monotonic() + duration_s if duration_s else None
    while not stop.is_set():
        if _report_dead(sup, workdir, "unexpectedly"):
            return 1
        if end is not None and time.monotonic() >= end:
            return 0
        stop.wait(0.2)
    return 0
