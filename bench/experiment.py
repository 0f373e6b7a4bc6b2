"""The thesis's experiment (Ch 7.1.5, Figs 7.4/7.5) redone on this machine through a mirror.

Every step is a ``cohaptic`` command, as ``docs/experiment.md`` gives them for real hosts:

1. ``cohaptic mirror --delay-ms 45`` stands in for a far mirror (45 ms each way: 90 ms
   to it, about 180 ms between two sites through it, as McMaster-Orange County);
2. ``cohaptic probe --through-mirror --out probe.toml`` measures the path;
3. ``cohaptic simulate --link-profile probe.toml`` predicts the trial on that path;
4. two ``cohaptic site`` processes (``--device sim``, ``--transport udp``, ``--via``);
5. one trial recorded at both sites (``POST /api/recording/start`` with a trial at
   site 1, stopped from site 2), during the simulated users' push-together;
6. ``cohaptic report`` aligns the two recordings and draws the figures.

``.venv/bin/python -m bench.experiment [--session two-user-no-prediction] [--seconds 8]
[--out out/experiment] [--figures docs/img]`` (``--figures``: copy the report's PNGs
there as ``experiment-*.png``); the summary is printed and written to
``OUT/experiment.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from bench.common import stop_processes

PY = sys.executable
SCENARIO_PUSH = 0          # push-together, the first of the simulated users' scenarios


def _port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args: str, **kw: Any) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "cohaptic.cli", *args], capture_output=True, text=True,
                          check=False, **kw)


def _wait(pred: Any, timeout_s: float, what: str, poll_s: float = 0.25) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if pred():
                return
        except (httpx.HTTPError, KeyError, IndexError, TypeError):
            pass
        if time.monotonic() > deadline:
            raise SystemExit(f"experiment: {what}")
        time.sleep(poll_s)


def run(args: argparse.Namespace) -> dict[str, Any]:
    out = Path(args.out).resolve()
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / "session.token").write_text("experiment-session-token-0123\n")
    (out / "mirror.token").write_text("experiment-mirror-token-0123\n")
    mport, status = _port(socket.SOCK_DGRAM), _port()
    procs: list[subprocess.Popen] = []

    def spawn(name: str, *cli: str) -> subprocess.Popen:
        log = (out / f"{name}.log").open("wb")
        p = subprocess.Popen([PY, "-m", "cohaptic.cli", *cli], cwd=out, stdout=log,
                             stderr=subprocess.STDOUT, start_new_session=True,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
        procs.append(p)
        return p

    try:
        spawn("mirror", "mirror", "--listen", f"127.0.0.1:{mport}", "--token-file",
              "mirror.token", "--status-port", str(status), "--delay-ms", str(args.delay_ms))
        mirror = f"udp://127.0.0.1:{mport}"
        _wait(lambda: httpx.get(f"http://127.0.0.1:{status}/", timeout=2).status_code == 200,
              60, "the mirror did not start")
        probe = _cli("probe", mirror, "--token-file", str(out / "mirror.token"), "--seconds",
                     str(args.probe_s), "--through-mirror", "--out", str(out / "probe.toml"))
        print(probe.stdout, end="")
        if probe.returncode != 0:
            raise SystemExit(f"experiment: the probe failed: {probe.stderr}")
        sim = _cli("simulate", "--session", args.session, "--scenario", "push-together",
                   "--link-profile", str(out / "probe.toml"), "--json")
        predicted = json.loads(sim.stdout) if sim.returncode == 0 else {"error": sim.stderr}

        api = {1: _port(), 2: _port()}
        for site, peer in ((2, 1), (1, 2)):
            cli = ["site", "--session", args.session, "--site", str(site), "--device", "sim",
                   "--no-viewer", "--token-file", "session.token", "--api-port", str(api[site]),
                   "--transport", "udp", "--udp-port", str(_port(socket.SOCK_DGRAM)),
                   "--via", f"{peer}={mirror}", "--mirror-token-file", "mirror.token"]
            if site == 1:
                cli += ["--peer", f"2=ws://127.0.0.1:{api[2]}"]
            spawn(f"site{site}", *cli)
        clients = {s: httpx.Client(base_url=f"http://127.0.0.1:{p}", timeout=10,
                                   headers={"Authorization": "Bearer experiment-session-token-0123"})
                   for s, p in api.items()}
        _wait(lambda: all(c.get("/api/peers").json()[0]["transport"] == "udp"
                          and c.get("/api/peers").json()[0]["rtt_median_ms"]
                          for c in clients.values()), 300, "the sites did not link via the mirror")
        time.sleep(args.settle_s)         # the RTT window fills with the mirror's path

        def pushing() -> bool:
            st = clients[1].get("/api/state").json()
            return st["device"]["sim_scenario"] == SCENARIO_PUSH and st["contact"]
        _wait(pushing, 120, "the simulated users never pushed together")
        r = clients[1].post("/api/recording/start", json={"trial": "experiment"})
        r.raise_for_status()
        time.sleep(args.seconds)
        peers = {s: c.get("/api/peers").json()[0] for s, c in clients.items()}
        r = clients[2].post("/api/recording/stop")
        r.raise_for_status()
        _wait(lambda: all((c.get("/api/recording").json()["last"] or {}).get("trial")
                          == "experiment" for c in clients.values()), 30,
              "a site did not write its recording")
        mirror_status = httpx.get(f"http://127.0.0.1:{status}/", timeout=5).json()
        lost = {s: (c.get("/api/recording").json()["last"] or {}).get("lost_rows")
                for s, c in clients.items()}
    finally:
        stop_processes(list(reversed(procs)))
    report = _cli("report", str(out / "out" / "recordings"), "--out", str(out / "report"),
                  "--title", f"{args.session} through a {args.delay_ms:g} ms mirror")
    print(report.stdout, end="")
    if report.returncode != 0:
        raise SystemExit(f"experiment: the report failed: {report.stderr}")
    summary = json.loads((out / "report" / "summary.json").read_text())
    result = {
        "session": args.session, "mirror_delay_ms_per_leg": args.delay_ms,
        "probe": (out / "probe.toml").read_text(),
        "site_rtt_median_ms": {s: p["rtt_median_ms"] for s, p in peers.items()},
        "site_jitter_ms": {s: p["jitter_ms"] for s, p in peers.items()},
        "mirror": {"links": mirror_status["links"], "dropped": mirror_status["dropped"]},
        "lost_rows": lost,
        "measured": {"rms_discrepancy_mm": summary["rms_discrepancy_m"] * 1e3,
                     "peak_discrepancy_mm": summary["peak_discrepancy_m"] * 1e3,
                     "rms_user_force_n": {s: v["rms_user_force_n"]
                                          for s, v in summary["per_site"].items()}},
        "simulated": {k: predicted.get(k) for k in ("rtt_ms", "rms_discrepancy_m",
                                                    "peak_discrepancy_m", "rms_user_force_n",
                                                    "stable")},
    }
    (out / "experiment.json").write_text(json.dumps(result, indent=2) + "\n")
    if args.figures:
        fig_dir = Path(args.figures)
        fig_dir.mkdir(parents=True, exist_ok=True)
        for name in ("positions", "forces", "discrepancy"):
            shutil.copy(out / "report" / f"{name}.png", fig_dir / f"experiment-{name}.png")
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--session", default="two-user-no-prediction")
    p.add_argument("--delay-ms", type=float, default=45.0, help="the mirror's delay per leg")
    p.add_argument("--probe-s", type=float, default=5.0)
    p.add_argument("--settle-s", type=float, default=5.0)
    p.add_argument("--seconds", type=float, default=8.0,
                   help="the trial's length (push-together acts 10 s after its contact)")
    p.add_argument("--out", default="out/experiment")
    p.add_argument("--figures", default=None, metavar="DIR")
    args = p.parse_args(argv)
    result = run(args)
    print(json.dumps({k: v for k, v in result.items() if k != "probe"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
