"""Three-site mesh under load: loop lateness, CPU per site, bridge latency over emulation.

Starts the three sites of ``cohaptic demo`` (three-user session, ``--emulate-links``,
``--device sim``) on free loopback ports, attaches a websocket client to each site's
viewer when the viewer is installed, and sends 100 API requests/s (state, peers,
metrics, round robin over the sites) for ``--seconds`` (20 s). It reports:

- loop lateness: p50/p99/p99.9/max of each 1-s window the loop publishes (the median
  window and the worst), and the share of ticks more than 1 ms late over the run (from
  the loop's own counters); targets p99 ≤ 0.5 ms, ≤ 1 % of ticks > 1 ms late;
- CPU per site (site process + its loop process, psutil); target ≤ 30 % of a core;
- bridge latency added over the emulated delay, per link: measured RTT − emulated RTT
  (sampled ``rtt_last_ms`` at 10 Hz), and half of it as the per-direction figure; targets
  p50 ≤ 0.5 ms, p99 ≤ 3 ms;
- API latency of the 100 req/s load.

``.venv/bin/python -m bench.bench_mesh [--seconds 20]``; the JSON goes to
``bench/results/mesh.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import psutil

from bench.common import percentiles, write_report
from server.commands.demo import ProcessGroupSupervisor, free_port_block, site_commands

IDS = (1, 2, 3)
API_RATE_HZ = 100.0


async def _wait_ready(client: httpx.AsyncClient, urls: list[str], timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            peers = [(await client.get(u + "/api/peers", timeout=2.0)).json() for u in urls]
            if all(p["connected"] and p["rtt_median_ms"] is not None for ps in peers for p in ps):
                return
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        await asyncio.sleep(0.5)
    raise RuntimeError("the mesh did not come up")


async def _viewer_client(port: int, stop: asyncio.Event, counts: dict[int, int]) -> None:
    import viser
    import websockets

    try:
        async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None,
                                      subprotocols=[f"viser-v{viser.__version__}"]) as ws:
            while not stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 0.5)
                    counts[port] = counts.get(port, 0) + 1
                except asyncio.TimeoutError:
                    pass
    except Exception as exc:      # the viewer is optional; say what happened
        counts[port] = -1
        print(f"viewer client on {port}: {type(exc).__name__}: {exc}")


async def _api_load(client: httpx.AsyncClient, urls: list[str], stop: asyncio.Event,
                    latencies_ms: list[float], errors: list[str]) -> None:
    paths = ("/api/state", "/api/peers", "/api/metrics")
    k = 0
    t_next = time.monotonic()

    async def one(url: str) -> None:
        t0 = time.perf_counter()
        try:
            r = await client.get(url, timeout=5.0)
            r.raise_for_status()
            latencies_ms.append((time.perf_counter() - t0) * 1e3)
        except httpx.HTTPError as exc:
            errors.append(type(exc).__name__)

    pending: set[asyncio.Task[None]] = set()
    while not stop.is_set():
        url = urls[k % len(urls)] + paths[(k // len(urls)) % len(paths)]
        task = asyncio.create_task(one(url))
        pending.add(task)
        task.add_done_callback(pending.discard)
        k += 1
        t_next += 1.0 / API_RATE_HZ
        await asyncio.sleep(max(0.0, t_next - time.monotonic()))
    await asyncio.gather(*pending, return_exceptions=True)


async def _sample(client: httpx.AsyncClient, urls: list[str], stop: asyncio.Event,
                  added_ms: dict[str, list[float]], windows: dict[int, list[dict]]) -> None:
    k = 0
    while not stop.is_set():
        for i, u in zip(IDS, urls):
            try:
                for p in (await client.get(u + "/api/peers", timeout=2.0)).json():
                    if p["rtt_last_ms"] is not None and p["emulated_rtt_ms"] is not None:
                        added_ms[f"{i}->{p['site']}"].append(p["rtt_last_ms"] - p["emulated_rtt_ms"])
                if k % 10 == 0:
                    windows[i].append((await client.get(u + "/api/metrics", timeout=2.0)).json()["loop"])
            except (httpx.HTTPError, ValueError, KeyError):
                pass
        k += 1
        await asyncio.sleep(0.1)


def _cpu_seconds(pid: int) -> float:
    try:
        proc = psutil.Process(pid)
        procs = [proc] + proc.children(recursive=True)
    except psutil.Error:
        return 0.0
    total = 0.0
    for p in procs:
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except psutil.Error:
            pass
    return total


async def _run(seconds: float) -> dict[str, Any]:
    viewer = importlib.util.find_spec("server.viewer") is not None
    api_base = free_port_block()
    viewer_base = free_port_block() if viewer else None
    workdir = Path(tempfile.mkdtemp(prefix="cohaptic-bench-mesh-"))
    token_file = workdir / "token"
    token_file.write_text("bench-mesh-token-0123456789\n")
    sites = site_commands(token_file, api_base, viewer_base)
    sup = ProcessGroupSupervisor()
    procs = [sup.spawn(f"site {s.site_id}", s.argv, workdir / f"site{s.site_id}.log") for s in sites]
    urls = [s.api_url for s in sites]
    try:
        async with httpx.AsyncClient(limits=httpx.Limits(max_connections=64)) as client:
            await _wait_ready(client, urls)
            await asyncio.sleep(3.0)           # let the horizons and RTT medians settle
            start_loop = [(await client.get(u + "/api/metrics")).json()["loop"] for u in urls]
            cpu0 = [_cpu_seconds(p.pid) for p in procs]
            t0 = time.monotonic()
            stop = asyncio.Event()
            api_ms: list[float] = []
            api_errors: list[str] = []
            added: dict[str, list[float]] = {f"{i}->{j}": [] for i in IDS for j in IDS if i != j}
            windows: dict[int, list[dict]] = {i: [] for i in IDS}
            viewer_msgs: dict[int, int] = {}
            tasks = [asyncio.create_task(_api_load(client, urls, stop, api_ms, api_errors)),
                     asyncio.create_task(_sample(client, urls, stop, added, windows))]
            if viewer:
                tasks += [asyncio.create_task(_viewer_client(s.viewer_port, stop, viewer_msgs))
                          for s in sites if s.viewer_port is not None]
            await asyncio.sleep(seconds)
            stop.set()
            await asyncio.gather(*tasks, return_exceptions=True)
            wall = time.monotonic() - t0
            cpu1 = [_cpu_seconds(p.pid) for p in procs]
            end_loop = [(await client.get(u + "/api/metrics")).json()["loop"] for u in urls]
            peers_end = [(await client.get(u + "/api/peers")).json() for u in urls]
    finally:
        sup.stop()
    return _summarise(seconds, wall, viewer, viewer_msgs, start_loop, end_loop, windows,
                      cpu0, cpu1, added, api_ms, api_errors, peers_end)


def _summarise(seconds, wall, viewer, viewer_msgs, start_loop, end_loop, windows, cpu0, cpu1,
               added, api_ms, api_errors, peers_end) -> dict[str, Any]:
    sites: dict[str, Any] = {}
    for k, i in enumerate(IDS):
        t0, t1 = start_loop[k]["total"], end_loop[k]["total"]
        ticks = end_loop[k]["ticks"] - start_loop[k]["ticks"]
        late = t1["late_ticks"] - t0["late_ticks"]
        w = windows[i]

        def col(key: str) -> list[float]:
            return [x[key] for x in w if key in x]

        sites[str(i)] = {
            "ticks": ticks, "rate_hz": ticks / wall,
            "share_late_over_1ms": late / ticks if ticks else None,
            "lateness_window_median_ms": {q: statistics.median(col(f"lateness_{q}_ms"))
                                          for q in ("p50", "p99", "p999")} if w else None,
            "lateness_window_worst_ms": {q: max(col(f"lateness_{q}_ms"))
                                         for q in ("p50", "p99", "p999", "max")} if w else None,
            "cpu_percent_of_a_core": 100.0 * (cpu1[k] - cpu0[k]) / wall,
            "realtime": end_loop[k].get("realtime"),
            "resyncs": end_loop[k].get("resyncs", 0) - start_loop[k].get("resyncs", 0),
        }
    links = {}
    for name, xs in added.items():
        if xs:
            links[name] = {"added_rtt_ms": percentiles(xs),
                           "added_one_way_ms": percentiles([x / 2 for x in xs])}
    all_added = [x for xs in added.values() for x in xs]
    return {
        "seconds": seconds, "wall_s": wall, "load_average": os.getloadavg(),
        "cpus": os.cpu_count(), "viewer_clients": viewer, "viewer_messages": viewer_msgs,
        "sites": sites, "links": links,
        "bridge_added_rtt_ms": percentiles(all_added) if all_added else None,
        "bridge_added_one_way_ms": percentiles([x / 2 for x in all_added]) if all_added else None,
        "api": {"requests": len(api_ms) + len(api_errors), "errors": len(api_errors),
                "rate_hz": (len(api_ms) + len(api_errors)) / wall,
                "latency_ms": percentiles(api_ms) if api_ms else None},
        "peers_at_end": peers_end,
    }


def _print(r: dict[str, Any]) -> None:
    print(f"load average {r['load_average'][0]:.2f} on {r['cpus']} cores; "
          f"viewer clients: {r['viewer_clients']}; API {r['api']['rate_hz']:.0f} req/s, "
          f"{r['api']['errors']} errors")
    for i, s in r["sites"].items():
        med, worst = s["lateness_window_median_ms"] or {}, s["lateness_window_worst_ms"] or {}
        print(f"site {i}: {s['rate_hz']:.1f} Hz, lateness (median 1-s window) p50 "
              f"{med.get('p50', float('nan')):.3f} p99 {med.get('p99', float('nan')):.3f} "
              f"p99.9 {med.get('p999', float('nan')):.3f} ms, worst window max "
              f"{worst.get('max', float('nan')):.2f} ms; > 1 ms late "
              f"{100 * (s['share_late_over_1ms'] or 0):.2f} % of ticks; "
              f"CPU {s['cpu_percent_of_a_core']:.1f} % of a core")
    for name, l in r["links"].items():
        a = l["added_rtt_ms"]
        print(f"link {name}: RTT over emulated p50 {a['p50']:.2f} ms, p99 {a['p99']:.2f} ms "
              f"(n={a['n']})")
    if r["bridge_added_one_way_ms"]:
        a = r["bridge_added_one_way_ms"]
        print(f"bridge added latency per direction: p50 {a['p50']:.2f} ms, p99 {a['p99']:.2f} ms "
              "(targets 0.5 / 3 ms)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args(argv)
    results = asyncio.run(_run(args.seconds))
    _print(results)
    write_report("mesh", results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
