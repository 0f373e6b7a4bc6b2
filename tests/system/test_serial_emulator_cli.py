"""``cohaptic-client --serial-emulator`` as a separate process, read by the real adapter."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from cohaptic.devices.device_config import DeviceConfig
from cohaptic.devices.serial_device import SerialDevice

from test_serial_device import wait_until  # noqa: E402 - shared polling helper

TIMEOUT_S = 15.0



@pytest.mark.parametrize("protocol", ["binary", "text"])
def test_emulator_process_speaks_protocol_injects_faults_and_unplugs(protocol):
    proc = subprocess.Popen(
        [sys.executable, "-m", "cohaptic.client_sim.cli", "--serial-emulator", "--protocol", protocol,
         "--behavior", "sine", "--inject", "nan,bad-crc", "--inject-every-s", "0.1",
         "--log-level", "WARNING"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    dev = None
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/"), path
        dev = SerialDevice(path, DeviceConfig(protocol=protocol), reopen_interval_s=0.05).start()
        assert wait_until(lambda: dev.status()["frames"] > 100)
        xs = set()
        assert wait_until(lambda: xs.add(round(dev.latest().position_m[0], 4)) or len(xs) > 5)
        reasons = {"non_finite"} | ({"crc"} if protocol == "binary" else {"format"})
        assert wait_until(lambda: reasons <= set(dev.status()["rejected"]))
        proc.send_signal(signal.SIGINT)                  # Ctrl-C: the device goes away
        _, err = proc.communicate(timeout=TIMEOUT_S)
        assert proc.returncode == 0, err
        assert "emulator sent" in err
        assert wait_until(lambda: dev.status()["state"] == "unplugged")
    finally:
        if dev is not None:
            dev.stop()
        if proc.poll() is None:
            proc.kill()
