"""Benchmark: lockstep real-time factor of `mavswarm run` for N agent processes, the agent step time, and
the agents' memory; then the transport floor and the ratio to it.

Each configuration is run ``--repeat`` times (recording on, as `mavswarm run` does by default); medians
are printed, with the share of time the hypervisor gave to other guests meanwhile (steal, from
/proc/stat): on a shared virtual machine that, more than anything in mavswarm, moves the figures. Memory
is each agent's PSS as `mavswarm run` measures it (metrics.json ``agent_pss_mb_mean``, all processes'
``processes_pss_mb_total``). The floor: the same lockstep loop flown by null agents (`mavswarm agent
--null`: every frame answered at once, no localization or rules), interleaved run by run with the real
agents at ``--floor-agents``; rtf(swarm) / rtf(floor) hardly depends on the host. With them, pipelined
lockstep (``[run] pipeline = true``) for its gain over the plain default, and each transport lever against the
default (``--transport router``: every process through the router instead of the world and agents linked as
peers; ``--status-every 10``: fewer status messages), by real and by null agents. Not a test: figures go in
docs/results.md.

    .venv/bin/python bench/lockstep_rtf.py [--agents 10 27 50 100] [--duration 20] [--repeat 3] [--floor-agents 27]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_times() -> list[int] | None:
    """The machine's /proc/stat cpu line (jiffies), or None off Linux."""
    try:
        return [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:9]]
    except (OSError, ValueError, IndexError):
        return None


def cpu_model() -> str:
    """The host's CPU model from /proc/cpuinfo (platform.processor() is empty on most Linux)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def steal_percent(before: list[int] | None, after: list[int] | None) -> float | None:
    """Share of the machine's time a hypervisor gave to other guests between two cpu_times() [%]."""
    if before is None or after is None:
        return None
    d = [b - a for a, b in zip(before, after)]
    return 100.0 * d[7] / max(sum(d), 1)


def one(n: int, duration: float, scenario: str, null: bool = False, extra: tuple[str, ...] = ()) -> dict:
    before = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        r = subprocess.run(
            [sys.executable, "-m", "mavswarm", "run", "--scenario", scenario, "--agents", str(n),
             "--duration", str(duration), "--out", str(out), "--quiet", *(["--null-agents"] if null else []), *extra],
            cwd=ROOT, capture_output=True, text=True,
        )
        if r.returncode != 0:
            raise SystemExit(f"run failed for N={n}: {r.stderr[-1000:]}")
        m = json.loads((out / "metrics.json").read_text())
        world_log = (out / "logs" / "world.err.log").read_text().strip().splitlines()
        m["world_line"] = world_log[-1] if world_log else ""
        m["steal"] = steal_percent(before, cpu_times())
        return m


