"""Benchmark: the world alone, in one process and without Zenoh: sensing and physics per tick for N vehicles.

Each tick is what a lockstep world does between publishing and waiting: ``sense()`` (every camera's
detections of every other MAV and obstacle, with noise) and ``advance()`` (17 physics substeps, contacts),
with a hover setpoint for every vehicle. Prints µs per tick and µs per vehicle-step (median over
``--ticks`` ticks after a warm-up) for each N, and the growth of the per-vehicle cost from the smallest to
the largest N (issue 11's goal: at most 1.5x from 10 to 1 000), in two layouts:

- ``block``: the sim1 layout (a cubic block at 0.5 m) scaled to N. The block grows denser than a camera's
  range (3.4 m) is wide, so each MAV sees more neighbours as N grows (7 at 10, 282 at 1 000): the sensor's
  output itself grows ~40x, and the table also prints µs per detection.
- ``clusters``: N/10 copies of sim1's 10-MAV block, each out of the others' camera range — every MAV's
  neighbourhood is the same at every N, so the growth is the world's own overhead (candidate search,
  batching, physics).

    .venv/bin/python bench/world_scaling.py [--vehicles 10 100 1000] [--ticks 30] [--layout block clusters]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from lockstep_rtf import cpu_model, cpu_times, steal_percent  # noqa: E402

from mavswarm.scenario import load  # noqa: E402
from mavswarm.world.autopilot import AutopilotState  # noqa: E402
from mavswarm.world.sim import WorldSim  # noqa: E402
from mavswarm.world.vehicle import VehicleState  # noqa: E402


def clusters(n: int) -> np.ndarray:
    """(n, 3) start positions: copies of sim1's 10-MAV block on a square grid, 12 m apart (out of range)."""
    block = load("sim1").with_overrides(agents=10).start_positions()
    k = -(-n // 10)
    side = int(np.ceil(np.sqrt(k)))
    offsets = [np.array([12.0 * (c % side), 12.0 * (c // side), 0.0]) for c in range(k)]
    return np.concatenate([block + o for o in offsets])[:n]


def world(n: int, layout: str) -> WorldSim:
    w = WorldSim(load("sim1").with_overrides(agents=n))
    if layout == "clusters":
        x = clusters(n)
        w.local_origin = x.copy()
        w.vs = VehicleState.hover(x, w.local_yaw, w.vp)
        w.ap = AutopilotState.at(w.vs, w.local_yaw)
    return w


def per_tick(n: int, ticks: int, layout: str) -> tuple[float, float, float, float]:
    """Median µs per tick of sense(), of advance(), and of both; mean detections per MAV."""
    w = world(n, layout)
    zero = np.zeros(3)
    sense, adv, both, seen = [], [], [], []
    for k in range(ticks + 3):
        t0 = time.perf_counter()
        frames = w.sense()
        t1 = time.perf_counter()
        seen.append(sum(len(f.neighbours_body) for f in frames) / n)
        for i in range(n):
            w.set_setpoint(i, zero)
        t2 = time.perf_counter()
        w.advance()
        t3 = time.perf_counter()
        if k >= 3:  # warm-up: compiled kernels loaded, caches hot
            sense.append((t1 - t0) * 1e6)
            adv.append((t3 - t2) * 1e6)
            both.append((t1 - t0 + t3 - t2) * 1e6)
    return statistics.median(sense), statistics.median(adv), statistics.median(both), statistics.mean(seen)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", type=int, nargs="+", default=[10, 100, 1000])
    ap.add_argument("--ticks", type=int, default=30)
    ap.add_argument("--layout", nargs="+", choices=("block", "clusters"), default=["block", "clusters"])
    a = ap.parse_args()
    print(f"# world alone (no Zenoh), median of {a.ticks} ticks, {cpu_model()}")
    print("| layout | vehicles | detections per MAV | sense [µs/tick] | physics [µs/tick] | both [µs/tick] "
          "| per vehicle-step [µs] | per detection [µs] | host steal [%] |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    growth = []
    for layout in a.layout:
        per = {}
        for n in a.vehicles:
            before = cpu_times()
            s, p, b, seen = per_tick(n, a.ticks, layout)
            per[n] = b / n
            print(f"| {layout} | {n} | {seen:.1f} | {s:.0f} | {p:.0f} | {b:.0f} | {b / n:.1f} | {s / max(seen * n, 1):.2f} "
                  f"| {steal_percent(before, cpu_times()):.1f} |", flush=True)
        lo, hi = min(a.vehicles), max(a.vehicles)
        growth.append(f"{layout} {per[hi] / per[lo]:.2f}x")
    print(f"\nper-vehicle cost growth {min(a.vehicles)} -> {max(a.vehicles)}: {', '.join(growth)} (goal <= 1.5x)")


if __name__ == "__main__":
    main()
