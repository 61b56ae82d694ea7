"""Benchmark: realtime mode (what MAVLink vehicles fly in), sim1's 27 agents on the wall clock.

The world measures each setpoint's latency from the put of the frame it answers to its arrival, and how
many frames no setpoint answered (an agent that fell behind answers only the newest). Printed with the
flight's margins against a lockstep run of the same scenario: min pair distance, localization RMSE,
collisions. Median of ``--repeat`` runs, recording on.

    .venv/bin/python bench/realtime_latency.py [--duration 20] [--repeat 2] [--agents 27]
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lockstep_rtf import cpu_model, cpu_times, steal_percent

ROOT = Path(__file__).resolve().parents[1]
LINE = re.compile(r"frame -> setpoint p50 ([\d.]+) ms, p99 ([\d.]+) ms, frames answered (\d+) of (\d+)")


def one(mode: str, agents: int, duration: float) -> dict:
    before = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        r = subprocess.run([sys.executable, "-m", "mavswarm", "run", "--scenario", "sim1", "--agents", str(agents),
                            "--duration", str(duration), "--mode", mode, "--out", str(out), "--quiet"],
                           cwd=ROOT, capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"{mode} run failed: {r.stderr[-1000:]}")
        m = json.loads((out / "metrics.json").read_text())
        world = (out / "logs" / "world.err.log").read_text()
    m["steal"] = steal_percent(before, cpu_times())
    got = LINE.search(world)
    if got:
        m["p50_ms"], m["p99_ms"] = float(got[1]), float(got[2])
        m["unanswered_pct"] = 100.0 * (1 - int(got[3]) / max(int(got[4]), 1))
    return m


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--agents", type=int, default=27)
    a = ap.parse_args()
    print(f"# realtime vs lockstep, sim1 with {a.agents} agents, {a.duration:g} s, median of {a.repeat}, {cpu_model()}")
    print("| mode | frame -> setpoint p50 [ms] | p99 [ms] | frames unanswered [%] | min pair [m] | RMSE [m] | collisions "
          "| host steal [%] |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for mode in ("lockstep", "realtime"):
        runs = [one(mode, a.agents, a.duration) for _ in range(a.repeat)]

        def med(k: str, fmt: str, runs=runs) -> str:
            vals = [r[k] for r in runs if r.get(k) is not None]
            return format(statistics.median(vals), fmt) if vals else "—"

        print(f"| {mode} | {med('p50_ms', '.1f')} | {med('p99_ms', '.1f')} | {med('unanswered_pct', '.2f')} | "
              f"{med('min_pair_distance_m', '.3f')} | {med('localization_rmse_m', '.4f')} | "
              f"{'/'.join(str(r['collisions']) for r in runs)} | {med('steal', '.1f')} |", flush=True)


if __name__ == "__main__":
    main()
