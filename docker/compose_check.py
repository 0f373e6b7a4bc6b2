"""The compose demo, checked from the host through its published ports (docs/docker.md).

Run by ``docker/compose-test.sh`` once every container is healthy: each site answers on
127.0.0.1:800n; every link is connected and shaped (netem, the kernel-path delayer or the
site's own emulation: ``--expect-emulation``); each link's measured round trip is the
session's within ±(10 % + 3 ms); each haptic loop runs at >= 990 Hz (the median of its own
1 s rate, Ch 3's 1 kHz) at nice -10 or better (the container's CAP_SYS_NICE kept by the
entrypoint, docs/site.md); no packet was refused as ``peer:range``; the copy discrepancy
(RMS over one cycle of the simulated users' scenarios of every site's distance to each
peer's copy) is at most 1.5x a baseline run's (``--baseline-json``), or 1 mm above it;
and a scheme changed live at one site reaches all of them (and back). Exit status 0 only
if all hold.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import urllib.error
import urllib.request
from typing import Any, Callable

from cohaptic.engine import load_session
from cohaptic.engine.scenarios import DEFAULT_DURATION_S, SCENARIOS
from cohaptic.site.scheduling import LOOP_NICE

RTT_REL_TOL, RTT_ABS_TOL_MS = 0.10, 3.0
MIN_LOOP_HZ = 990.0
DISCREPANCY_RATIO = 1.5          # against the baseline run (delays in the application)
DISCREPANCY_FLOOR_MM = 1.0       # ... or this much above it: two runs of a 2 mm RMS differ
                                 # by their scenario phases alone
DISCREPANCY_HZ = 4.0


def get(port: int, path: str, timeout_s: float = 10.0) -> Any:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=timeout_s) as r:
        return json.load(r)


def put(port: int, path: str, body: dict, token: str) -> tuple[int, str]:
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", method="PUT",
                                 data=json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json",
                                          "Authorization": f"Bearer {token}"})
    try:
        with urllib.request.urlopen(req, timeout=60.0) as r:   # the stability check takes seconds
            return r.status, r.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode(errors="replace")


def wait_for(what: str, predicate: Callable[[], bool], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if predicate():
                return
        except (OSError, ValueError):
            pass                              # a site busy or restarting: ask again
        if time.monotonic() > deadline:
            raise SystemExit(f"compose-check: FAILED: {what} (after {timeout_s:g} s)")
        time.sleep(0.5)


def retry(check: Callable[[], list[str]], settle_s: float) -> list[str]:
    """``check()`` again until it finds nothing wrong or ``settle_s`` is over; the last
    findings."""
    deadline = time.monotonic() + settle_s
    while True:
        errors = check()
        if not errors or time.monotonic() > deadline:
            return errors
        time.sleep(1.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", default="three-user")
    ap.add_argument("--token-file", required=True)
    ap.add_argument("--api-port-base", type=int, default=8000, help="site n on BASE + n")
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the numbers here")
    ap.add_argument("--settle-s", type=float, default=60.0,
                    help="how long round trips and loop rates may take to meet their bounds")
    ap.add_argument("--expect-emulation", default="netem,kernel,app", metavar="LIST",
                    help="who may shape the links (comma-separated: netem, kernel, app)")
    ap.add_argument("--baseline-json", default=None, metavar="FILE",
                    help="another run's --json: the copy discrepancy may be at most "
                         f"{DISCREPANCY_RATIO:g}x its")
    args = ap.parse_args()
    expected = set(args.expect_emulation.split(","))
    session = load_session(args.session)
    token = open(args.token_file).readline().strip()
    port = {i: args.api_port_base + i for i in session.site_ids}
    failures: list[str] = []
    report: dict[str, Any] = {"links": {}, "loops_hz": {}}

    for i, p in port.items():
        health = get(p, "/api/health")
        if health.get("status") != "ok" or health.get("site") != i:
            failures.append(f"port {p}: health {health}, expected site {i}")

    # Every link up with enough echoes for a median RTT (125 Hz packets, RTT up to 0.2 s).
    def peers(i: int) -> dict[int, dict]:
        return {row["site"]: row for row in get(port[i], "/api/peers")}

    def settled() -> bool:
        return all(row["connected"] and row["received"] >= 500 and row["rtt_median_ms"] is not None
                   for i in port for row in peers(i).values())
    wait_for("every link connected and measured", settled, 90.0)

    # Round trips: the median of each link's last 125 echoes (1 s), until every link is
    # within tolerance or the settle time is over (a site still warming up, e.g. its
    # first analysis, stalls its event loop and inflates a median for a second or two).
    def rtt_errors() -> list[str]:
        errors = []
        for i in port:
            for j, row in sorted(peers(i).items()):
                want_ms = session.link(i, j).rtt_s * 1e3
                got_ms = row["rtt_median_ms"]
                tol_ms = RTT_REL_TOL * want_ms + RTT_ABS_TOL_MS
                report["links"][f"{i}->{j}"] = {"rtt_median_ms": got_ms, "rtt_min_ms": row["rtt_min_ms"],
                                                "jitter_ms": row.get("jitter_ms"),
                                                "session_rtt_ms": want_ms, "tolerance_ms": tol_ms,
                                                "emulation": row["emulation"],
                                                "transport": row.get("transport")}
                if row["emulation"] not in expected:
                    errors.append(f"link {i}->{j}: emulation {row['emulation']!r}, expected "
                                  f"{' or '.join(sorted(expected))}")
                if got_ms is None or abs(got_ms - want_ms) > tol_ms:
                    errors.append(f"link {i}->{j}: RTT {got_ms} ms (min {row['rtt_min_ms']}), "
                                  f"session {want_ms:.0f} ms ± {tol_ms:.1f} ms")
        return errors
    errors = retry(rtt_errors, args.settle_s)
    failures += errors
    for name, link in report["links"].items():
        print(f"compose-check: link {name}: RTT {link['rtt_median_ms']:6.1f} ms median, "
              f"{link['rtt_min_ms']:6.1f} min (session {link['session_rtt_ms']:.0f} ms "
              f"± {link['tolerance_ms']:.1f}), jitter {link['jitter_ms'] or 0:.1f} ms, shaped by "
              f"{link['emulation']}, transport {link['transport'] or 'ws'}")

    # Loops: the loop's own rate over its last second, sampled for 5 s; the median; again
    # until all are fast enough or the settle time is over.
    def loop_errors() -> list[str]:
        rates: dict[int, list[float]] = {i: [] for i in port}
        for _ in range(10):
            for i in port:
                rates[i].append(get(port[i], "/api/metrics")["loop"]["rate_hz"])
            time.sleep(0.5)
        errors = []
        for i, r in rates.items():
            nice = get(port[i], "/api/metrics")["loop"]["nice"]
            report["loops_hz"][str(i)] = {"median": statistics.median(r), "min": min(r),
                                          "nice": nice}
            if nice > LOOP_NICE:
                errors.append(f"site {i}: loop at nice {nice}, not {LOOP_NICE}: does the container "
                              "have cap_add: [SYS_NICE], kept by the entrypoint?")
            if statistics.median(r) < MIN_LOOP_HZ:
                errors.append(f"site {i}: loop at {statistics.median(r):.1f} Hz < {MIN_LOOP_HZ:g} Hz "
                              f"(samples {[round(x) for x in r]})")
        return errors
    failures += retry(loop_errors, args.settle_s)
    for i, hz in report["loops_hz"].items():
        print(f"compose-check: site {i}: loop {hz['median']:.1f} Hz (median over 5 s, min "
              f"{hz['min']:.1f}), nice {hz['nice']}")

    # The copies: every site's distance to each peer's last copy, sampled; and no packet
    # refused as out of the peers' limits (an honest peer's, delayed, is never).
    # Over one whole cycle of the simulated users' scenarios (each slot holds its move
    # there), so that two runs compare the same mix of pushing and standing off.
    cycle_s = sum(DEFAULT_DURATION_S[n] for n in SCENARIOS)
    samples: list[float] = []
    t_end = time.monotonic() + cycle_s
    while time.monotonic() < t_end:
        for i in port:
            try:
                samples += get(port[i], "/api/metrics")["sync"]["copy_discrepancy_m"].values()
            except (OSError, ValueError, KeyError):
                pass
        time.sleep(1.0 / DISCREPANCY_HZ)
    rms_mm = (statistics.fmean(x * x for x in samples) ** 0.5) * 1e3 if samples else float("nan")
    report["discrepancy_rms_mm"] = rms_mm
    refused = {}
    for i in port:
        m = get(port[i], "/api/metrics")
        refused[str(i)] = int(m["sync"].get("peer_range", 0)) + int(m["rejected"].get("peer:range", 0))
    report["peer_range"] = refused
    line = f"compose-check: copy discrepancy RMS {rms_mm:.2f} mm ({len(samples)} samples)"
    if args.baseline_json:
        base_mm = json.load(open(args.baseline_json))["discrepancy_rms_mm"]
        report["baseline_discrepancy_rms_mm"] = base_mm
        line += f", {rms_mm / base_mm:.2f}x the baseline's {base_mm:.2f} mm"
        if not rms_mm <= max(DISCREPANCY_RATIO * base_mm, base_mm + DISCREPANCY_FLOOR_MM):
            failures.append(f"copy discrepancy RMS {rms_mm:.2f} mm > {DISCREPANCY_RATIO:g} x the "
                            f"baseline's {base_mm:.2f} mm (and > it + {DISCREPANCY_FLOOR_MM:g} mm)")
    print(line + f"; peer:range refusals {refused}")
    if any(refused.values()):
        failures.append(f"packets refused as peer:range: {refused}")

    # A live scheme change at one site reaches every site; then back from another.
    ids = sorted(port)
    original = session.scheme
    other = "predictive" if original != "predictive" else "distributed"
    for via, scheme in ((ids[0], other), (ids[-1], original)):
        t0 = time.monotonic()
        code, text = put(port[via], "/api/session/scheme", {"scheme": scheme}, token)
        if code != 200:
            failures.append(f"PUT scheme {scheme} at site {via}: {code} {text[:200]}")
            break
        wait_for(f"scheme {scheme!r} (set at site {via}) on every site",
                 lambda: all(get(port[i], "/api/session")["session"]["scheme"] == scheme for i in ids),
                 20.0)
        dt = time.monotonic() - t0
        report.setdefault("scheme_changes", []).append({"via": via, "scheme": scheme, "s": dt})
        print(f"compose-check: scheme {scheme} set at site {via} reached all {len(ids)} sites in {dt:.1f} s")

    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    for msg in failures:
        print(f"compose-check: FAILED: {msg}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
