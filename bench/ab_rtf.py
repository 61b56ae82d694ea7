"""Benchmark: two installs of mavswarm side by side, lockstep rtf interleaved run by run (A, B, A, B, ...), so that
the host's mood hits both alike. Each install is a Python interpreter whose environment has mavswarm installed,
e.g. a clone of the commit before a change with its own ``make`` venv (``/tmp/before/.venv/bin/python``) against
this tree's. Prints each run, the medians, the ratio B / A, the CPU all processes spent per simulated second where
both installs report it (less at the host's mercy than rtf) and each kind's (world, agents, router, recorder,
launcher), the CPU model and the host's steal. Not a test.

    .venv/bin/python bench/ab_rtf.py --a /tmp/before/.venv/bin/python --b .venv/bin/python [--scenario sim1]
        [--duration 20] [--repeat 5] [--sensors images] [--a-args ARGS] [--b-args ARGS]
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lockstep_rtf import cpu_model, cpu_times, steal_percent

KINDS = ("world", "agents_sum", "router", "recorder", "launcher")  # metrics.json's cpu_s_per_sim_s, printed per kind


def one(python: str, scenario: str, duration: float, sensors: str = "detections",
        extra: tuple[str, ...] = ()) -> tuple[float, float | None, dict[str, float]]:
    before = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        r = subprocess.run([python, "-m", "mavswarm", "run", "--scenario", scenario, "--mode", "lockstep", "--duration",
                            str(duration), "--sensors", sensors, "--out", str(out), "--quiet", *extra], cwd=tmp,
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"{python}: run failed: {r.stderr[-1000:]}")
        m = json.loads((out / "metrics.json").read_text())
        return float(m["rtf"]), steal_percent(before, cpu_times()), m.get("cpu_s_per_sim_s") or {}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--a", required=True, help="the interpreter of install A (before)")
    ap.add_argument("--b", required=True, help="the interpreter of install B (after)")
    ap.add_argument("--scenario", default="sim1")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--sensors", choices=("detections", "images"), default="detections", help="what the agents fly on")
    ap.add_argument("--a-args", default="", metavar="ARGS", help="more `mavswarm run` arguments for A (one string)")
    ap.add_argument("--b-args", default="", metavar="ARGS", help="... for B: one install, two ways to fly, e.g. "
                                                                   "--b-args='--transport peers'")
    a = ap.parse_args()
    a.a, a.b = (str(Path(p).absolute()) for p in (a.a, a.b))  # the runs start in a folder of their own
    print(f"# lockstep {a.scenario}, {a.duration:g} s sim, --sensors {a.sensors}, A = {a.a} {a.a_args}, B = {a.b} {a.b_args}, "
          f"interleaved x {a.repeat}, {cpu_model()}")
    extra = {"A": tuple(shlex.split(a.a_args)), "B": tuple(shlex.split(a.b_args))}
    rtf: dict[str, list[float]] = {"A": [], "B": []}
    cpu: dict[str, list[float]] = {"A": [], "B": []}
    kinds: dict[str, dict[str, list[float]]] = {"A": {}, "B": {}}  # each kind of process's CPU per simulated second
    steal: list[float] = []
    for k in range(a.repeat):
        for name, py in (("A", a.a), ("B", a.b)):
            r, s, per = one(py, a.scenario, a.duration, a.sensors, extra[name])
            c = per.get("total")
            rtf[name].append(r)
            if c is not None:
                cpu[name].append(c)
            for kind in KINDS:
                if kind in per:
                    kinds[name].setdefault(kind, []).append(per[kind])
            if s is not None:
                steal.append(s)
            cpu_text = "" if c is None else f", CPU {c:.3f} s per simulated second"
            print(f"run {k + 1} {name}: rtf {r:.3f}{cpu_text} (steal {s if s is None else f'{s:.1f}'} %)", flush=True)
    ma, mb = statistics.median(rtf["A"]), statistics.median(rtf["B"])
    lo, hi = min(steal, default=0), max(steal, default=0)
    if cpu["A"] and cpu["B"]:
        ca, cb = statistics.median(cpu["A"]), statistics.median(cpu["B"])
        print(f"median CPU per simulated second (all processes, where the install reports it) A {ca:.3f}, B {cb:.3f}; "
              f"B / A = {cb / ca:.3f}")
        for kind in (k for k in KINDS if k in kinds["A"] and k in kinds["B"]):
            ka, kb = statistics.median(kinds["A"][kind]), statistics.median(kinds["B"][kind])
            print(f"  {kind}: A {ka:.3f}, B {kb:.3f}; B / A = {kb / ka:.3f}" if ka else f"  {kind}: A {ka:.3f}, B {kb:.3f}")
    print(f"median rtf A {ma:.3f}, B {mb:.3f}; B / A = {mb / ma:.3f}; host steal {lo:.0f}..{hi:.0f} %")


if __name__ == "__main__":
    main()
