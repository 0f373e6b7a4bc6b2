"""``cohaptic site --device serial:PATH`` against the pty device emulator (a separate
process): the loop polls the serial adapter, the emulated hand moves the site's HIP."""

from __future__ import annotations

import subprocess
import sys

from tests.site_helpers import REPO, site_process, wait_until


def test_a_serial_device_drives_the_hip(tmp_path):
    emu = subprocess.Popen(
        [sys.executable, "-m", "client_sim.cli", "--serial-emulator", "--protocol", "binary",
         "--behavior", "sine", "--log-level", "WARNING"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = emu.stdout.readline().strip()
        assert path.startswith("/dev/"), path
        with site_process(tmp_path, session="two-user-prediction", site=1,
                          device=f"serial:{path}") as site:
            wait_until(lambda: site.get("/api/state")["device"]["samples"] > 200, 20,
                       f"no serial samples reached the loop:\n{site.log()}")
            xs = set()
            wait_until(lambda: xs.add(round(site.get("/api/state")["hip_pos"][0], 5)) or len(xs) > 4,
                       10, "the HIP does not follow the device")
            st = site.get("/api/state")
            assert st["device"]["kind"] == "serial"
            assert st["device"]["sample_age_s"] is not None and st["device"]["sample_age_s"] < 0.5
    finally:
        emu.terminate()
        emu.wait(10)
