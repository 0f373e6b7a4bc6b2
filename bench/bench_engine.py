"""Engine speed: both engines in one run, their ratio, the site step and a seeded batch.

Targets: fast engine ≥ 100× real time for three sites and ≥ 30× for eight; 100 three-site
12 s runs (jitter and loss drawn per run) in ≤ 60 s; one reference site step with two
live peers ≤ 50 µs. Run: ``.venv/bin/python -m bench.bench_engine``. Factors are medians
of repeated runs in CPU time of this process (``process_time``: other load on the shared
machine does not count), with the wall-clock factor and the load average beside them;
the speed-up is the ratio of the two engines measured in the same run, which is what a
noisy machine leaves comparable. Fast-engine times include everything a caller pays per
run (building the sites, drawing the packet fates, the metrics), not the one-off compile.
"""

from __future__ import annotations

import os
import statistics
import time

from bench.common import write_report
from cohaptic.engine import load_session
from cohaptic.engine.fast import run_batch, run_scenario as fast_run
from cohaptic.engine.fast.meshes import mesh_session
from cohaptic.engine.scenarios import make_behaviours
from cohaptic.engine.session import Session
from cohaptic.engine.simulator import Simulator, run_scenario as reference_run


def site_step_cost_us(repeats: int = 5, ticks: int = 4000) -> dict[str, float]:
    """Median µs per SiteVE.step() of site 1 of three-user (two live peers), timed inside a
    running simulation so that its links carry packets (a silent link costs less)."""
    session = load_session("three-user")
    sim = Simulator(session, make_behaviours("push-together", session))
    sim.run(1.0, record=False)                 # a realistic state: in contact, packets flowing
    site = sim.sites[1]
    step = site.step
    spent = [0.0]

    def timed_step():
        t0 = time.perf_counter()
        out = step()
        spent[0] += time.perf_counter() - t0
        return out

    site.step = timed_step                     # the simulator calls the instance attribute
    samples = []
    for _ in range(repeats):
        spent[0] = 0.0
        for _ in range(ticks):
            sim.step()
        samples.append(spent[0] / ticks * 1e6)
    return {"median_us": statistics.median(samples), "min_us": min(samples)}


def engine_speed(session: Session, engine: str, duration_s: float, repeats: int) -> dict[str, float]:
    """Real-time factors (CPU and wall clock) of push-together on ``engine``."""
    cpu, wall = [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        if engine == "fast":
            r, note = fast_run(session, "push-together", duration_s=duration_s)
            if note:
                raise RuntimeError(f"the fast engine did not run: {note}")
        else:
            r = reference_run(session, "push-together", duration_s=duration_s)
        cpu.append(r.sim_seconds / (time.process_time() - c0))
        wall.append(r.sim_seconds / (time.perf_counter() - w0))
    return {"median_realtime_factor": statistics.median(cpu), "max_realtime_factor": max(cpu),
            "median_wall_clock_factor": statistics.median(wall), "sim_seconds": duration_s,
            "repeats": repeats}


def batch_speed(runs: int = 100, duration_s: float = 12.0) -> dict[str, float]:
    """``runs`` seeded three-site runs with 10 ms jitter and 5 % bursty loss."""
    session = load_session("three-user").with_channel(jitter_s=0.01, loss=0.05,
                                                      loss_model="gilbert")
    c0, w0 = time.process_time(), time.perf_counter()
    results, note = run_batch(session, "push-together", seeds=list(range(runs)),
                              duration_s=duration_s)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return {"runs": runs, "sim_seconds_each": duration_s, "cpu_s": cpu, "wall_s": wall,
            "stable_runs": sum(r.metrics.stable for r in results), "note": note}


def compile_seconds() -> float:
    """The first fast call of this process: numba compiles, or loads its on-disk cache."""
    t0 = time.perf_counter()
    fast_run(load_session("three-user"), "push-together", duration_s=0.05)
    return time.perf_counter() - t0


def main() -> int:
    load_start = os.getloadavg()[0]
    first_call = compile_seconds()
    step = site_step_cost_us()
    sizes = {"three_sites": load_session("three-user"), "eight_sites": mesh_session(8)}
    speeds: dict[str, dict[str, dict[str, float]]] = {}
    for name, session in sizes.items():
        ref_s = 6.0 if name == "three_sites" else 3.0
        speeds[name] = {"reference": engine_speed(session, "reference", ref_s, 3),
                        "fast": engine_speed(session, "fast", 12.0, 5)}
        f, r = speeds[name]["fast"], speeds[name]["reference"]
        speeds[name]["speed_up"] = f["median_realtime_factor"] / r["median_realtime_factor"]
    batch = batch_speed()
    load_end = os.getloadavg()[0]
    print(f"load average (1 min): {load_start:.2f} at start, {load_end:.2f} at end, "
          f"on {os.cpu_count()} cores")
    print(f"fast engine first call (compile or cache load): {first_call:.2f} s")
    print(f"reference site step, two peers: median {step['median_us']:.1f} us "
          f"(min {step['min_us']:.1f}); target <= 50 us")
    targets = {"three_sites": 100.0, "eight_sites": 30.0}
    for name, sp in speeds.items():
        f, r = sp["fast"], sp["reference"]
        print(f"{name.replace('_', ' ')}: fast {f['median_realtime_factor']:.0f}x real time "
              f"(wall clock {f['median_wall_clock_factor']:.0f}x; target >= {targets[name]:.0f}x), "
              f"reference {r['median_realtime_factor']:.1f}x (wall {r['median_wall_clock_factor']:.1f}x): "
              f"speed-up {sp['speed_up']:.0f}x")
    print(f"batch: {batch['runs']} three-site {batch['sim_seconds_each']:.0f} s runs (jitter, loss) "
          f"in {batch['wall_s']:.1f} s wall, {batch['cpu_s']:.1f} s CPU; target <= 60 s"
          + (f"; note: {batch['note']}" if batch["note"] else ""))
    write_report("engine", {
        "load_average_1min": {"start": load_start, "end": load_end},
        "fast_first_call_s": first_call,
        "site_step_two_peers_us": step,
        "simulators": speeds,
        "batch": batch,
        "targets": {"site_step_us": 50, "fast_three_sites_realtime": 100,
                    "fast_eight_sites_realtime": 30, "batch_100_runs_s": 60},
        "meets": {"site_step": step["median_us"] <= 50,
                  "fast_three_sites": speeds["three_sites"]["fast"]["median_realtime_factor"] >= 100,
                  "fast_eight_sites": speeds["eight_sites"]["fast"]["median_realtime_factor"] >= 30,
                  "batch": batch["wall_s"] <= 60},
    })
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
