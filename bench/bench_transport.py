"""Both transports side by side on a kernel path: two sites in network namespaces, every
packet held 88 ms each way by the kernel-path delayer (176 ms round trip), kernel loss
0 / 2 / 5 / 10 % on arrival, sessions two-user-prediction and two-user-ff-prediction, the
simulated users' scenario cycle (push-together first) for ``--seconds`` each. Per run: the
age of the peer state the loop uses (the link's measured one-way delay plus how long the
held packet has been held, sampled at 10 Hz: p50 / p99 / max), the link's RTT and jitter,
the copy discrepancy (RMS, peak), stability (peak under half the sync guard's 100 mm),
re-synchronisations (guard trips), link closures (reconnects) and ``peer:range`` refusals.
Root, Linux, the netpath extra::

    sudo .venv/bin/python -m bench.bench_transport [--seconds 20]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from bench.common import percentiles, stop_processes, write_report
from cohaptic.engine.defaults import SYNC_GUARD_M
from cohaptic.netpath.namespaces import SiteNet, available, symmetric_delays

RTT_S = 0.176
API_PORT = 8000
PACKET_PERIOD_MS = 8.0
TOKEN = "bench-transport-token-0123456789"


def start_sites(net: SiteNet, session: str, transport: str, tmp: Path) -> list[subprocess.Popen]:
    token = tmp / "token"
    token.write_text(TOKEN + "\n")
    procs = []
    for site in (2, 1):
        argv = [sys.executable, "-m", "cohaptic.cli", "site", "--session", session, "--site", str(site),
                "--api-host", net.addr(site), "--api-port", str(API_PORT), "--device", "sim",
                "--no-viewer", "--token-file", str(token), "--kernel-links", "--transport", transport,
                "--realtime"]
        if site == 1:
            argv += ["--peer", f"2=ws://{net.addr(2)}:{API_PORT}"]
        log = open(tmp / f"site-{site}.log", "wb")
        procs.append(net.popen(site, argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                               env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True))
        log.close()
    return procs


def peer_row(client: httpx.Client, net: SiteNet, site: int) -> dict | None:
    other = 2 if site == 1 else 1
    rows = client.get(f"http://{net.addr(site)}:{API_PORT}/api/peers").json()
    return next((r for r in rows if r["site"] == other), None)


def counters(client: httpx.Client, net: SiteNet, site: int) -> dict[str, int]:
    m = client.get(f"http://{net.addr(site)}:{API_PORT}/api/metrics").json()
    row = peer_row(client, net, site) or {}
    return {"recoveries": int(m["sync"].get("recoveries", 0)),
            "peer_range": int(m["sync"].get("peer_range", 0)) + int(m["rejected"].get("peer:range", 0)),
            "connects": int(row.get("connects") or 0)}


def one_run(session: str, transport: str, loss: float, seconds: float, tmp: Path) -> dict[str, Any]:
    with SiteNet([1, 2], symmetric_delays({(1, 2): RTT_S}), loss=loss) as net:
        procs = start_sites(net, session, transport, tmp)
        client = httpx.Client(timeout=5.0)
        try:
            deadline = time.monotonic() + 120
            while True:
                if any(p.poll() is not None for p in procs):
                    logs = "\n".join((tmp / f"site-{s}.log").read_text()[-2000:] for s in (1, 2))
                    raise RuntimeError(f"a site exited:\n{logs}")
                try:
                    rows = [peer_row(client, net, s) for s in (1, 2)]
                    if all(r and r["connected"] and r["received"] >= 250 and
                           (transport == "ws" or r.get("transport") == "udp") for r in rows):
                        break
                except (httpx.HTTPError, ValueError):
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{session}/{transport}: the link did not come up")
                time.sleep(0.5)
            before = {s: counters(client, net, s) for s in (1, 2)}
            ages_ms: list[float] = []
            held_ms: list[float] = []
            gaps_m: list[float] = []
            one_way_ms = {s: RTT_S * 500 for s in (1, 2)}
            t_end = time.monotonic() + seconds
            next_peers = 0.0
            while time.monotonic() < t_end:
                now = time.monotonic()
                for s in (1, 2):
                    base = f"http://{net.addr(s)}:{API_PORT}"
                    try:
                        if now >= next_peers:
                            r = peer_row(client, net, s)
                            if r and r.get("one_way_delay_ms"):
                                one_way_ms[s] = r["one_way_delay_ms"]
                        st = client.get(f"{base}/api/state").json()
                        for p in st["peers"]:
                            if p["age_s"] >= 0:
                                ages_ms.append(one_way_ms[s] + p["age_s"] * 1e3)
                                held_ms.append(p["age_s"] * 1e3)
                        m = client.get(f"{base}/api/metrics").json()
                        gaps_m += m["sync"]["copy_discrepancy_m"].values()
                    except (httpx.HTTPError, ValueError, KeyError):
                        pass
                if now >= next_peers:
                    next_peers = now + 1.0
                time.sleep(0.1)
            after = {s: counters(client, net, s) for s in (1, 2)}
            rows = [peer_row(client, net, s) or {} for s in (1, 2)]
        finally:
            client.close()
            stop_processes(procs)
    delta = {k: sum(after[s][k] - before[s][k] for s in (1, 2)) for k in ("recoveries", "peer_range", "connects")}
    rms_mm = math.sqrt(statistics.fmean(g * g for g in gaps_m)) * 1e3 if gaps_m else float("nan")
    peak_mm = max(gaps_m) * 1e3 if gaps_m else float("nan")

    def mean(key: str) -> float | None:
        vals = [r[key] for r in rows if r.get(key) is not None]
        return statistics.fmean(vals) if vals else None

    return {
        "session": session, "transport": transport, "loss_asked": loss, "seconds": seconds,
        "transports_seen": [r.get("transport") for r in rows],
        "rtt_median_ms": mean("rtt_median_ms"), "jitter_ms": mean("jitter_ms"), "loss": mean("loss"),
        "one_way_delay_ms": mean("one_way_delay_ms"),
        "state_age_ms": percentiles(ages_ms) if ages_ms else None,
        "held_ms": percentiles(held_ms) if held_ms else None,
        "state_age_bound_ms": RTT_S * 500 + 2 * PACKET_PERIOD_MS,
        "rms_discrepancy_mm": rms_mm, "peak_discrepancy_mm": peak_mm,
        "stable": bool(peak_mm < SYNC_GUARD_M / 2 * 1e3 and delta["connects"] == 0),
        "recoveries": delta["recoveries"], "link_closures": delta["connects"],
        "peer_range": delta["peer_range"],
    }


def fmt(x: float | None, spec: str = ".1f") -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="measured time per run")
    ap.add_argument("--sessions", default="two-user-prediction,two-user-ff-prediction")
    ap.add_argument("--transports", default="udp,ws")
    ap.add_argument("--losses", default="0,0.02,0.05,0.10")
    args = ap.parse_args()
    why = available()
    if why:
        print(f"bench_transport: skipped: {why}")
        return 0
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for session in args.sessions.split(","):
            for transport in args.transports.split(","):
                for loss in (float(x) for x in args.losses.split(",")):
                    run_dir = Path(tmp) / f"{session}-{transport}-{loss:g}"
                    run_dir.mkdir()
                    t0 = time.monotonic()
                    try:
                        r = one_run(session, transport, loss, args.seconds, run_dir)
                    except RuntimeError as exc:
                        r = {"session": session, "transport": transport, "loss_asked": loss,
                             "error": str(exc)[-600:]}
                    r["wall_s"] = time.monotonic() - t0
                    rows.append(r)
                    print(f"bench_transport: {session} {transport} loss {loss:.0%}: "
                          f"{r.get('error') or 'done'} ({r['wall_s']:.0f} s)", flush=True)
    print()
    print("| session | transport | kernel loss | RTT median (ms) | jitter (ms) | state age p50 / p99 / max (ms) "
          "| stable | re-syncs | link closures | peer:range | RMS / peak discrepancy (mm) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['session']} | {r['transport']} | {r['loss_asked']:.0%} | run failed: "
                  f"{r['error'].splitlines()[0][:80]} |||||||")
            continue
        a = r["state_age_ms"] or {}
        print(f"| {r['session']} | {r['transport']} | {r['loss_asked']:.0%} | {fmt(r['rtt_median_ms'])} | "
              f"{fmt(r['jitter_ms'], '.2f')} | {fmt(a.get('p50'))} / {fmt(a.get('p99'))} / {fmt(a.get('max'))} | "
              f"{'yes' if r['stable'] else 'no'} | {r['recoveries']} | {r['link_closures']} | "
              f"{r['peer_range']} | {fmt(r['rms_discrepancy_mm'], '.2f')} / {fmt(r['peak_discrepancy_mm'])} |")
    write_report("transport", {"runs": rows, "rtt_s": RTT_S, "seconds": args.seconds})
    return 0


if __name__ == "__main__":
    sys.exit(main())
