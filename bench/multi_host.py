"""Benchmark: a swarm over three hosts, measured per host (issue 22 item 4's check of the capacity table).

Three network-namespace hosts on this machine (tests/test_netns.py's bridge and veths; root), `mavswarm host` on
each from one rendered, secured inventory: the ground host (world, recorder, its router) and two MAV hosts with
half the agents each (and their routers). The scenario's swarm of ``--agents`` flies in realtime; while it flies
(from sim time 5 s to the end) every process's CPU time is read from /proc, per host and per kind, and divided by
the simulated seconds between. Prints, per host, the CPU each kind of process spent per simulated second, the
host's total, and what the capacity table in docs/results.md predicts for it from the single-host figures;
then the flight's metrics. Not a test.

    sudo .venv/bin/python bench/multi_host.py [--agents 30] [--scenario exp4] [--duration 40]
"""

from __future__ import annotations

import argparse
import os
import queue
import re
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from lockstep_rtf import cpu_model  # noqa: E402 - found through the sys.path entry above

from mavswarm.wire import pb  # noqa: E402
from tests.test_netns import Hosts, Net, analyze, inventory, operator_session, sim_time  # noqa: E402

HZ = os.sysconf("SC_CLK_TCK")
# CPU per simulated second measured on one host (docs/results.md, "Where the time goes"): per agent process, and per
# agent of the swarm for the world, the recorder and a router that carries the whole swarm's traffic
PER_AGENT = 0.030
PER_SWARM_AGENT = {"world": 0.0095, "recorder": 0.0050, "router": 0.0050}


def kind_of(cmdline: str) -> str | None:
    for kind in ("router", "world", "record", "agent", "host"):
        if f" {kind} " in f" {cmdline} ":
            return {"record": "recorder", "host": "mavswarm host"}.get(kind, kind)
    return "agent" if "forkserver" in cmdline else None


def cpu_by_kind(ns: str) -> dict[str, float]:
    """CPU seconds so far of every process in network namespace ``ns``, summed per kind."""
    pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
    out: dict[str, float] = {}
    for pid in pids:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        kind = kind_of(cmd)
        if kind is not None:
            out[kind] = out.get(kind, 0.0) + (int(fields[11]) + int(fields[12])) / HZ
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, default=30)
    ap.add_argument("--scenario", default="exp4")
    ap.add_argument("--duration", type=float, default=40.0)
    a = ap.parse_args()
    half = a.agents // 2
    net = Net(3)
    net.up()
    hosts = Hosts()
    tmp = Path(tempfile.mkdtemp(prefix="multi-host-"))
    ns = f"b{uuid.uuid4().hex[:8]}"
    try:
        scenario = tmp / "scenario.toml"  # the built-in one, flown for --duration
        text = (ROOT / "mavswarm" / "scenarios" / f"{a.scenario}.toml").read_text()
        scenario.write_text(re.sub(r"(?m)^duration_s = .*$", f"duration_s = {a.duration}", text, count=1))
        inv, out = inventory(tmp, net, ns, "realtime", 7447, scenario=str(scenario), agents=a.agents)
        runs = tmp / "runs"
        for k, name in enumerate(("ground", "mav-a", "mav-b"), 1):
            hosts.start(net, k, name, inv, out, runs)
        got: queue.Queue = queue.Queue()
        with operator_session(out) as op:
            subs = [op.declare_subscriber(k, lambda s: got.put((time.monotonic(), str(s.key_expr), s.payload.to_bytes())))
                    for k in (f"{ns}/world/clock", f"{ns}/world/events")]
            t_sim, start, end = 0.0, None, None
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                try:
                    item = got.get(timeout=0.5)
                except queue.Empty:
                    continue
                if item[1].endswith("/world/clock"):
                    t_sim = sim_time(item)
                    if start is None and t_sim >= 5.0:
                        start = (t_sim, {n: cpu_by_kind(n) for n in net.names})
                if item[1].endswith("/world/events") and pb.WorldEvent.FromString(item[2]).kind == pb.EVENT_KIND_RUN_FINISHED:
                    end = (t_sim, {n: cpu_by_kind(n) for n in net.names})
                    break
            for s in subs:
                s.undeclare()
        if start is None or end is None:
            raise SystemExit("the flight did not run to its end")
        hosts.wait(120)
        _, m = analyze(runs)
        span = end[0] - start[0]
        print(f"# {a.scenario}, {a.agents} agents over 3 network-namespace hosts, realtime, {a.duration:g} s; "
              f"CPU per simulated second from t = {start[0]:.1f} to {end[0]:.1f} s; {cpu_model()}")
        print("| host | runs | CPU per sim s, per kind | host total | predicted |\n|---|---|---|---:|---:|")
        for name, nsname, agents in (("ground", net.names[0], 0), ("mav-a", net.names[1], half),
                                     ("mav-b", net.names[2], a.agents - half)):
            kinds = {k: (end[1][nsname].get(k, 0.0) - start[1][nsname].get(k, 0.0)) / span for k in end[1][nsname]}
            total = sum(kinds.values())
            if name == "ground":
                predicted = a.agents * sum(PER_SWARM_AGENT.values())
            else:
                predicted = agents * PER_AGENT + agents * PER_SWARM_AGENT["router"]
            runs_what = "world, recorder, router" if name == "ground" else f"{agents} agents, router"
            per = ", ".join(f"{k} {v:.3f}" for k, v in sorted(kinds.items()))
            print(f"| {name} | {runs_what} | {per} | {total:.3f} | {predicted:.3f} |")
        print(f"\ncollisions {m['collisions']}, final components {m['final_components']}, min pair "
              f"{m['min_pair_distance_m']:.3f} m, realtime slipped {m.get('realtime_slipped_s')} s")
    finally:
        hosts.group.stop_all(grace_s=20.0)
        net.down()


if __name__ == "__main__":
    main()
