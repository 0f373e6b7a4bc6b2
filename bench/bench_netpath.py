"""The kernel-path delayer's accuracy: a 125 Hz UDP stream across two network namespaces,
each packet held D ms by ``cohaptic netpath delay`` (NFQUEUE), for D = 10 / 40 / 88 ms and
with 5 % kernel loss: one-way delay minus D (p50 / p99 / max), reordering, loss, and the
delayer's CPU per packet. Sender, receiver and delayer run SCHED_FIFO (the path, not the
scheduler, is measured). Root, Linux, the netpath extra::

    sudo .venv/bin/python -m bench.bench_netpath [--count 1000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.common import percentiles, write_report
from cohaptic.netpath.namespaces import SiteNet, available

PORT = 9000


def stream(net: SiteNet, out: Path, count: int) -> dict:
    rx = net.popen(2, [sys.executable, "-m", "cohaptic.netpath.stream", "recv", "--port", str(PORT),
                       "--idle-s", "1.5", "--out", str(out), "--realtime"], stdout=subprocess.PIPE, text=True)
    assert rx.stdout is not None and "listening" in rx.stdout.readline()
    net.popen(1, [sys.executable, "-m", "cohaptic.netpath.stream", "send", "--host", net.addr(2),
                  "--port", str(PORT), "--count", str(count), "--realtime"]).wait()
    rx.wait()
    return json.loads(out.read_text())


def one(delay_ms: float, loss: float, count: int, tmp: Path) -> dict:
    with SiteNet([1, 2], {(1, 2): delay_ms / 1e3}, loss=loss) as net:
        rec = stream(net, tmp / f"rx-{delay_ms:g}-{loss:g}.json", count)
    stats = net.delayer_stats()[1]
    q = stats["queues"]["2"]
    extra_ms = [d * 1e3 - delay_ms for d in rec["one_way_s"]]
    seq = rec["seq"]
    return {
        "delay_ms": delay_ms, "loss_asked": loss, "sent": count, "received": len(seq),
        "loss": 1.0 - len(seq) / count,
        "reordered": sum(1 for a, b in zip(seq, seq[1:]) if b < a),
        "one_way_minus_delay_ms": percentiles(extra_ms),
        "release_lateness_ms": stats["lateness_ms"],
        "cpu_us_per_packet": stats["cpu_s"] / max(1, q["received"]) * 1e6,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=1000, help="packets per run (125 Hz)")
    args = ap.parse_args()
    why = available()
    if why:
        print(f"bench_netpath: skipped: {why}")
        return 0
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for delay_ms, loss in ((10.0, 0.0), (40.0, 0.0), (88.0, 0.0), (88.0, 0.05)):
            rows.append(one(delay_ms, loss, args.count, Path(tmp)))
    print("| D (ms) | loss asked | loss | reordered | one-way − D p50 / p99 / max (ms) | "
          "release lateness p50 / p99 (ms) | delayer CPU/packet |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        e = r["one_way_minus_delay_ms"]
        print(f"| {r['delay_ms']:g} | {r['loss_asked']:.0%} | {r['loss']:.1%} | {r['reordered']} | "
              f"{e['p50']:.2f} / {e['p99']:.2f} / {e['max']:.2f} | "
              f"{r['release_lateness_ms']['p50']:.3f} / {r['release_lateness_ms']['p99']:.3f} | "
              f"{r['cpu_us_per_packet']:.0f} µs |")
    write_report("netpath", {"runs": rows, "count": args.count})
    return 0


if __name__ == "__main__":
    sys.exit(main())
