"""The viewer in a process of its own, against a real ``cohaptic site``.

A wire-protocol viewer client (:mod:`viewer_wire`, what a browser sends and receives)
drives the viewer process. It must be a child process that draws the loop's snapshot
(the avatar it draws is where the loop's HIP is, after the hand was dragged through the
viewer process), while the main process never loads viser's or scipy's code; a scheme
chosen in the viewer must reach the haptic loop and a refused one must not; and the main
process's event loop must not stall under live changes (its lag probe against the same
probe in this test process, under the same machine load).
"""

from __future__ import annotations

import asyncio
import os
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from cohaptic.site.api.lag_probe import LagProbe
from site_helpers import (TOKEN, free_port, linked_site_1, pid_alive, site_process, start_site,
                          wait_until)
from viewer_wire import WireViewerClient

pytestmark = pytest.mark.timeout(240)

HIP_SETTLED_M = 2e-5     # two reads of a HIP at rest differ by less (the viewer's dead-band: 1e-5)


def _maps(pid: int, fragment: str) -> bool:
    """Whether ``fragment`` is in a path the process has mapped (its loaded C code)."""
    return fragment in Path(f"/proc/{pid}/maps").read_text()


def _viewer(site) -> dict:
    return site.get("/api/metrics")["viewer"]


def _unlocked(site, client: WireViewerClient) -> None:
    client.wait_for("Scheme")
    if client.find("Token") is not None:           # the viewer's lock: unlock this tab
        client.set_value(client.find("Token"), TOKEN)
        client.click("Unlock")
        wait_until(lambda: _viewer(site).get("access", {}).get("unlocked_clients", 0) >= 1,
                   30, "the viewer tab did not unlock")


def test_the_viewer_is_a_process_of_its_own_that_draws_the_loops_snapshot(tmp_path):
    vport = free_port()
    with site_process(tmp_path, session="two-user-prediction", site=1, device="ws",
                      viewer=True, extra_args=["--viewer-port", str(vport)]) as site:
        v = _viewer(site)
        assert v["process"] == "running" and v["pid"] != site.proc.pid
        assert psutil.Process(v["pid"]).ppid() == site.proc.pid
        # viser's C code (msgspec) is loaded by the viewer process only, scipy's by the
        # analysis worker only: the main process carries the API and the bridge
        children = [p.pid for p in psutil.Process(site.proc.pid).children()]
        assert _maps(v["pid"], "/msgspec/") and not _maps(site.proc.pid, "/msgspec/")
        wait_until(lambda: any(_maps(c, "/site-packages/scipy/") for c in children
                               if psutil.pid_exists(c)), 120, "no analysis worker with scipy")
        assert not _maps(site.proc.pid, "/site-packages/scipy/")
        with WireViewerClient(vport) as client:
            _unlocked(site, client)
            target = (0.04, -0.045, 0.0)             # clear of the box and the wall

            def at_target() -> bool:
                hip = site.get("/api/state")["hip_pos"]
                return bool(np.linalg.norm(np.subtract(hip, target)) < 1e-3)

            # the hand goes viewer process -> main process -> loop: the loop's HIP goes there
            # (drag again if the first came before the gizmo's handler was attached)
            for _ in range(10):
                client.drag("/browser_hand", target)
                deadline = time.monotonic() + 3.0
                while not at_target() and time.monotonic() < deadline:
                    time.sleep(0.1)
                if at_target():
                    break
            assert at_target(), "the browser hand did not move the loop's HIP"
            assert site.get("/api/state")["device"]["browser_hand"] is True
            # and what the viewer draws is the loop's snapshot: the avatar where the HIP is.
            # The HIP is still moving (the arm settles, later drag messages), so each poll
            # re-reads it: settled (the same on two reads) and the last avatar drawn there
            settled: dict[str, np.ndarray] = {}

            def drawn_at_settled_hip() -> bool:
                before = np.asarray(site.get("/api/state")["hip_pos"])
                track = client.track("/avatars/site1")
                hip_now = np.asarray(site.get("/api/state")["hip_pos"])
                settled["hip"] = hip_now
                if not track or np.linalg.norm(hip_now - before) > HIP_SETTLED_M:
                    return False
                return bool(np.linalg.norm(np.subtract(track[-1][1], hip_now)) < 2e-4)

            wait_until(drawn_at_settled_hip, 60,
                       f"the avatar drawn is not at the settled HIP (last read {settled})")
            hip = settled["hip"]
            track = client.track("/avatars/site1")
            start = np.asarray(track[0][1])
            assert np.linalg.norm(start - hip) > 5e-3  # it was drawn moving there ...
            between = [p for _, p in track[1:-1]
                       if 1e-4 < np.linalg.norm(np.subtract(p, hip)) < np.linalg.norm(start - hip)]
            assert len(between) >= 2                 # ... frame by frame, not in one jump
        report: dict = {}

        def reads_the_live_loop() -> bool:
            """The viewer's report (once a second, late on a loaded machine) shows it
            reading snapshots, recent frames of the live loop."""
            report.update(_viewer(site))
            ticks = site.get("/api/metrics")["loop"]["ticks"]
            last = report.get("last_tick")
            return (report.get("snapshot_reads", 0) > 50 and last is not None
                    and 0 <= ticks - last < 3000)

        wait_until(reads_the_live_loop, 60, f"the viewer does not read the live loop: {report}")
        assert report["errors"] == 0 and report["hand_posts"] >= 1


