"""``cohaptic site --device serial:PATH`` against the pty device emulator (a separate
process): the loop polls the serial adapter, the emulated hand moves the site's HIP."""

from __future__ import annotations

import subprocess
import sys

from site_helpers import REPO, site_process, wait_until


def test_a_serial_device_drives_the_hip(tmp_path):
    emu = subprocess.Popen(
        [sys.executable, "-m", "cohaptic.client_sim.cli", "--serial-emulator", "--protocol", "binary",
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


RIG_TOML = """[device]
name = "mm rig"
protocol = "text"
dof = 2
axes = [0, 1, -1]
scale = [0.001, 0.001, 1.0]
force_units_per_n = 1000.0
max_force_n = 3.0
"""


def test_a_text_protocol_device_file_drives_the_hip(tmp_path):
    # millimetres over the text protocol: with the default settings (binary, metres) the
    # site would reject every frame, so a moving HIP means the file was used
    rig = tmp_path / "rig.toml"
    rig.write_text(RIG_TOML)
    emu = subprocess.Popen(
        [sys.executable, "-m", "cohaptic.client_sim.cli", "--serial-emulator", "--protocol", "text",
         "--device-file", str(rig), "--behavior", "sine", "--log-level", "WARNING"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = emu.stdout.readline().strip()
        assert path.startswith("/dev/"), path
        with site_process(tmp_path, session="two-user-prediction", site=1,
                          device=f"serial:{path}", extra_args=["--device-file", str(rig)]) as site:
            wait_until(lambda: site.get("/api/state")["device"]["samples"] > 200, 20,
                       f"no serial samples reached the loop:\n{site.log()}")
            xs = set()
            wait_until(lambda: xs.add(round(site.get("/api/state")["hip_pos"][0], 5)) or len(xs) > 4,
                       10, "the HIP does not follow the device")
            assert all(abs(x) < 0.2 for x in xs), xs       # metres, not millimetres
            assert site.get("/api/state")["device"]["max_force_n"] <= 3.0
            assert "mm rig, text protocol" in site.log()
            wait_until(lambda: site.get("/api/state")["device"].get("protocol") == "text", 10,
                       "the adapter's status (protocol) is not in /api/state")
    finally:
        emu.terminate()
        emu.wait(10)


def test_a_device_file_needs_a_device_the_site_opens(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text(RIG_TOML)
    out = subprocess.run([sys.executable, "-m", "cohaptic.cli", "site", "--session", "two-user-prediction",
                          "--site", "1", "--device", "sim", "--device-file", str(rig), "--no-viewer"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "--device-file needs a device the site opens" in out.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[device]\nprotocol = 'morse'\n")
    out = subprocess.run([sys.executable, "-m", "cohaptic.cli", "site", "--session", "two-user-prediction",
                          "--site", "1", "--device", "serial:/dev/null", "--device-file", str(bad),
                          "--no-viewer"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "device.protocol" in out.stderr, out.stderr
