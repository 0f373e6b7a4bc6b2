"""Cost of the loop's IPC per tick: declared messages and the derived snapshot layout.

The loop encodes a device force and publishes its snapshot every tick, and decodes every
inbound message, so these must stay a small part of the 1 ms period. Each is timed in
CPU time (median of repeats) next to a hand-written ``struct`` of the same fields, in
the same run (the ratio is what a noisy shared machine leaves comparable; it prices the
generic codec). Target: one tick's IPC (force out, a sample in, the snapshot publish)
≤ 20 µs, 2 % of the control period.
Run: ``.venv/bin/python -m bench.bench_ipc``.
"""

from __future__ import annotations

import statistics
import struct
import time
from typing import Callable

from bench.common import write_report
from cohaptic.engine import load_session
from cohaptic.engine.scenarios import make_behaviours
from cohaptic.engine.simulator import Simulator
from cohaptic.site import ipc

_FORCE = struct.Struct("<Bqd3d")
_SAMPLE = struct.Struct("<Bqd3d?3dd")


def _cost_us(fn: Callable[[], object], n: int = 20000, repeats: int = 7) -> float:
    runs = []
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        runs.append((time.process_time() - t0) / n * 1e6)
    return statistics.median(runs)


def main() -> int:
    session = load_session("three-user")
    sim = Simulator(session, make_behaviours("push-together", session))
    sim.run(1.0, record=False)                      # in contact, packets flowing
    site = sim.sites[1]
    layout = ipc.SnapshotLayout(1, session.peers(1))
    block = ipc.SeqlockBlock(layout.size)
    stats = [0.0] * len(ipc.STAT_NAMES)
    f = (1.0, -2.0, 0.5)
    sample = ipc.encode(ipc.DeviceSample(7, 0.5, (0.01, 0.02, 0.0), None, 123.0))
    raw_sample = _SAMPLE.pack(ord("S"), 7, 0.5, 0.01, 0.02, 0.0, False, 0.0, 0.0, 0.0, 123.0)
    try:
        r = {
            "encode_force_us": _cost_us(lambda: ipc.encode(ipc.DeviceForce(7, 0.5, f))),
            "encode_force_struct_us": _cost_us(lambda: _FORCE.pack(ord("F"), 7, 0.5, *f)),
            "decode_sample_us": _cost_us(lambda: ipc.decode(sample)),
            "decode_sample_struct_us": _cost_us(lambda: _SAMPLE.unpack_from(raw_sample)),
            "snapshot_values_us": _cost_us(lambda: layout.values(site, stats)),
            "snapshot_publish_us": _cost_us(
                lambda: block.write(layout.struct.pack_into, *layout.values(site, stats))),
            "snapshot_decode_us": _cost_us(lambda: layout.decode(block.read())),
        }
    finally:
        block.close()
    r["tick_ipc_us"] = r["encode_force_us"] + r["decode_sample_us"] + r["snapshot_publish_us"]
    r["messages_vs_struct"] = ((r["encode_force_us"] + r["decode_sample_us"])
                               / (r["encode_force_struct_us"] + r["decode_sample_struct_us"]))
    for k, v in r.items():
        print(f"  {k:28s} {v:8.2f}")
    ok = r["tick_ipc_us"] <= 20.0
    print(f"  target (tick IPC <= 20 us): {'met' if r['tick_ipc_us'] <= 20.0 else 'MISSED'}")
    write_report("ipc", {**r, "targets_met": ok})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