def test_a_scheme_chosen_in_the_viewer_process_reaches_the_loop(tmp_path):
    vport = free_port()
    with linked_site_1(tmp_path, viewer=True, extra_args=["--viewer-port", str(vport)]) as site:
        assert site.get("/api/state")["scheme"] == "predictive"
        with WireViewerClient(vport) as client:
            _unlocked(site, client)
            client.set_value("Scheme", "centralized")       # refused: the box changes owner
            time.sleep(1.0)
            assert site.get("/api/session")["session"]["scheme"] == "predictive"
            client.set_value("Scheme", "ff-predictive")
            wait_until(lambda: site.get("/api/state")["scheme"] == "ff-predictive", 60,
                       "the scheme chosen in the viewer did not reach the loop")
            assert site.get("/api/session")["session"]["scheme"] == "ff-predictive"
            assert _viewer(site)["requests"] == 2
        assert "session applied (scheme ff-predictive" in site.log()


class _ReferenceProbe:
    """The site's lag probe on an idle event loop in this process: the machine's share."""

    def __init__(self) -> None:
        self.probe = LagProbe()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)

    def __enter__(self) -> LagProbe:
        self._thread.start()
        self._loop.call_soon_threadsafe(self.probe.start, self._loop)
        return self.probe

    def __exit__(self, *exc: object) -> None:
        self._loop.call_soon_threadsafe(self.probe.stop)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)


def test_no_event_loop_stall_at_start_or_under_live_changes(tmp_path):
    """scipy is never in the main process (an import there held its GIL for 50-650 ms,
    again and again); from the start on, no lag the main process spent working (its own
    CPU, :class:`LagProbe`'s ``busy``) over 50 ms; and, generous for a loaded machine,
    the worst lag of the last 2000 probe samples (10 s, the live changes) under 150 ms or
    four times this process's worst over its own last 2000 (a lag spent waiting for a
    core is the machine's, and this process waits too)."""
    with _ReferenceProbe() as reference, linked_site_1(tmp_path, viewer=True) as site:
        wait_until(lambda: "analysis ready" in site.log(), 120, f"no analysis:\n{site.log()}")
        wait_until(lambda: site.get("/api/metrics")["event_loop"]["samples"] > 2100, 90,
                   "the lag probe did not run")                # the start is out of the window
        changes = [("scheme", {"scheme": "ff-predictive"}), ("scheme", {"scheme": "predictive"}),
                   ("gains", {"site": 1, "peer": 2, "copy_stiffness_n_per_m": 5000.0}),   # 409
                   ("gains", {"site": 1, "local_damping_n_s_per_m": 21.0})]
        codes = [site.put(f"/api/session/{what}", body).status_code for what, body in changes]
        assert codes == [200, 200, 409, 200]
        lag = site.get("/api/metrics")["event_loop"]
        ref_window_ms = max(reference.window) * 1e3
        assert not _maps(site.proc.pid, "/site-packages/scipy/")
    bound_ms = max(150.0, 4.0 * ref_window_ms)
    report = (f"site: last 10 s worst lag {lag['lag_max_ms']:.0f} ms (this process "
              f"{ref_window_ms:.0f} ms); since start {lag['max_since_start_ms']:.0f} ms at "
              f"{lag['max_at_s']:.1f} s, of it the process's own work {lag['busy_max_ms']:.0f} ms "
              f"(this process's worst: {reference.max_s * 1e3:.0f} ms)")
    print(report)
    assert lag["lag_max_ms"] < bound_ms, report
    assert lag["busy_max_ms"] < 50.0, report


