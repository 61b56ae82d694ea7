"""Benchmark: the world alone, in one process and without Zenoh: sensing and physics per tick for N vehicles.

Each tick is what a lockstep world does between publishing and waiting: ``sense()`` (every camera's
detections of every other MAV and obstacle, with noise) and ``advance()`` (17 physics substeps, contacts),
with a hover setpoint for every vehicle. Prints µs per tick and µs per vehicle-step (median over
``--ticks`` ticks after a warm-up) for each N, and the growth of the per-vehicle cost from the smallest to
the largest N (issue 11's goal: at most 1.5x from 10 to 1 000). The swarm is the sim1 layout (a cubic block
at 0.5 m) scaled to N.

    .venv/bin/python bench/world_scaling.py [--vehicles 10 100 1000] [--ticks 30]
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
from world.sim import WorldSim  # noqa: E402


def per_tick(n: int, ticks: int) -> tuple[float, float, float]:
    """Median µs per tick of sense(), of advance(), and of both."""
    w = WorldSim(load("sim1").with_overrides(agents=n))
    zero = np.zeros(3)
    sense, adv, both = [], [], []
    for k in range(ticks + 3):
        t0 = time.perf_counter()
        w.sense()
        t1 = time.perf_counter()
        for i in range(n):
            w.set_setpoint(i, zero)
        t2 = time.perf_counter()
        w.advance()
        t3 = time.perf_counter()
        if k >= 3:  # warm-up: compiled kernels loaded, caches hot
            sense.append((t1 - t0) * 1e6)
            adv.append((t3 - t2) * 1e6)
            both.append((t1 - t0 + t3 - t2) * 1e6)
    return statistics.median(sense), statistics.median(adv), statistics.median(both)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", type=int, nargs="+", default=[10, 100, 1000])
    ap.add_argument("--ticks", type=int, default=30)
    a = ap.parse_args()
    print(f"# world alone (no Zenoh), sim1 layout scaled, median of {a.ticks} ticks, {cpu_model()}")
    print("| vehicles | sense [µs/tick] | physics [µs/tick] | both [µs/tick] | per vehicle-step [µs] | host steal [%] |")
    print("|---:|---:|---:|---:|---:|---:|")
    per = {}
    for n in a.vehicles:
        before = cpu_times()
        s, p, b = per_tick(n, a.ticks)
        per[n] = b / n
        print(f"| {n} | {s:.0f} | {p:.0f} | {b:.0f} | {b / n:.1f} | {steal_percent(before, cpu_times()):.1f} |", flush=True)
    lo, hi = min(a.vehicles), max(a.vehicles)
    print(f"\nper-vehicle cost growth {lo} -> {hi}: {per[hi] / per[lo]:.2f}x (goal <= 1.5x)")


if __name__ == "__main__":
    main()
