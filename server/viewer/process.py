"""The viewer in a process of its own: viser's threads never share the GIL with the bridge.

:class:`ViewerProcess` is what ``cohaptic site`` runs in its main process: it spawns the
viewer process, answers its requests on the event loop and stops it. The viewer process
(:func:`run_viewer`) attaches to the haptic loop's snapshot block in shared memory for
every frame it draws, and sends the browser hand, scheme and gain changes and recording
requests over one ``SOCK_SEQPACKET`` socket pair (JSON messages). The main process runs
each through the path the REST API uses (``SessionControl`` in a worker thread, the
runtime's ``set_browser_hand`` checks) and answers; malformed messages are counted in
``runtime.rejected`` (``viewer:bad_message``). The main process never imports viser.
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import socket
import time
from dataclasses import dataclass
from typing import Any

from ..engine.errors import CohapticError, SessionError
from ..engine.session import Session
from ..site.scheduling import set_thread_nice
from .remote import MAX_WIRE_BYTES, decode, encode
from .protocols import HostRuntime, LinkStatusSource

__all__ = ["ViewerProcess", "ViewerConfig", "run_viewer", "VIEWER_NICE"]

log = logging.getLogger("cohaptic.site")

VIEWER_NICE = 5               # the loop, the bridge and the API come first under contention
START_TIMEOUT_S = 90.0        # viser's import and first bind (seconds on a loaded machine)
STOP_TIMEOUT_S = 3.0
STATS_PERIOD_S = 1.0          # the viewer process reports its update rate this often
SESSION_POLL_S = 0.5          # and asks whether the session changed this often
_WORKER_OPS = ("scheme", "gains", "rec_start", "rec_stop")


@dataclass(frozen=True)
class ViewerConfig:
    """What the viewer process needs (pickled to the spawned child)."""

    site_id: int
    session: Session
    snapshot_name: str
    host: str
    port: int
    token: str
    update_hz: float
    allowed_hosts: frozenset[str] = frozenset()     # --allowed-host


def _pair() -> tuple[socket.socket, socket.socket]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    for s in (a, b):
        for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
            try:
                s.setsockopt(socket.SOL_SOCKET, opt, 4 * MAX_WIRE_BYTES)
            except OSError:
                pass
    return a, b


# ---------------------------------------------------------------- the site's side
class ViewerProcess:
    """The site's handle on its viewer process (the same start/stop/stats as SiteViewer)."""

    def __init__(self, runtime: HostRuntime, *, host: str = "127.0.0.1", port: int,
                 session_control: Any, token: str, bridge: LinkStatusSource | None = None,
                 update_hz: float | None = None,
                 allowed_hosts: frozenset[str] = frozenset()) -> None:
        self.runtime = runtime
        self.allowed_hosts = allowed_hosts
        self.host = host
        self.port = int(port)
        self.control = session_control
        self.token = token
        self._bridge = bridge
        self.update_hz = update_hz
        self._process: Any = None
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready: asyncio.Future | None = None
        self._stats: dict[str, Any] = {}
        self._stats_at = 0.0
        self.requests = 0
        self.hand_posts = 0

    @property
    def url(self) -> str:
        """The viewer's page."""
        return f"http://{self.host}:{self.port}/"

    @property
    def pid(self) -> int | None:
        """The viewer process's pid, or None when it is not running."""
        return self._process.pid if self._process is not None else None


    async def start(self) -> None:
        """Spawn the viewer process; return once it serves (or raise saying why)."""
        if self._process is not None:
            return
        import multiprocessing

        if self.runtime.snapshot_name is None:
            raise CohapticError("the viewer process needs a running loop (snapshot block)")
        self._loop = loop = asyncio.get_running_loop()
        mine, theirs = _pair()
        mine.setblocking(False)
        self._sock = mine
        config = ViewerConfig(site_id=self.runtime.site_id, session=self.runtime.session,
                              snapshot_name=self.runtime.snapshot_name, host=self.host,
                              port=self.port, token=self.token,
                              update_hz=float(self.update_hz or 0.0),
                              allowed_hosts=self.allowed_hosts)
        ctx = multiprocessing.get_context("spawn")
        self._process = ctx.Process(target=run_viewer, args=(config, theirs),
                                    name=f"cohaptic-viewer-{self.runtime.site_id}", daemon=True)
        self._ready = loop.create_future()
        self._process.start()
        set_thread_nice(self._process.pid, VIEWER_NICE)   # before its imports, not after
        theirs.close()
        loop.add_reader(mine.fileno(), self._on_readable)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._ready.done():
            if not self._process.is_alive():
                code = self._process.exitcode
                await self.stop()
                raise CohapticError(f"the viewer process exited at start (code {code})")
            if time.monotonic() > deadline:
                await self.stop()
                raise CohapticError(f"the viewer process did not serve within {START_TIMEOUT_S:g} s")
            await asyncio.wait({self._ready}, timeout=0.1)
        log.info("site %d: viewer process %d serving on %s", self.runtime.site_id,
                 self._process.pid, self.url)

    async def stop(self) -> None:
        """Ask the viewer process to quit; terminate it if it does not (idempotent)."""
        proc = self._process
        if proc is None:
            return
        self._send({"op": "quit"})
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while proc.is_alive() and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        if proc.is_alive():
            log.warning("site %d: viewer process did not quit; terminating it", self.runtime.site_id)
            proc.terminate()
            proc.join(2.0)
        if proc.is_alive():
            proc.kill()
            proc.join(2.0)
        if self._sock is not None:
            if self._loop is not None:
                try:
                    self._loop.remove_reader(self._sock.fileno())
                except (ValueError, OSError):
                    pass
            self._sock.close()
            self._sock = None
        self._process = None

    def stats(self) -> dict[str, Any]:
        """The viewer process's last report (update rate, clients, errors) and its state."""
        proc = self._process
        out = dict(self._stats)
        out.update({"process": "running" if proc is not None and proc.is_alive() else "stopped",
                    "pid": self.pid, "port": self.port, "requests": self.requests,
                    "hand_posts": self.hand_posts,
                    "report_age_s": time.monotonic() - self._stats_at if self._stats_at else None})
        return out

    # ---- the socket
    def _send(self, msg: dict[str, Any]) -> None:
        sock = self._sock
        if sock is None:
            return
        try:
            sock.send(encode(msg))
        except (BlockingIOError, InterruptedError):
            self.runtime.rejected["viewer:reply_dropped"] += 1
        except OSError:
            pass                      # the viewer process is gone

    def _on_readable(self) -> None:
        sock = self._sock
        if sock is None:
            return
        for _ in range(256):
            try:
                data = sock.recv(MAX_WIRE_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                data = b""
            if not data:                  # the viewer process has gone
                if self._loop is not None:
                    self._loop.remove_reader(sock.fileno())
                if self._process is not None:
                    log.warning("site %d: the viewer process closed its socket", self.runtime.site_id)
                return
            msg = decode(data)
            if msg is None:
                self.runtime.rejected["viewer:bad_message"] += 1
                continue
            try:
                self._dispatch(msg)
            except Exception as exc:      # a bad request never breaks the reader
                self.runtime.rejected["viewer:bad_message"] += 1
                log.warning("site %d: viewer request refused: %r", self.runtime.site_id, exc)

    def _dispatch(self, msg: dict[str, Any]) -> None:
        op = msg.get("op")
        if op == "hand":
            self.hand_posts += 1
            pos = msg.get("position_m")
            if pos is not None and not (isinstance(pos, list) and len(pos) == 3):
                self.runtime.rejected["viewer:browser_hand"] += 1
                return
            # None releases; the runtime checks the numbers (finite, within 1 m)
            self.runtime.set_browser_hand(None if pos is None else tuple(pos))
        elif op == "ready":
            self.port = int(msg.get("port", self.port))
            if self._ready is not None and not self._ready.done():
                self._ready.set_result(True)
        elif op == "stats":
            if isinstance(msg.get("stats"), dict):
                self._stats, self._stats_at = msg["stats"], time.monotonic()
        elif op == "peers":
            bridge = self._bridge
            rows = list(bridge.peers_status()) if bridge is not None else []
            self._reply(msg, {"ok": True, "result": rows})
        elif op == "session":
            s = self.runtime.session
            fp = s.fingerprint()
            self._reply(msg, {"ok": True, "fingerprint": fp,
                              "session": s.to_dict() if msg.get("fingerprint") != fp else None})
        elif op in _WORKER_OPS:
            self.requests += 1
            assert self._loop is not None
            fut = self._loop.run_in_executor(None, self._work, msg)
            fut.add_done_callback(lambda f, m=msg: self._reply(m, f.result()))
        else:
            self.runtime.rejected["viewer:bad_message"] += 1

    def _reply(self, request: dict[str, Any], answer: dict[str, Any]) -> None:
        rid = request.get("id")
        if rid is not None:
            self._send({"id": rid, **answer})

    def _work(self, msg: dict[str, Any]) -> dict[str, Any]:
        """A change or a recording request, in a worker thread: the same calls the REST
        API makes, and the answer it would give (refusals by kind)."""
        from ..site.session_control import UnstableChange

        op = msg["op"]
        try:
            if op == "scheme":
                result = self.control.change_scheme(msg.get("scheme"))
            elif op == "gains":
                force = msg.get("force", False)
                if not isinstance(force, bool):
                    raise SessionError("force", "must be true or false")
                result = self.control.change_gains(msg.get("changes"), force)
            elif op == "rec_start":
                path = msg.get("path")
                if not isinstance(path, str) or not path.strip():
                    raise SessionError("path", "a recording needs a file path")
                self.runtime.recording_start(path.strip())
                result = {"recording": True, "path": path.strip()}
            else:
                result = self.runtime.recording_stop()
        except SessionError as exc:
            return {"ok": False, "kind": "session", "field": exc.field, "problem": exc.problem}
        except UnstableChange as exc:
            return {"ok": False, "kind": "unstable", "spectral_radius": exc.spectral_radius,
                    "delta": exc.delta, "message": str(exc)}
        except CohapticError as exc:
            return {"ok": False, "kind": "error", "message": str(exc)}
        answer: dict[str, Any] = {"ok": True, "result": _jsonable(result)}
        if op in ("scheme", "gains"):
            answer["session"] = self.runtime.session.to_dict()
        return answer


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


# ---------------------------------------------------------------- the viewer's side
def _die_with_parent() -> None:
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_viewer(config: ViewerConfig, sock: socket.socket) -> None:
    """Process entry point (``multiprocessing`` spawn target): serve until told to quit,
    until the site's main process goes, or on SIGTERM."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)          # the site stops us
    _die_with_parent()
    from ..site.scheduling import normal_scheduling

    normal_scheduling(VIEWER_NICE)           # never SCHED_FIFO like the bridge; below it
    from .remote import LinkError, MainLink, RemoteControl, RemoteRuntime
    from .viewer import UPDATE_HZ, SiteViewer

    link = MainLink(sock)
    signal.signal(signal.SIGTERM, lambda *_: link.quit.set())
    runtime = RemoteRuntime(config.site_id, config.session, config.snapshot_name, link)
    kwargs: dict[str, Any] = {"host": config.host, "port": config.port,
                              "session_control": RemoteControl(runtime),
                              "update_hz": config.update_hz or UPDATE_HZ,
                              "allowed_hosts": config.allowed_hosts}
    viewer = SiteViewer(runtime, links=runtime.bridge, token=config.token, **kwargs)
    try:
        viewer.start()
        link.post("ready", port=viewer.port, pid=os.getpid())
        next_stats = next_session = time.monotonic()
        while not link.quit.wait(0.1):
            now = time.monotonic()
            try:
                if now >= next_session:
                    next_session = now + SESSION_POLL_S
                    runtime.refresh_session()
                if now >= next_stats:
                    next_stats = now + STATS_PERIOD_S
                    stats = viewer.stats()
                    snap = runtime.latest_snapshot()
                    stats["snapshot_reads"] = runtime.snapshot_reads
                    stats["last_tick"] = snap.tick if snap is not None else None
                    link.post("stats", stats=stats)
            except LinkError:
                if link.closed.is_set():
                    break
    finally:
        viewer.stop()
        runtime.close()
        link.close()
