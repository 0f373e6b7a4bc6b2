"""The site's priority ladder under the normal scheduler, read from /proc of a real site:
the haptic loop at nice LOOP_NICE, the main process (bridge and API, every thread of it)
at MAIN_NICE, the viewer at +5 and the analysis worker at 0: nothing but the loop and
the main process (and its idle shared-memory resource tracker) below 0, so neither the viewer nor the analysis ever outranks them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from cohaptic.site.scheduling import LOOP_NICE, LOOP_SLICE_S, MAIN_NICE
from cohaptic.viewer.process import VIEWER_NICE
from site_helpers import site_process, wait_until

pytestmark = [pytest.mark.timeout(240),
              pytest.mark.skipif(os.geteuid() != 0, reason="negative nice needs CAP_SYS_NICE")]


def _thread_nices(pid: int) -> set[int]:
    """The nice value of every thread of ``pid`` (field 19 of /proc/PID/task/TID/stat)."""
    nices = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:               # the thread ended meanwhile
            continue
        nices.add(int(stat[stat.rindex(")") + 2:].split()[16]))
    return nices


def test_loop_main_viewer_and_worker_each_on_their_rung(tmp_path):
    with site_process(tmp_path, session="two-user-prediction", site=1, device="sim",
                      viewer=True) as site:
        wait_until(lambda: "analysis ready" in site.log(), 120, f"no analysis:\n{site.log()}")
        m = site.get("/api/metrics")
        loop_pid, viewer_pid = m["loop"]["loop_pid"], m["viewer"]["pid"]
        assert m["loop"]["nice"] == LOOP_NICE
        assert _thread_nices(loop_pid) == {LOOP_NICE}
        assert _thread_nices(site.proc.pid) == {MAIN_NICE}
        assert _thread_nices(viewer_pid) == {VIEWER_NICE}
        children = psutil.Process(site.proc.pid).children()
        workers = [p.pid for p in children if p.pid not in (loop_pid, viewer_pid)
                   and "resource_tracker" not in " ".join(p.cmdline())]
        assert workers, "no analysis worker"
        for pid in workers:
            assert min(_thread_nices(pid)) >= 0, pid
        for p in children:            # and multiprocessing's shared-memory bookkeeper (idle)
            if p.pid != loop_pid:
                assert min(_thread_nices(p.pid)) >= MAIN_NICE, p.cmdline()


_PRIORITISE = """
import os, sys
from cohaptic.site.scheduling import prioritise_loop
lines = []
prioritise_loop(False, lines.append)
sched = open("/proc/self/sched").read()
slice_ns = [l.split(":")[1].strip() for l in sched.splitlines() if l.startswith("se.slice")]
print(os.getpriority(os.PRIO_PROCESS, 0), slice_ns[0] if slice_ns else "-", repr(lines))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux scheduling")
def test_a_loop_process_takes_its_rung_of_the_priority_ladder():
    """In a fresh process (not this one): nice LOOP_NICE where permitted, else a clear
    log line; and, on a kernel with EEVDF custom slices, the 0.1 ms slice."""
    out = subprocess.run([sys.executable, "-c", _PRIORITISE], capture_output=True, text=True,
                         check=True, timeout=60).stdout.split(maxsplit=2)
    nice, slice_ns, log = int(out[0]), out[1], out[2]
    if os.geteuid() == 0:
        assert nice == LOOP_NICE and log.strip() == "[]"
    else:
        assert nice >= 0 and f"nice {LOOP_NICE} refused" in log
    release = tuple(int(x) for x in os.uname().release.split("-")[0].split(".")[:2])
    if slice_ns != "-" and release >= (6, 12):
        assert int(slice_ns) == round(LOOP_SLICE_S * 1e9)
