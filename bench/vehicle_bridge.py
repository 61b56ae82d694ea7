"""Benchmark: the vehicle bridge's CPU share and the age of its sensor frames, flying the MAVLink fleet.

`mavswarm run --scenario exp4 --vehicles mavlink --agents N` (the world as N PX4-like autopilots, N
bridges, N agents, router, recorder) for each N. From each bridge's final VehicleStatus: its CPU time over
the wall time since the autopilot's first heartbeat (a 30 Hz camera, two telemetry messages per frame,
setpoints at >= 20 Hz), and the age of each SensorFrame when published (newest telemetry received ->
frame out). Medians over the bridges, then over the runs; host steal from /proc/stat. Not a test.

    .venv/bin/python bench/vehicle_bridge.py [--agents 1 3 10] [--duration 20] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lockstep_rtf import ROOT, cpu_model, cpu_times, steal_percent  # noqa: E402


def one(n: int, duration: float, flavour: str) -> dict:
    before = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        r = subprocess.run(
            [sys.executable, "-m", "mavswarm", "run", "--scenario", "exp4", "--agents", str(n), "--duration", str(duration),
             "--vehicles", "mavlink", "--flavour", flavour, "--out", str(out), "--quiet"],
            cwd=ROOT, capture_output=True, text=True,
        )
        if r.returncode != 0:
            raise SystemExit(f"run failed for N={n}: {r.stderr[-1000:]}")
        m = json.loads((out / "metrics.json").read_text())
    vs = m["vehicles"].values()
    return {
        "cpu_pct": statistics.median(100.0 * v["cpu_s"] / max(v["connected_s"], 1e-9) for v in vs),
        "age_p50": statistics.median(v["frame_age_p50_ms"] for v in vs),
        "age_p99": statistics.median(v["frame_age_p99_ms"] for v in vs),
        "age_p99_max": max(v["frame_age_p99_ms"] for v in vs),
        "collisions": m["collisions"],
        "steal": steal_percent(before, cpu_times()),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, nargs="+", default=[1, 3, 10])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--flavour", default="px4")
    a = ap.parse_args()
    print(f"# vehicle bridges flying the MAVLink fleet ({a.flavour}), exp4 layout, {a.duration:g} s, "
          f"{a.repeat} runs each, {cpu_model()}")
    print("| vehicles | bridge CPU [% of a core] | frame age p50 [ms] | frame age p99 [ms] (worst bridge) "
          "| collisions | host steal [%] |")
    print("|---:|---:|---:|---:|---:|---:|")
    for n in a.agents:
        runs = [one(n, a.duration, a.flavour) for _ in range(a.repeat)]
        med = {k: statistics.median(r[k] for r in runs) for k in ("cpu_pct", "age_p50", "age_p99", "age_p99_max")}
        steal = [r["steal"] for r in runs if r["steal"] is not None]
        st = f"{min(steal):.0f}..{max(steal):.0f}" if steal else "n/a"
        print(f"| {n} | {med['cpu_pct']:.1f} | {med['age_p50']:.2f} | {med['age_p99']:.2f} ({med['age_p99_max']:.2f}) "
              f"| {max(r['collisions'] for r in runs)} | {st} |", flush=True)


if __name__ == "__main__":
    main()
