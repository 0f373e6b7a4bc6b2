"""Shared helpers of the benchmarks: timing summaries and the JSON report."""

from __future__ import annotations

import json
import platform
import signal
import subprocess
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def percentiles(samples: Sequence[float], qs: Sequence[float] = (50, 99, 99.9)) -> dict[str, float]:
    """``{"p50": ..., "p99": ..., "max": ...}`` of ``samples`` (same unit as the samples)."""
    a = np.asarray(samples, dtype=float)
    out = {f"p{q:g}": float(np.percentile(a, q)) for q in qs}
    out["max"] = float(a.max()) if a.size else float("nan")
    out["n"] = int(a.size)
    return out


def write_report(topic: str, results: dict[str, Any]) -> Path:
    """Write ``bench/results/<topic>.json`` with machine facts and print where it went."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / f"{topic}.json"
    doc = {
        "topic": topic,
        "when_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "results": results,
    }
    path.write_text(json.dumps(doc, indent=2, sort_keys=True))
    print(f"report: {path}")
    return path


def stop_processes(procs: Sequence[subprocess.Popen], grace_s: float = 20.0) -> None:
    """SIGTERM every process still running, then wait for each (SIGKILL past ``grace_s``)."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
