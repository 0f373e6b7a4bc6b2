"""``cohaptic site --link-profile NAME``: the bridge's emulated links take the named
network profile (thesis Table 2.1) instead of the session's channel; without
``--emulate-links`` the flag is a one-line error."""

from __future__ import annotations

import subprocess
import sys

from cohaptic.bridge import NETWORK_PROFILES
from cohaptic.commands.site import LINK_PROFILES
from cohaptic.engine import load_session
from site_helpers import free_port, site_process

SESSION = "two-user-prediction"        # its own link: 176 ms RTT


def test_the_cli_offers_exactly_the_bridges_profiles():
    assert set(LINK_PROFILES) == set(NETWORK_PROFILES)


def test_a_profile_sets_every_emulated_link(tmp_path):
    nobody = f"ws://127.0.0.1:{free_port()}"            # the link stays down: no timing here
    with site_process(tmp_path, session=SESSION, site=1, device="sim", peers={2: nobody},
                      extra_args=["--emulate-links", "--link-profile", "bristol"]) as site:
        (link,) = site.get("/api/peers")
        expected_ms = NETWORK_PROFILES["bristol"].rtt_s * 1e3
        assert abs(link["emulated_rtt_ms"] - expected_ms) < 1e-6, link
        link_12 = load_session(SESSION).link(1, 2)
        session_rtt_ms = 1e3 * (link_12.channel_from(1).one_way_delay_s
                                + link_12.channel_from(2).one_way_delay_s)
        assert abs(expected_ms - session_rtt_ms) > 100.0      # so the profile is what shows


def _site_cli(tmp_path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cohaptic.cli", "site", "--session", SESSION,
                           "--site", "1", "--device", "sim", "--no-viewer", *args],
                          cwd=tmp_path, capture_output=True, text=True, timeout=60)


def test_a_profile_without_emulated_links_is_a_one_line_error(tmp_path):
    out = _site_cli(tmp_path, "--link-profile", "lan")
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "cohaptic site: error: --link-profile lan needs --emulate-links "
        "(the profile replaces the emulated links' delay and jitter)"], out.stderr


def test_an_unknown_profile_is_refused_by_name(tmp_path):
    out = _site_cli(tmp_path, "--emulate-links", "--link-profile", "mars")
    assert out.returncode == 2 and "invalid choice: 'mars'" in out.stderr, out.stderr


def test_a_measured_profile_file_sets_every_emulated_link(tmp_path):
    from cohaptic.netpath.profile import PathProfile, write_path_profile

    path = write_path_profile(tmp_path / "measured.toml", PathProfile("lab", 0.1862, 0.0004))
    nobody = f"ws://127.0.0.1:{free_port()}"
    with site_process(tmp_path, session=SESSION, site=1, device="sim", peers={2: nobody},
                      extra_args=["--emulate-links", "--link-profile", str(path)]) as site:
        (link,) = site.get("/api/peers")
        assert abs(link["emulated_rtt_ms"] - 186.2) < 1e-6, link
    (tmp_path / "broken.toml").write_text("[profile]\nrtt_s = -1\njitter_rms_s = 0\n")
    out = _site_cli(tmp_path, "--emulate-links", "--link-profile", "broken.toml")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "broken.toml" in out.stderr and "rtt_s" in out.stderr
