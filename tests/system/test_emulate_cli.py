"""``cohaptic-client --emulate haply-2diy|inverse3``: prints where the device is (a pty
path, a ws:// URL) as its first line, is a working device there for the real adapter,
and stops cleanly on Ctrl-C (to the host, an unplug)."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from cohaptic.devices.registry import default_config, make_adapter, parse_device_spec
from cohaptic.engine import load_session
from cohaptic.engine.scenarios import rest_position
from test_device_adapters import poll

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize("kind", ["haply-2diy", "inverse3"])
def test_emulate_prints_where_and_works_with_the_adapter(kind):
    proc = subprocess.Popen([sys.executable, "-m", "cohaptic.client_sim.cli", "--emulate", kind,
                             "--session", "two-user-prediction", "--site-id", "1", "--behavior", "hold"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        where = proc.stdout.readline().strip()
        assert where.startswith("/dev/pts/" if kind == "haply-2diy" else "ws://127.0.0.1:"), where
        session = load_session("two-user-prediction")
        rest = rest_position(session, 1)
        cfg = default_config(kind, rest)               # the site's mapping without a device file
        dev = make_adapter(parse_device_spec(f"{kind}:{where}"), cfg).start()
        try:
            assert dev.wait_connected(10.0), dev.status()
            # the emulated hand holds still at the rest position: the site would read just that
            assert poll(lambda: dev.latest() is not None and
                        all(abs(a - b) < 1e-3 for a, b in zip(dev.latest().position_m, rest))), dev.latest()
            proc.send_signal(signal.SIGINT)
            assert proc.wait(20) == 0
            assert poll(lambda: dev.status()["state"] == "unplugged"), dev.status()
        finally:
            dev.stop()
        assert "emulator" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
