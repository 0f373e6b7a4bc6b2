"""Who delays a site's links, as ``/api/peers`` reports it, with real sites.

The compose entrypoint's fallback gives a site each link's round trip (``--link-rtt``);
two linked sites must then *measure* that round trip, not the session's, and say that
they emulate it (``"app"``). A site told that the kernel shapes its links says
``"netem"``; a site told nothing, null. Bad flags are one clear line and exit 2.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from cohaptic.engine import load_session
from site_helpers import free_port, site_process, wait_until

SESSION = "two-user-prediction"
RTT_S = 0.050          # far from the session's own round trip
assert abs(load_session(SESSION).link(1, 2).rtt_s - RTT_S) > 0.05


def test_two_sites_measure_the_round_trip_given_per_link(tmp_path):
    p2 = free_port()
    with site_process(tmp_path, session=SESSION, site=2, api_port=p2,
                      extra_args=("--emulate-links", "--link-rtt", f"1={RTT_S}")) as s2, \
         site_process(tmp_path, session=SESSION, site=1, peers={2: f"ws://127.0.0.1:{p2}"},
                      extra_args=("--emulate-links", "--link-rtt", f"2={RTT_S}")) as s1:
        def row(s):
            (r,) = s.get("/api/peers")
            return r
        wait_until(lambda: all(row(s)["received"] >= 250 and row(s)["rtt_median_ms"] is not None
                               for s in (s1, s2)), 40.0, "both ends measuring the link")
        for s in (s1, s2):
            r = row(s)
            assert r["emulation"] == "app" and r["emulator"]["released"] > 0
            assert r["emulated_rtt_ms"] == pytest.approx(RTT_S * 1e3)
            # Causality bounds the median from below; a loaded machine adds, never removes.
            assert RTT_S * 1e3 - 5.0 <= r["rtt_median_ms"] <= RTT_S * 1e3 + 40.0, r


@pytest.mark.parametrize("flags, emulation", [(("--netem-links",), "netem"), ((), None)])
def test_the_site_says_who_shapes_its_links(tmp_path, flags, emulation):
    with site_process(tmp_path, session=SESSION, site=1, extra_args=flags) as s:
        (r,) = s.get("/api/peers")
        assert r["emulation"] == emulation and r["emulator"] is None


@pytest.mark.parametrize("flags, words", [
    (["--link-rtt", "2=0.1"], "need --emulate-links"),
    (["--emulate-links", "--link-rtt", "3=0.1"], "not a peer of site 1"),
    (["--emulate-links", "--link-rtt", "2=fast"], "not a number of seconds"),
    (["--emulate-links", "--netem-links"], "exclude each other"),
])
def test_bad_link_flags_are_one_clear_line(tmp_path, flags, words):
    token = tmp_path / "token"
    token.write_text("t0ken\n")
    result = subprocess.run([sys.executable, "-m", "cohaptic.cli", "site", "--session", SESSION,
                             "--site", "1", "--no-viewer", "--token-file", str(token),
                             "--api-port", str(free_port()), *flags],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    (line,) = [ln for ln in result.stderr.splitlines() if "error" in ln]
    assert words in line