def test_realtime_bridge_raises_the_main_process_only(tmp_path):
    """``--realtime-bridge``: the main process (bridge + API) and its threads under
    SCHED_FIFO, below the loop's priority; the viewer process and the analysis worker
    back under the normal policy (a spawned child inherits its parent's)."""
    with site_process(tmp_path, session="two-user-prediction", site=1, device="sim",
                      viewer=True, extra_args=["--realtime", "--realtime-bridge"]) as site:
        if "SCHED_FIFO refused" in site.log():
            pytest.skip("this machine refuses SCHED_FIFO")
        wait_until(lambda: "analysis ready" in site.log(), 120, f"no analysis:\n{site.log()}")
        m = site.get("/api/metrics")
        assert m["event_loop"]["sched_fifo"] is True
        main = site.proc.pid
        assert os.sched_getscheduler(main) == os.SCHED_FIFO
        assert os.sched_getparam(main).sched_priority < os.sched_getparam(
            m["loop"]["loop_pid"]).sched_priority                 # the loop always wins
        others = [p.pid for p in psutil.Process(main).children()
                  if p.pid != m["loop"]["loop_pid"]]
        assert m["viewer"]["pid"] in others
        worker = [p for p in others if _maps(p, "/site-packages/scipy/")]
        assert worker, "no analysis worker"
        for pid in (m["viewer"]["pid"], *worker):
            assert os.sched_getscheduler(pid) == os.SCHED_OTHER, pid


def test_malformed_viewer_messages_are_counted_and_lose_nothing():
    """The main process's end of the viewer socket: garbage and malformed requests are
    counted (``viewer:bad_message``, ``viewer:browser_hand``, the runtime's own
    ``api:browser_hand`` for non-finite or far positions), never raised; a good request
    after them is still answered."""
    import socket as socket_

    from cohaptic.engine import load_session
    from cohaptic.site.runtime import SiteRuntime
    from cohaptic.viewer.process import ViewerProcess
    from cohaptic.viewer.remote import decode, encode

    runtime = SiteRuntime(load_session("two-user-prediction"), 1, device="sim")   # not started
    vp = ViewerProcess(runtime, port=0, session_control=None, token=TOKEN)
    mine, theirs = socket_.socketpair(socket_.AF_UNIX, socket_.SOCK_SEQPACKET)
    mine.setblocking(False)
    vp._sock = mine

    async def scenario() -> dict:
        vp._loop = asyncio.get_running_loop()
        vp._loop.add_reader(mine.fileno(), vp._on_readable)
        for raw in (b"\xff not json", b"[1, 2]", b'{"op": 5}', b'{"op": "format_disk"}'):
            theirs.send(raw)
        for pos in ("x", [1, 2], [float("nan"), 0.0, 0.0], [5.0, 0.0, 0.0]):
            theirs.send(encode({"op": "hand", "position_m": pos}))
        theirs.send(encode({"op": "session", "id": 7, "fingerprint": "stale"}))
        reply = await asyncio.wait_for(vp._loop.sock_recv(theirs, 1 << 20), 10.0)
        vp._loop.remove_reader(mine.fileno())
        return decode(reply)

    theirs.setblocking(False)
    reply = asyncio.run(scenario())
    assert reply["id"] == 7 and reply["session"]["name"] == "two-user-prediction"
    assert reply["fingerprint"] == runtime.session.fingerprint()
    assert runtime.rejected["viewer:bad_message"] == 4          # not JSON, a list, 5, unknown
    assert runtime.rejected["viewer:browser_hand"] == 2         # "x", two numbers
    assert runtime.rejected["api:browser_hand"] == 2            # NaN, 5 m away
    mine.close()
    theirs.close()


def test_every_child_follows_a_killed_site(tmp_path):
    """``kill -9`` of the site's main process: the loop, the viewer process and the
    analysis worker all leave with it (none is orphaned holding a port or scipy)."""
    import signal

    site = start_site(tmp_path, session="two-user-prediction", site=1, device="sim",
                      viewer=True)
    try:
        wait_until(lambda: "analysis ready" in site.log(), 120, f"no analysis:\n{site.log()}")
        kids = [p.pid for p in psutil.Process(site.proc.pid).children()]
        m = site.get("/api/metrics")
        assert {m["loop"]["loop_pid"], m["viewer"]["pid"]} <= set(kids)
        assert any(_maps(k, "/site-packages/scipy/") for k in kids)
    finally:
        site.stop(sig=signal.SIGKILL)
    wait_until(lambda: not any(pid_alive(k) for k in kids), 20,
               f"orphans left: {[k for k in kids if pid_alive(k)]}")
