"""A long recording on a real site: rows, rows lost, memory growth, and the stop's stall.

Starts one ``cohaptic site`` (two-user-prediction site 1, ``--device sim``, no viewer) in a
temporary folder, measures its main process's resident memory for a few seconds without a
recording, then records for ``--seconds`` (sampling the memory every second) and stops.
It reports the rows written and lost (the stop's answer), the main process's memory growth
while recording (MB/min, a least-squares slope; target: flat, since rows stream to disk),
the file's growth (MB/min), how long the stop request took, and the event loop's stall
around the stop: the lag probe's worst in its 10 s window just before the stop and just
after it (``/api/metrics`` ``event_loop``; target ≤ 20 ms), with the probe's count of
stalls over 20 ms before and after.

``.venv/bin/python -m bench.bench_recording [--seconds 120]``; the JSON goes to
``bench/results/recording.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

from .common import write_report

TOKEN = "bench-recording-token-0123456789"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _call(port: int, method: str, path: str, body: Any = None) -> tuple[int, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", data=data, method=method,
                                 headers={"Authorization": f"Bearer {TOKEN}",
                                          "Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"null")


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _slope_per_min(ts: list[float], ys: list[float]) -> float:
    if len(ts) < 3:
        return float("nan")
    return float(np.polyfit(np.asarray(ts), np.asarray(ys), 1)[0] * 60.0)


def run(seconds: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-recording-") as tmp:
        port = _free_port()
        token = Path(tmp) / "token"
        token.write_text(TOKEN + "\n")
        proc = subprocess.Popen(
            [sys.executable, "-m", "cohaptic.cli", "site", "--session", "two-user-prediction",
             "--site", "1", "--api-port", str(port), "--device", "sim", "--no-viewer",
             "--token-file", str(token)],
            cwd=tmp, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    if _call(port, "GET", "/api/health")[0] == 200:
                        break
                except OSError:
                    pass
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise SystemExit("the site did not start")
                time.sleep(0.2)
            time.sleep(5.0)                               # imports and the first snapshots
            idle = []
            for _ in range(5):
                idle.append(_rss_mb(proc.pid))
                time.sleep(1.0)
            status, started = _call(port, "POST", "/api/recording/start", {"name": "bench.csv"})
            assert status == 200, started
            path = Path(started["path"])
            t0 = time.monotonic()
            ts, rss, size = [], [], []
            while (t := time.monotonic() - t0) < seconds:
                ts.append(t)
                rss.append(_rss_mb(proc.pid))
                size.append(path.stat().st_size / 1e6 if path.exists() else 0.0)
                time.sleep(1.0)
            before = _call(port, "GET", "/api/metrics")[1]["event_loop"]
            t_stop = time.perf_counter()
            status, stopped = _call(port, "POST", "/api/recording/stop")
            stop_ms = (time.perf_counter() - t_stop) * 1e3
            time.sleep(1.0)
            after = _call(port, "GET", "/api/metrics")[1]["event_loop"]
            # the memory slope skips the first seconds (the writer's queue filling once)
            skip = min(5, len(ts) // 3)
            return {
                "seconds": seconds, "stop_status": status, "rows": stopped.get("rows"),
                "lost_rows": stopped.get("lost_rows"),
                "file_mb": path.stat().st_size / 1e6,
                "file_mb_per_min": _slope_per_min(ts, size),
                "rss_idle_mb": float(np.median(idle)), "rss_start_mb": rss[0], "rss_end_mb": rss[-1],
                "rss_growth_mb_per_min": _slope_per_min(ts[skip:], rss[skip:]),
                "stop_request_ms": stop_ms,
                "loop_lag_max_ms_window_before_stop": before.get("lag_max_ms"),
                "loop_lag_max_ms_window_with_stop": after.get("lag_max_ms"),
                "stalls_over_20ms_before_stop": before.get("stalls_over_20ms"),
                "stalls_over_20ms_after_stop": after.get("stalls_over_20ms"),
                "load_average": os.getloadavg()[0],
            }
        finally:
            proc.terminate()
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0, help="how long to record (s)")
    args = ap.parse_args(argv)
    if not 2.0 <= args.seconds <= 3600.0:
        ap.error(f"--seconds must be in [2, 3600], got {args.seconds:g}")
    out = run(args.seconds)
    print(f"rows {out['rows']}, lost {out['lost_rows']}, file {out['file_mb']:.1f} MB "
          f"({out['file_mb_per_min']:.2f} MB/min); main process memory "
          f"{out['rss_start_mb']:.1f} -> {out['rss_end_mb']:.1f} MB "
          f"({out['rss_growth_mb_per_min']:+.2f} MB/min)")
    print(f"stop: HTTP {out['stop_status']} in {out['stop_request_ms']:.1f} ms; event-loop lag max "
          f"{out['loop_lag_max_ms_window_with_stop']:.1f} ms in the 10 s with the stop "
          f"({out['loop_lag_max_ms_window_before_stop']:.1f} ms in the 10 s before); stalls "
          f"> 20 ms {out['stalls_over_20ms_before_stop']} -> {out['stalls_over_20ms_after_stop']}"
          f" (load {out['load_average']:.1f})")
    write_report("recording", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
