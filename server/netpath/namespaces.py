"""``SiteNet``: sites in network namespaces on one bridge, each link direction delayed in
the kernel's path.

Site k lives in namespace ``chp-<tag>-k`` with address ``10.213.X.k/24`` on a veth pair
whose other end joins a bridge in this namespace (address ``.254``, so this process
reaches every site's API). In each site's namespace, iptables queues the packets to each
peer (``OUTPUT -d PEER -j NFQUEUE``) to one delayer process (``cohaptic netpath delay``)
holding them that direction's one-way delay. Loss is a kernel rule at the receiver
(``INPUT -m statistic --mode random -j DROP``: dropped in OUTPUT, a packet would fail its
sender's ``send`` with EPERM, which no network does), changeable while running
(``set_loss``). Everything is named with the run's tag (the creating pid and a counter),
so ``sweep`` removes what a killed run left and nothing of a live one; ``close`` (the
context manager's exit) removes this run's, whatever failed.
"""

from __future__ import annotations

import atexit
import itertools
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..engine.errors import CohapticError
from .delayer import NetpathUnavailable

__all__ = ["SiteNet", "sweep", "available", "symmetric_delays"]

PREFIX = "chp"
_NS_RE = re.compile(rf"^{PREFIX}-([0-9a-f]{{6}})([0-9a-z])-(\d+)$")
_LINK_RE = re.compile(rf"^{PREFIX}([0-9a-f]{{6}})([0-9a-z])(b|v\d+)$")
_COUNTER = itertools.count()
_LOSS_CHAIN = "CHP_LOSS"
READY_TIMEOUT_S = 60.0


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(argv, capture_output=True, text=True)
    if check and r.returncode != 0:
        raise CohapticError(f"{' '.join(argv)} failed: {(r.stderr or r.stdout).strip()}")
    return r


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def available() -> str | None:
    """Why ``SiteNet`` cannot run here (one line), or None when it can."""
    if sys.platform != "linux":
        return "network namespaces and NFQUEUE are Linux only"
    if os.geteuid() != 0:
        return "network namespaces and iptables need root"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return f"{tool} not found (apt-get install iproute2 iptables)"
    try:
        import netfilterqueue  # noqa: F401
    except ImportError:
        return "the netfilterqueue package is missing (pip install 'cohaptic[netpath]')"
    return None


def symmetric_delays(rtt_s: Mapping[tuple[int, int], float]) -> dict[tuple[int, int], float]:
    """{(a, b): round trip} -> each direction's one-way delay, half the round trip."""
    out: dict[tuple[int, int], float] = {}
    for (a, b), rtt in rtt_s.items():
        out[(a, b)] = out[(b, a)] = rtt / 2.0
    return out


def sweep() -> list[str]:
    """Delete the ``chp-`` namespaces (their processes killed) and links whose creating
    process is gone; returns their names. A live run's are left alone."""
    gone: list[str] = []
    # Links first: deleting a veth's host end takes its namespace end with it at once,
    # where a deleted namespace would free its veth later, in the kernel's own time.
    for line in _run("ip", "-o", "link", "show", check=False).stdout.split("\n"):
        parts = line.split(":")
        if len(parts) < 2:
            continue
        name = parts[1].strip().split("@")[0]
        m = _LINK_RE.match(name)
        if m and not _pid_alive(int(m.group(1), 16)):
            _run("ip", "link", "del", name, check=False)
            gone.append(name)
    for line in _run("ip", "netns", "list", check=False).stdout.split("\n"):
        name = line.split(" ")[0].strip()
        m = _NS_RE.match(name)
        if not m or _pid_alive(int(m.group(1), 16)):
            continue
        _kill_namespace_processes(name)
        _run("ip", "netns", "del", name, check=False)
        gone.append(name)
    return gone


def _kill_namespace_processes(ns: str) -> None:
    pids = _run("ip", "netns", "pids", ns, check=False).stdout.split()
    for p in pids:
        try:
            os.kill(int(p), signal.SIGKILL)
        except (ProcessLookupError, ValueError):
            pass


