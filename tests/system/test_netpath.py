"""The kernel-path delay: a NFQUEUE delayer in network namespaces holds a UDP stream its
one-way delay, in order; kernel loss drops about the fraction asked; ``SiteNet`` leaves
nothing behind, even when the body fails or the run is killed; two sites over it measure
the delay as their link's round trip and show it as emulation ``kernel``."""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from cohaptic.netpath.namespaces import SiteNet, available, sweep, symmetric_delays
from site_helpers import TOKEN, wait_until

pytestmark = pytest.mark.skipif(available() is not None,
                                reason=f"kernel-path delay unavailable: {available()}")

PORT = 9000


def _stream(net: SiteNet, tmp: Path, *, count: int, src: int = 1, dst: int = 2) -> dict:
    """``count`` datagrams at 125 Hz from site src to site dst; the receiver's record."""
    out = tmp / f"rx-{net.tag}-{src}-{dst}.json"
    rx = net.popen(dst, [sys.executable, "-m", "cohaptic.netpath.stream", "recv", "--port",
                         str(PORT), "--idle-s", "1.5", "--out", str(out)],
                   stdout=subprocess.PIPE, text=True)
    try:
        assert rx.stdout is not None and "listening" in rx.stdout.readline()
        net.popen(src, [sys.executable, "-m", "cohaptic.netpath.stream", "send", "--host",
                        net.addr(dst), "--port", str(PORT), "--count", str(count)]).wait(60)
        rx.wait(60)
    finally:
        if rx.poll() is None:
            rx.kill()
            rx.wait(5)
    return json.loads(out.read_text())


def test_the_delayer_holds_each_packet_its_delay_in_order(tmp_path):
    delay_s = 0.030
    with SiteNet([1, 2], {(1, 2): delay_s}) as net:
        rec = _stream(net, tmp_path, count=250)
        back = _stream(net, tmp_path, count=100, src=2, dst=1)   # the other way: undelayed
    one_way_ms = [d * 1e3 for d in rec["one_way_s"]]
    assert len(one_way_ms) >= 245, len(one_way_ms)
    assert rec["seq"] == sorted(rec["seq"]), "the delayer reordered packets"
    assert abs(statistics.median(one_way_ms) - delay_s * 1e3) <= 5.0, statistics.median(one_way_ms)
    assert min(one_way_ms) >= delay_s * 1e3 - 0.5, min(one_way_ms)   # never released early
    assert statistics.median(back["one_way_s"]) * 1e3 < 10.0
    stats = net.delayer_stats()[1]["queues"]["2"]
    assert stats["received"] == stats["released"] >= len(one_way_ms)


def test_kernel_loss_drops_about_the_fraction_asked(tmp_path):
    with SiteNet([1, 2], {(1, 2): 0.005}, loss=0.2) as net:
        assert "statistic --mode random" in net.rules(1)
        rec = _stream(net, tmp_path, count=500)
    lost = 1.0 - len(rec["seq"]) / 500
    assert 0.1 <= lost <= 0.3, lost        # binomial sd 1.8 %: 5 sd either side


def test_sitenet_removes_everything_even_when_the_body_fails():
    net = SiteNet([1, 2, 3], symmetric_delays({(1, 2): 0.02, (1, 3): 0.02, (2, 3): 0.02}))
    with pytest.raises(RuntimeError, match="body failed"):
        with net:
            assert len(net.leftovers()) == 7          # 3 namespaces, 3 veth ends, 1 bridge
            pids = [p.pid for p in net.delayers.values()]
            raise RuntimeError("body failed")
    assert net.leftovers() == []
    for pid in pids:
        wait_until(lambda: not _alive(pid), timeout_s=10, what=f"delayer {pid} gone")


