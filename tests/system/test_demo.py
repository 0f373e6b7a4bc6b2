"""``cohaptic demo``: three real sites start, answer on their printed URLs, and stop
without leaving a process behind (site processes and their loop processes), whether they
are stopped by SIGTERM, by ``--duration-s``, or must be killed because they ignore
SIGTERM. Everything on free loopback ports."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from cohaptic.commands.demo import ProcessGroupSupervisor, free_port_block, site_commands

pytestmark = pytest.mark.timeout(180)

REPO = Path(__file__).resolve().parents[2]


def _pid_alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _demo(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "cohaptic.cli", "demo", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _read_until_ready(proc: subprocess.Popen[str], timeout_s: float = 120.0) -> list[str]:
    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        if line.startswith("ready:"):
            return lines
    raise AssertionError("the demo never said ready:\n" + "\n".join(lines))


def test_demo_serves_three_sites_and_sigterm_leaves_no_process(tmp_path):
    base = free_port_block()
    proc = _demo("--headless", "--api-port-base", str(base))
    try:
        lines = _read_until_ready(proc)
        site_pids = [int(m.group(1)) for m in
                     (re.search(r"\(pid (\d+)\)", ln) for ln in lines) if m]
        assert len(site_pids) == 3
        text = "\n".join(lines)
        for i in (1, 2, 3):
            url = f"http://127.0.0.1:{base + i - 1}"
            assert f"{url}/docs" in text and f"{url}/api/state" in text
            assert httpx.get(f"{url}/api/health", timeout=10).json() == {"status": "ok", "site": i}
        loop_pids = [httpx.get(f"http://127.0.0.1:{base + i - 1}/api/metrics", timeout=10)
                     .json()["loop"]["loop_pid"] for i in (1, 2, 3)]
        assert all(_pid_alive(p) for p in site_pids + loop_pids)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
        assert "demo stopped (SIGTERM)" in out
        assert not [p for p in site_pids + loop_pids if _pid_alive(p)]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_demo_stops_by_itself_after_duration():
    base = free_port_block()
    proc = _demo("--headless", "--duration-s", "1", "--api-port-base", str(base))
    out, _ = proc.communicate(timeout=150)
    assert proc.returncode == 0, out
    assert "demo stopped (duration)" in out and "stopping in 1 s" in out


def test_demo_refuses_a_busy_port():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = _demo("--headless", "--api-port-base", str(port - 1))
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert f"port {port} (API of site 2) is not free" in out


def test_site_commands_form_a_full_mesh(tmp_path):
    cmds = site_commands(tmp_path / "token", 9001, 9081)
    assert [c.api_port for c in cmds] == [9001, 9002, 9003]
    argv = cmds[1].argv
    assert "--emulate-links" in argv and argv[argv.index("--device") + 1] == "sim"
    assert {argv[k + 1] for k, a in enumerate(argv) if a == "--peer"} == \
        {"1=ws://127.0.0.1:9001", "3=ws://127.0.0.1:9003"}
    assert argv[argv.index("--viewer-port") + 1] == "9082"
    assert "--no-viewer" in site_commands(tmp_path / "token", 9001, None)[0].argv


STUBBORN = r"""
import os, signal, subprocess, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
child = subprocess.Popen([sys.executable, "-c",
    "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(600)"])
print(child.pid, flush=True)
time.sleep(600)
"""


def test_supervisor_kills_what_ignores_sigterm_and_its_children(tmp_path):
    sup = ProcessGroupSupervisor(grace_s=0.5)
    log = tmp_path / "stubborn.log"
    leader = sup.spawn("stubborn", [sys.executable, "-c", STUBBORN], log)
    deadline = time.monotonic() + 30
    while not log.read_text().strip() and time.monotonic() < deadline:
        time.sleep(0.05)
    grandchild = int(log.read_text().split()[0])
    assert _pid_alive(leader.pid) and _pid_alive(grandchild)
    codes = sup.stop()
    assert codes == {"stubborn": -signal.SIGKILL}
    deadline = time.monotonic() + 10
    while _pid_alive(grandchild) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _pid_alive(grandchild)


def _autogroup(pid: int) -> str:
    """The scheduler autogroup line of ``pid`` (empty in the root autogroup)."""
    try:
        return Path(f"/proc/{pid}/autogroup").read_text().strip()
    except OSError:
        return "?"


def test_supervised_children_get_their_own_group_but_stay_in_our_session(tmp_path):
    """A process group of its own (stopped group-wide), but our session: a new session
    would be a scheduler autogroup of its own, where the site's nice values would not
    order it against the other sites' processes."""
    sup = ProcessGroupSupervisor(grace_s=0.5)
    child = sup.spawn("waits", [sys.executable, "-c", "import time; time.sleep(600)"],
                      tmp_path / "waits.log")
    try:
        assert os.getpgid(child.pid) == child.pid != os.getpgid(0)
        assert os.getsid(child.pid) == os.getsid(0)
        if Path("/proc/self/autogroup").exists():
            assert _autogroup(child.pid) == _autogroup(os.getpid())
    finally:
        assert sup.stop() == {"waits": -signal.SIGTERM}