@dataclass
class SiteNet:
    """Namespaces for ``sites`` joined by a bridge; ``delays_s[(a, b)]`` is the one-way
    delay of packets from site a to site b (missing: undelayed), ``jitter_s`` every
    delay's jitter, ``loss`` every direction's loss probability (kernel rule)."""

    sites: Sequence[int]
    delays_s: Mapping[tuple[int, int], float] = field(default_factory=dict)
    jitter_s: float = 0.0
    loss: float = 0.0
    python: str = sys.executable
    realtime: bool = True
    tag: str = ""
    subnet: str = ""                    # "10.213.X"
    work_dir: Path | None = None
    delayers: dict[int, subprocess.Popen] = field(default_factory=dict)
    _closed: bool = False
    _own_work_dir: bool = False
    _final_stats: dict[int, Any] = field(default_factory=dict)

    # ---------------------------------------------------------------- names
    def ns(self, site: int) -> str:
        return f"{PREFIX}-{self.tag}-{site}"

    def addr(self, site: int) -> str:
        return f"{self.subnet}.{site}"

    @property
    def host_addr(self) -> str:
        """This namespace's address on the bridge (what the sites see the host as)."""
        return f"{self.subnet}.254"

    @property
    def bridge(self) -> str:
        return f"{PREFIX}{self.tag}b"

    def exec_argv(self, site: int, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside site's namespace."""
        return ["ip", "netns", "exec", self.ns(site), *argv]

    def popen(self, site: int, argv: Sequence[str], **kw: Any) -> subprocess.Popen:
        """Start ``argv`` in site's namespace (the caller stops it; ``close`` kills what is left)."""
        return subprocess.Popen(self.exec_argv(site, argv), **kw)

    # ---------------------------------------------------------------- life cycle
    def __enter__(self) -> "SiteNet":
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def open(self) -> None:
        why = available()
        if why:
            raise NetpathUnavailable(why)
        if len(set(self.sites)) != len(self.sites) or not all(1 <= s <= 200 for s in self.sites):
            raise CohapticError(f"sites must be distinct ids 1..200, got {list(self.sites)}")
        for (a, b), d in self.delays_s.items():
            if a not in self.sites or b not in self.sites or a == b:
                raise CohapticError(f"delay ({a}, {b}) is not a link between two of {list(self.sites)}")
        sweep()
        self.tag = f"{os.getpid():06x}"[-6:] + "0123456789abcdefghijklmnopqrstuvwxyz"[next(_COUNTER) % 36]
        self.subnet = self._free_subnet()
        if self.work_dir is None:
            self.work_dir = Path(tempfile.mkdtemp(prefix=f"{PREFIX}-{self.tag}-"))
            self._own_work_dir = True
        atexit.register(self.close)
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _free_subnet(self) -> str:
        used = _run("ip", "-4", "-o", "addr", "show", check=False).stdout + \
            _run("ip", "-4", "route", "show", "table", "all", check=False).stdout
        start = int(self.tag[:6], 16) % 200
        for i in range(250):
            x = 20 + (start + i) % 230
            if f"10.213.{x}." not in used:
                return f"10.213.{x}"
        raise CohapticError("no free 10.213.X.0/24 subnet for the namespaces")

    def _build(self) -> None:
        br = self.bridge
        _run("ip", "link", "add", br, "type", "bridge")
        _run("ip", "addr", "add", f"{self.host_addr}/24", "dev", br)
        _run("ip", "link", "set", br, "up")
        for s in self.sites:
            ns, host_end = self.ns(s), f"{PREFIX}{self.tag}v{s}"
            _run("ip", "netns", "add", ns)
            _run("ip", "link", "add", host_end, "type", "veth", "peer", "name", "eth0", "netns", ns)
            _run("ip", "link", "set", host_end, "master", br)
            _run("ip", "link", "set", host_end, "up")
            _run("ip", "-n", ns, "addr", "add", f"{self.addr(s)}/24", "dev", "eth0")
            _run("ip", "-n", ns, "link", "set", "eth0", "up")
            _run("ip", "-n", ns, "link", "set", "lo", "up")
        for s in self.sites:
            self._start_delayer(s)
        for s in self.sites:
            self._wait_ready(s)
            self._rules(s)

    def _peers_delayed(self, site: int) -> list[tuple[int, float]]:
        return sorted((b, d) for (a, b), d in self.delays_s.items() if a == site)

    def _start_delayer(self, site: int) -> None:
        peers = self._peers_delayed(site)
        if not peers:
            return
        argv = [self.python, "-m", "cohaptic.cli", "netpath", "delay",
                "--jitter-ms", repr(self.jitter_s * 1e3), "--stats", str(self._stats_path(site))]
        for peer, d in peers:
            argv += ["--queue", str(peer), "--delay-ms", repr(d * 1e3)]
        if not self.realtime:
            argv.append("--no-realtime")
        log = open(self._log_path(site), "wb")
        try:
            self.delayers[site] = self.popen(site, argv, stdout=log, stderr=subprocess.STDOUT,
                                             stdin=subprocess.DEVNULL)
        finally:
            log.close()

    def _log_path(self, site: int) -> Path:
        assert self.work_dir is not None
        return self.work_dir / f"delayer-{site}.log"

    def _stats_path(self, site: int) -> Path:
        assert self.work_dir is not None
        return self.work_dir / f"delayer-{site}.json"

    def delayer_log(self, site: int) -> str:
        p = self._log_path(site)
        return p.read_text(errors="replace") if p.exists() else ""

    def _wait_ready(self, site: int) -> None:
        proc = self.delayers.get(site)
        if proc is None:
            return
        deadline = time.monotonic() + READY_TIMEOUT_S
        while "cohaptic netpath: ready" not in self.delayer_log(site):
            if proc.poll() is not None:
                raise NetpathUnavailable(f"the delayer of site {site} exited ({proc.returncode}): "
                                         f"{self.delayer_log(site).strip()[-400:]}")
            if time.monotonic() > deadline:
                raise CohapticError(f"the delayer of site {site} was not ready in {READY_TIMEOUT_S:g} s")
            time.sleep(0.05)

    def _ipt(self, site: int, *rule: str) -> None:
        _run("ip", "netns", "exec", self.ns(site), "iptables", "-w", *rule)

    def _rules(self, site: int) -> None:
        self._ipt(site, "-N", _LOSS_CHAIN)
        self._ipt(site, "-A", "INPUT", "-j", _LOSS_CHAIN)
        for peer, _ in self._peers_delayed(site):
            self._ipt(site, "-A", "OUTPUT", "-d", f"{self.addr(peer)}/32", "-j", "NFQUEUE",
                      "--queue-num", str(peer))
        self._loss_rules(site, self.loss)

    def _loss_rules(self, site: int, loss: float) -> None:
        self._ipt(site, "-F", _LOSS_CHAIN)
        if loss <= 0.0:
            return
        for peer in self.sites:
            if peer != site:
                self._ipt(site, "-A", _LOSS_CHAIN, "-s", f"{self.addr(peer)}/32", "-m", "statistic",
                          "--mode", "random", "--probability", f"{loss:.6f}", "-j", "DROP")

    def set_loss(self, loss: float) -> None:
        """Every direction's kernel loss probability from now on (0 removes the rules)."""
        if not 0.0 <= loss < 1.0:
            raise CohapticError(f"loss must be a probability in [0, 1), got {loss!r}")
        for s in self.sites:
            self._loss_rules(s, loss)
        self.loss = loss

    def rules(self, site: int) -> str:
        """``iptables -S`` inside site's namespace (for the record and the tests)."""
        return _run("ip", "netns", "exec", self.ns(site), "iptables", "-S").stdout

    def delayer_stats(self) -> dict[int, Any]:
        """Each delayer's stats (per-queue counts, release lateness), once ``close`` stopped it."""
        return dict(self._final_stats)

    def close(self) -> None:
        """Stop the delayers, kill what still runs in the namespaces, delete namespaces and
        links; every step tried whatever the others did. Idempotent."""
        if self._closed or not self.tag:
            return
        self._closed = True
        try:
            atexit.unregister(self.close)
        except Exception:
            pass
        for proc in self.delayers.values():
            if proc.poll() is None:
                proc.terminate()
        for proc in self.delayers.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        for s in self.sites:
            _kill_namespace_processes(self.ns(s))
        for s in self.sites:
            _run("ip", "link", "del", f"{PREFIX}{self.tag}v{s}", check=False)
            _run("ip", "netns", "del", self.ns(s), check=False)
        _run("ip", "link", "del", self.bridge, check=False)
        import json

        for s in self.delayers:
            try:
                self._final_stats[s] = json.loads(self._stats_path(s).read_text())
            except (OSError, ValueError):
                pass
        if self._own_work_dir and self.work_dir is not None:
            shutil.rmtree(self.work_dir, ignore_errors=True)

    def leftovers(self) -> list[str]:
        """This run's namespaces and links still present (empty after ``close``)."""
        names = [ln.split(" ")[0] for ln in _run("ip", "netns", "list", check=False).stdout.split("\n")]
        links = [ln.split(":")[1].strip().split("@")[0] for ln in
                 _run("ip", "-o", "link", "show", check=False).stdout.split("\n") if ln.count(":") >= 2]
        mine = f"{PREFIX}-{self.tag}-", f"{PREFIX}{self.tag}"
        return [n for n in names + links if n.startswith(mine)]
