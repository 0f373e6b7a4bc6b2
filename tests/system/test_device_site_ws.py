"""``cohaptic-client`` processes against real ``cohaptic site`` processes on loopback
(``/ws/device``): the client drives the HIP and gets forces, and survives a site restart.

Only behaviour is asserted (the HIP follows the device, forces come back within the
limit, the site survives faults, unplugs and restarts), never timing: the machine is
shared and noisy.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cohaptic.engine import load_session
from site_helpers import REPO, TOKEN, free_port, site_process, start_site

pytestmark = pytest.mark.timeout(240)

TIMEOUT_S = 30.0
SUMMARY = re.compile(r"site (\d+), (\d+) connection\(s\), (\d+) samples sent, \d+ held back \(site behind\), "
                     r"(\d+) forces received, "
                     r"(\d+) rejected, max force rendered ([0-9.e+-]+) N")


def poll(pred, timeout_s: float = TIMEOUT_S, every_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if pred():
                return True
        except Exception:           # a site still starting, or just restarted
            pass
        time.sleep(every_s)
    return False


def start_client(tmp_path: Path, port: int, *args: str) -> subprocess.Popen:
    token = tmp_path / "client-token"
    token.write_text(TOKEN + "\n")
    return subprocess.Popen(
        [sys.executable, "-m", "cohaptic.client_sim.cli", "--site", f"ws://127.0.0.1:{port}",
         "--token-file", str(token), "--log-level", "WARNING", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)


def stop_client(proc: subprocess.Popen) -> re.Match:
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 0, err
    m = SUMMARY.search(out)
    assert m, out + err
    return m


def test_client_process_drives_the_hip_and_gets_forces(tmp_path):
    session = load_session("two-user-prediction")
    with site_process(tmp_path, session=session.name, site=1, device="ws") as sp:
        proc = start_client(tmp_path, sp.api_port, "--behavior", "sine", "--session", session.name)
        try:
            assert poll(lambda: sp.get("/api/state")["device"]["samples"] > 300)
            ys: list[float] = []
            # The sine reach runs from 30 mm off the face to 5 mm into the box, and back.
            assert poll(lambda: ys.append(sp.get("/api/state")["hip_pos"][1]) or max(ys) - min(ys) > 0.01)
            assert sp.get("/api/state")["device"]["attached"]
            m = stop_client(proc)
            assert int(m.group(1)) == 1 and int(m.group(4)) > 0
            assert float(m.group(6)) <= session.site(1).max_force_n + 1e-9
            assert sp.alive()
        finally:
            if proc.poll() is None:
                proc.kill()


def test_client_reconnects_after_a_site_restart(tmp_path):
    port = free_port()
    sp = start_site(tmp_path, session="two-user-prediction", site=2, device="ws", api_port=port)
    proc = start_client(tmp_path, port, "--behavior", "reach", "--session", "two-user-prediction")
    try:
        assert poll(lambda: sp.get("/api/state")["device"]["samples"] > 100)
        sp.stop()
        sp = start_site(tmp_path, session="two-user-prediction", site=2, device="ws", api_port=port)
        assert poll(lambda: sp.get("/api/state")["device"]["samples"] > 100)
        m = stop_client(proc)
        assert int(m.group(2)) == 2 and int(m.group(1)) == 2
    finally:
        if proc.poll() is None:
            proc.kill()
        sp.stop()
