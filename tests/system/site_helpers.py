"""Start real ``cohaptic site`` processes on free loopback ports, for API-level tests.

Usage::

    with site_process(tmp_path, session="two-user-prediction", site=1, device="ws") as s:
        assert s.get("/api/health")["status"] == "ok"
        s.put("/api/session/scheme", {"scheme": "distributed"})      # token sent for you
        s.ws_url("/ws/device")

``start_site`` / ``SiteProcess.stop`` are the same without the context manager (for
tests that kill and restart a site). Everything binds to 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import httpx

__all__ = ["free_port", "SiteProcess", "start_site", "site_process", "linked_site_1", "loop_clock", "pid_alive",
           "wait_until",
           "REPO", "TOKEN"]

REPO = Path(__file__).resolve().parents[2]
TOKEN = "test-token-0123456789"
START_TIMEOUT_S = 90.0      # a site with its viewer serves once viser is imported: 20-30 s on a loaded
                            # machine (the viewer process allows itself 90 s, as here)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class SiteProcess:
    proc: subprocess.Popen
    site_id: int
    api_port: int
    token: str
    log_path: Path
    client: httpx.Client = field(repr=False)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    def ws_url(self, path: str) -> str:
        return f"ws://127.0.0.1:{self.api_port}{path}"

    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def get(self, path: str, **kw: Any) -> Any:
        r = self.client.get(path, **kw)
        r.raise_for_status()
        return r.json()

    def request(self, method: str, path: str, body: Any = None, *, token: str | None = "default") -> httpx.Response:
        headers = {} if token is None else {"Authorization": f"Bearer {self.token if token == 'default' else token}"}
        return self.client.request(method, path, json=body, headers=headers)

    def put(self, path: str, body: Any, **kw: Any) -> httpx.Response:
        return self.request("PUT", path, body, **kw)

    def post(self, path: str, body: Any = None, **kw: Any) -> httpx.Response:
        return self.request("POST", path, body, **kw)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 15.0, sig: int = signal.SIGTERM) -> int:
        """Signal the site and wait for it (kill it if it hangs); returns the exit code."""
        self.client.close()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


def start_site(tmp_path: Path, *, session: str = "two-user-prediction", site: int = 1,
               device: str = "ws", api_port: int | None = None,
               peers: dict[int, str] | None = None, extra_args: Sequence[str] = (),
               token: str = TOKEN, viewer: bool = False, wait: bool = True) -> SiteProcess:
    """Start ``cohaptic site`` and (by default) wait until ``/api/health`` answers."""
    port = api_port or free_port()
    token_file = tmp_path / f"token-{site}-{port}"
    token_file.write_text(token + "\n")
    args = [sys.executable, "-m", "cohaptic.cli", "site", "--session", session, "--site", str(site),
            "--api-port", str(port), "--device", device, "--token-file", str(token_file)]
    for j, url in (peers or {}).items():
        args += ["--peer", f"{j}={url}"]
    if viewer:
        args += ["--viewer-port", str(free_port())]
    else:
        args.append("--no-viewer")
    args += list(extra_args)
    log_path = tmp_path / f"site-{site}-{port}.log"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with log_path.open("wb") as fh:
        proc = subprocess.Popen(args, cwd=tmp_path, stdout=fh, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30.0)
    sp = SiteProcess(proc, site, port, token, log_path, client)
    if wait:
        wait_healthy(sp)
    return sp


def wait_healthy(sp: SiteProcess, timeout_s: float = START_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not sp.alive():
            raise RuntimeError(f"site {sp.site_id} exited with {sp.proc.returncode}:\n{sp.log()}")
        try:
            if sp.client.get("/api/health", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    sp.stop()
    raise RuntimeError(f"site {sp.site_id} did not become healthy in {timeout_s:g} s:\n{sp.log()}")


@contextlib.contextmanager
def site_process(tmp_path: Path, **kw: Any) -> Iterator[SiteProcess]:
    sp = start_site(tmp_path, **kw)
    try:
        yield sp
    finally:
        sp.stop()


@contextlib.contextmanager
def linked_site_1(tmp_path: Path, **kw: Any) -> Iterator[SiteProcess]:
    """Site 1 (as ``site_process``) with its peer site 2 running and linked: a live
    change must be agreed by every site, and is refused while a peer is away."""
    p2 = free_port()
    with site_process(tmp_path, session="two-user-prediction", site=2, device="sim",
                      api_port=p2) as s2:
        with site_process(tmp_path, session="two-user-prediction", site=1, device="sim",
                          peers={2: f"ws://127.0.0.1:{p2}"}, **kw) as site:
            wait_until(lambda: site.get("/api/peers")[0]["connected"], 60, "the link to site 2")
            wait_until(lambda: "analysis ready" in s2.log(), 200, "site 2's analysis",
                       poll_s=0.2)
            yield site


def wait_until(predicate: Any, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
    """Poll ``predicate()`` until true; fail with ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(poll_s)


def loop_clock(site: SiteProcess) -> tuple[int, float]:
    """(tick, CLOCK_MONOTONIC time the loop published it): the loop's own counter and
    timestamp, so a slow HTTP answer on a busy machine does not bias a measured rate."""
    loop = site.get("/api/metrics")["loop"]
    return loop["ticks"], loop["published_monotonic_s"]


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie still answers kill(0); look at its state
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return False
    return state != "Z"


SEQLOCK_FLOATS = 512


def seqlock_writer(name: str, stop: Any) -> None:
    """For the seqlock test: another process writes ever-new uniform payloads into the
    block ``name`` as fast as it can, until ``stop`` is set."""
    import struct

    from cohaptic.site.ipc import SeqlockBlock

    st = struct.Struct(f"<{SEQLOCK_FLOATS}d")
    block = SeqlockBlock(st.size, name=name)
    k = 0.0
    while not stop.is_set():
        k += 1.0
        block.write(st.pack_into, *([k] * SEQLOCK_FLOATS))
    block.close()