def _steal(runs: list[dict]) -> str:
    steal = [r["steal"] for r in runs if r["steal"] is not None]
    return f"{min(steal):.0f}..{max(steal):.0f}" if steal else "n/a"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 27, 50, 100])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scenario", default="sim1")
    ap.add_argument("--floor-agents", type=int, default=27, help="0: no floor runs")
    a = ap.parse_args()
    print(f"# lockstep, scenario {a.scenario}, {a.duration:g} s sim, {a.repeat} runs each, "
          f"{cpu_model()}, {platform.python_version()}")
    print("| agents | rtf (median) | rtf (min..max) | agent step p50 [us] | agent step p99 [us] | agent PSS [MB] "
          "| all processes PSS [MB] | collisions | agents lost | host steal [%] |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    done: dict[int, list[dict]] = {}
    floor: list[dict] = []
    piped: list[dict] = []
    # transport levers, each flown by the real agents and by null ones beside the plain runs
    levers = {"--transport router": ("--transport", "router"), "--status-every 10": ("--status-every", "10")}
    lever_runs: dict[str, tuple[list[dict], list[dict]]] = {k: ([], []) for k in levers}
    for n in a.agents:
        runs = []
        for _ in range(a.repeat):
            runs.append(one(n, a.duration, a.scenario))
            if n == a.floor_agents:  # interleaved: the floor and the pipelined loop see the same host as the swarm
                floor.append(one(n, a.duration, a.scenario, null=True))
                piped.append(one(n, a.duration, a.scenario, extra=("--set", "run.pipeline=true")))
                for name, extra in levers.items():
                    lever_runs[name][0].append(one(n, a.duration, a.scenario, extra=extra))
                    lever_runs[name][1].append(one(n, a.duration, a.scenario, null=True, extra=extra))
        done[n] = runs
        rtf = [r["rtf"] for r in runs]
        med = {k: statistics.median(r.get(k) or 0.0 for r in runs)
               for k in ("agent_step_us_p50", "agent_step_us_p99", "agent_pss_mb_mean", "processes_pss_mb_total")}
        lost = max(r["agent_left_events"] for r in runs)
        print(f"| {n} | {statistics.median(rtf):.2f} | {min(rtf):.2f}..{max(rtf):.2f} | {med['agent_step_us_p50']:.0f} "
              f"| {med['agent_step_us_p99']:.0f} | {med['agent_pss_mb_mean']:.1f} | {med['processes_pss_mb_total']:.0f} "
              f"| {max(r['collisions'] for r in runs)} | {lost} | {_steal(runs)} |", flush=True)
        print(f"<!-- N={n}: {runs[-1]['world_line']} -->", flush=True)
    print()
    print("| agents | CPU per sim s: world | router | recorder | launcher | agents (sum) | agent (median) | total | rtf bound "
          "(cores / total) | rtf / bound | wake-ups/s: world | router | agent (median) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, runs in done.items():
        def med(group: str, key: str, rs=runs) -> float:
            return statistics.median((r.get(group) or {}).get(key, 0.0) for r in rs)

        bound = statistics.median(r.get("rtf_cpu_bound") or 0.0 for r in runs)
        share = statistics.median(r["rtf"] / r["rtf_cpu_bound"] for r in runs if r.get("rtf_cpu_bound"))
        c = "cpu_s_per_sim_s"
        print(f"| {n} | {med(c, 'world'):.3f} | {med(c, 'router'):.3f} | {med(c, 'recorder'):.3f} "
              f"| {med(c, 'launcher'):.3f} | {med(c, 'agents_sum'):.3f} "
              f"| {med(c, 'agents_median'):.4f} | {med(c, 'total'):.3f} | {bound:.2f} | {share:.2f} "
              f"| {med('wakeups_per_s', 'world'):.0f} | {med('wakeups_per_s', 'router'):.0f} "
              f"| {med('wakeups_per_s', 'agents_median'):.0f} |", flush=True)
    if floor:
        n = a.floor_agents
        f_rtf = [r["rtf"] for r in floor]
        ratio = statistics.median(r["rtf"] / f["rtf"] for r, f in zip(done[n], floor))
        print()
        print(f"| floor: {n} null agents | rtf (median) | rtf (min..max) | agent PSS [MB] | rtf({a.scenario}) / rtf(floor), "
              "median of the run pairs | host steal [%] |")
        print("|---|---:|---:|---:|---:|---:|")
        print(f"| {a.scenario} layout | {statistics.median(f_rtf):.2f} | {min(f_rtf):.2f}..{max(f_rtf):.2f} "
              f"| {statistics.median(r['agent_pss_mb_mean'] for r in floor):.1f} | {ratio:.2f} | {_steal(floor)} |", flush=True)
        print(f"<!-- floor: {floor[-1]['world_line']} -->", flush=True)
        p_rtf = [r["rtf"] for r in piped]
        p_ratio = statistics.median(p["rtf"] / f["rtf"] for p, f in zip(piped, floor))
        gain = statistics.median(p["rtf"] / r["rtf"] for p, r in zip(piped, done[n]))
        print()
        print(f"| {n} agents, `[run] pipeline = true` | rtf (median) | rtf (min..max) | rtf / rtf(floor) "
              "| rtf / rtf(plain), median of the run pairs | min pair [m] | collisions | host steal [%] |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        print(f"| {a.scenario} layout | {statistics.median(p_rtf):.2f} | {min(p_rtf):.2f}..{max(p_rtf):.2f} | {p_ratio:.2f} "
              f"| {gain:.2f} | {min(r['min_pair_distance_m'] for r in piped):.3f} | {max(r['collisions'] for r in piped)} "
              f"| {_steal(piped)} |", flush=True)
        print(f"<!-- pipelined: {piped[-1]['world_line']} -->", flush=True)
        print()
        print(f"| {n} agents, transport lever | rtf (median) | floor with it: rtf | rtf / rtf(default) | floor / floor(default) "
              "| rtf / rtf(its floor) | CPU per sim s: router | total | wake-ups/s: router | host steal [%] |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        c = "cpu_s_per_sim_s"
        for name, (real, null) in lever_runs.items():
            print(f"| `{name}` | {statistics.median(r['rtf'] for r in real):.2f} | {statistics.median(r['rtf'] for r in null):.2f} "
                  f"| {statistics.median(r['rtf'] / p['rtf'] for r, p in zip(real, done[n])):.2f} "
                  f"| {statistics.median(r['rtf'] / p['rtf'] for r, p in zip(null, floor)):.2f} "
                  f"| {statistics.median(r['rtf'] / f['rtf'] for r, f in zip(real, null)):.2f} "
                  f"| {statistics.median(r[c]['router'] for r in real):.3f} | {statistics.median(r[c]['total'] for r in real):.3f} "
                  f"| {statistics.median(r['wakeups_per_s']['router'] for r in real):.0f} | {_steal(real + null)} |", flush=True)


if __name__ == "__main__":
    main()