_KILLED_RUN = """
import os, signal, sys
from cohaptic.netpath.namespaces import SiteNet
net = SiteNet([1, 2], {(1, 2): 0.01, (2, 1): 0.01}).__enter__()
print(net.tag, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_sweep_removes_what_a_killed_run_left():
    proc = subprocess.run([sys.executable, "-c", _KILLED_RUN], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    tag = proc.stdout.split()[0]
    left = [n for n in _names() if tag in n]
    assert len(left) == 5, left                     # the dead run's namespaces, links, bridge
    gone = sweep()
    assert set(left) <= set(gone)
    assert [n for n in _names() if tag in n] == []


def _names() -> list[str]:
    ns = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    links = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True).stdout
    return ([ln.split(" ")[0] for ln in ns.splitlines()] +
            [ln.split(":")[1].strip().split("@")[0] for ln in links.splitlines() if ln.count(":") >= 2])


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_two_sites_over_the_kernel_delay_measure_it_as_their_round_trip(tmp_path):
    """2 x 40 ms in the kernel's path: the link's RTT is 80 ms, shown as emulation kernel."""
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    api_port = 8000
    transport = "udp" if _site_has_option("--transport") else "ws"
    with SiteNet([1, 2], symmetric_delays({(1, 2): 0.080})) as net:
        procs = []
        try:
            for site in (1, 2):
                argv = [sys.executable, "-m", "cohaptic.cli", "site", "--session",
                        "two-user-no-prediction", "--site", str(site), "--api-host", net.addr(site),
                        "--api-port", str(api_port), "--device", "sim", "--no-viewer",
                        "--token-file", str(token_file), "--kernel-links"]
                if transport == "udp":
                    argv += ["--transport", "udp"]
                if site == 1:
                    argv += ["--peer", f"2=ws://{net.addr(2)}:{api_port}"]
                log = open(tmp_path / f"site-{site}.log", "wb")
                procs.append(net.popen(site, argv, stdout=log, stderr=subprocess.STDOUT,
                                       env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                       start_new_session=True))
                log.close()
            client = httpx.Client(timeout=5.0)

            def row() -> dict | None:
                for p in procs:
                    assert p.poll() is None, _logs(tmp_path)
                try:
                    peers = client.get(f"http://{net.addr(1)}:{api_port}/api/peers").json()
                except httpx.HTTPError:
                    return None
                peers = peers.get("peers", peers) if isinstance(peers, dict) else peers
                r = next((p for p in peers if p["site"] == 2), None)
                return r if r and r["connected"] and (r["received"] or 0) >= 500 else None

            seen: list[dict] = []
            wait_until(lambda: bool((r := row()) and seen.append(r) is None), timeout_s=120,
                       what="site 1 hears site 2 over the kernel path", poll_s=0.5)
            assert seen[-1]["emulation"] == "kernel", seen[-1]

            def reflects_the_path() -> bool:
                # a site still warming up (imports, its first analysis) stalls its event
                # loop and inflates a median for a few seconds: ask again until it settles
                r = row()
                if r is None:
                    return False
                seen.append(r)
                ok = abs(r["rtt_min_ms"] - 80.0) <= 15.0
                if transport == "udp":
                    return ok and abs(r["rtt_median_ms"] - 80.0) <= 15.0
                # TCP adds delay of its own to a thin stream's median (docs/bridge.md)
                return ok and 80.0 - 15.0 <= r["rtt_median_ms"] <= 80.0 + 40.0

            deadline = time.monotonic() + 60
            while not reflects_the_path():
                assert time.monotonic() < deadline, seen[-1]
                time.sleep(0.5)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)


def _site_has_option(flag: str) -> bool:
    from cohaptic.cli import build_parser

    site = build_parser()._subparsers._group_actions[0].choices["site"]  # type: ignore[union-attr]
    return any(flag in a.option_strings for a in site._actions)


def _logs(tmp: Path) -> str:
    return "\n".join(p.read_text(errors="replace")[-3000:] for p in sorted(tmp.glob("site-*.log")))


def test_the_compose_entrypoint_delays_each_peer_in_the_kernel_path(tmp_path):
    """COHAPTIC_NETEM=kernel: the entrypoint starts the delayer, queues the packets to the
    peer, and tells the site (--kernel-links); a 60 ms link's packets take 30 ms one way."""
    entrypoint = Path(__file__).resolve().parents[2] / "docker" / "netem-entrypoint.sh"
    argv_file = tmp_path / "argv"
    with SiteNet([1, 2]) as net:
        fake_site = tmp_path / "fake-site"
        fake_site.write_text(
            "#!/bin/sh\n"
            f'echo "$@" > {argv_file}\n'
            f"exec {sys.executable} -m cohaptic.netpath.stream send --host {net.addr(2)} "
            f"--port {PORT} --count 150\n")
        fake_site.chmod(0o755)
        out = tmp_path / "rx.json"
        rx = net.popen(2, [sys.executable, "-m", "cohaptic.netpath.stream", "recv", "--port",
                           str(PORT), "--idle-s", "1.5", "--out", str(out)],
                       stdout=subprocess.PIPE, text=True)
        assert rx.stdout is not None and "listening" in rx.stdout.readline()
        env = dict(os.environ, COHAPTIC_NETEM="kernel", COHAPTIC_LINK_1_2_RTT_S="0.060",
                   PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
        ep = net.popen(1, ["bash", str(entrypoint), str(fake_site), "site", "--site", "1",
                           "--peer", f"2=ws://{net.addr(2)}:8000"],
                       env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        said, _ = ep.communicate(timeout=90)
        rx.wait(60)
        assert ep.returncode == 0, said
        assert "kernel-path delay 30 ms" in said, said
        assert "NFQUEUE --queue-num 2" in net.rules(1)
    assert argv_file.read_text().split()[-1] == "--kernel-links"
    one_way_ms = [d * 1e3 for d in json.loads(out.read_text())["one_way_s"]]
    assert len(one_way_ms) >= 145
    assert abs(statistics.median(one_way_ms) - 30.0) <= 5.0, statistics.median(one_way_ms)
