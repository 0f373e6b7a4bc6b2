"""The compose demo, checked from the host through its published ports (docs/docker.md).

Run by ``docker/compose-test.sh`` once every container is healthy: each site answers on
127.0.0.1:800n; every link is connected and shaped (netem or the site's own emulation);
each link's measured round trip is the session's within ±(10 % + 3 ms); each haptic
loop runs at >= 990 Hz (the median of its own 1 s rate, Ch 3's 1 kHz) at nice -10 or
better (the container's CAP_SYS_NICE kept by the entrypoint, docs/site.md); and a scheme
changed live at one site reaches all of them (and back). Exit status 0 only if all hold.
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
from cohaptic.site.scheduling import LOOP_NICE

RTT_REL_TOL, RTT_ABS_TOL_MS = 0.10, 3.0
MIN_LOOP_HZ = 990.0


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
    args = ap.parse_args()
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
                                                "session_rtt_ms": want_ms, "tolerance_ms": tol_ms,
                                                "emulation": row["emulation"]}
                if row["emulation"] not in ("netem", "app"):
                    errors.append(f"link {i}->{j}: emulation {row['emulation']!r}, expected netem or app")
                if got_ms is None or abs(got_ms - want_ms) > tol_ms:
                    errors.append(f"link {i}->{j}: RTT {got_ms} ms (min {row['rtt_min_ms']}), "
                                  f"session {want_ms:.0f} ms ± {tol_ms:.1f} ms")
        return errors
    errors = retry(rtt_errors, args.settle_s)
    failures += errors
    for name, link in report["links"].items():
        print(f"compose-check: link {name}: RTT {link['rtt_median_ms']:6.1f} ms median, "
              f"{link['rtt_min_ms']:6.1f} min (session {link['session_rtt_ms']:.0f} ms "
              f"± {link['tolerance_ms']:.1f}), shaped by {link['emulation']}")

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
