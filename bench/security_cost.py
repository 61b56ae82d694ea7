"""Benchmark: what mutual TLS with access control costs against plain TCP.

1. One agent step's round trip through a router: the world's session puts a sensor-frame-sized message on
   ``<ns>/agent/0/sensors``, agent 0's session answers on ``<ns>/agent/0/setpoint``; p50/p99 over
   ``--pings`` round trips, plain TCP vs the configs `mavswarm deploy render` writes (mutual TLS, each
   session its own certificate, the router enforcing the access control).
2. sim1's real-time factor with `mavswarm run` and `mavswarm run --secure` (recording on), median of
   ``--repeat`` runs each, interleaved so both see the same machine.

Not a test: figures go in docs/results.md.

    .venv/bin/python bench/security_cost.py [--pings 2000] [--duration 20] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lockstep_rtf import cpu_model, cpu_times, steal_percent

ROOT = Path(__file__).resolve().parents[1]
NS = "bench"
FRAME_BYTES = 700  # a SensorFrame with a few neighbours


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_router(args: list[str], log: Path) -> subprocess.Popen:
    with open(log, "wb") as out:
        p = subprocess.Popen([sys.executable, "-m", "mavswarm", "router", *args], cwd=ROOT, stdout=out,
                             stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 30
    while b"ready" not in log.read_bytes():
        if p.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"router did not start: {log.read_text()}")
        time.sleep(0.02)
    return p


def round_trips(world_conf: zenoh.Config, agent_conf: zenoh.Config, pings: int) -> list[float]:
    """Round-trip times [us] of ``pings`` frame -> setpoint exchanges."""
    with zenoh.open(world_conf) as world, zenoh.open(agent_conf) as agent:
        frames = agent.declare_subscriber(f"{NS}/agent/0/sensors", zenoh.handlers.FifoChannel(1024))
        answers = world.declare_subscriber(f"{NS}/agent/0/setpoint", zenoh.handlers.FifoChannel(1024))
        reply = agent.declare_publisher(f"{NS}/agent/0/setpoint", congestion_control=zenoh.CongestionControl.BLOCK,
                                        priority=zenoh.Priority.REAL_TIME, express=True)
        send = world.declare_publisher(f"{NS}/agent/0/sensors", congestion_control=zenoh.CongestionControl.BLOCK,
                                       priority=zenoh.Priority.REAL_TIME, express=True)
        stop = threading.Event()

        def echo() -> None:  # the agent: answer each frame as it comes (on its own thread, not a callback)
            while not stop.is_set():
                s = frames.try_recv()
                if s is None:
                    time.sleep(0)
                    continue
                reply.put(s.payload.to_bytes()[:64])

        t = threading.Thread(target=echo, daemon=True)
        t.start()
        payload = os.urandom(FRAME_BYTES)
        # warm-up: until the subscriptions are known on both sides
        deadline = time.monotonic() + 20
        while answers.try_recv() is None:
            if time.monotonic() > deadline:
                raise SystemExit("no answer: the path is broken")
            send.put(payload)
            time.sleep(0.05)
        time.sleep(0.2)
        while answers.try_recv() is not None:
            pass
        out = []
        for _ in range(pings):
            t0 = time.perf_counter()
            send.put(payload)
            answers.recv()
            out.append((time.perf_counter() - t0) * 1e6)
        stop.set()
        t.join()
        return out


def rtf(secure: bool, duration: float) -> tuple[float, float | None]:
    before = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "mavswarm", "run", "--scenario", "sim1", "--duration", str(duration), "--out", str(out),
               "--quiet"] + (["--secure"] if secure else [])
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"run failed: {r.stderr[-1000:]}")
        m = json.loads((out / "metrics.json").read_text())
    return m["rtf"], steal_percent(before, cpu_times())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pings", type=int, default=2000)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    print(f"# security cost: plain TCP vs mutual TLS + access control, {cpu_model()}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        plain_ep = f"tcp/127.0.0.1:{free_port()}"
        port = free_port()
        inv = tmp / "solo.toml"
        inv.write_text(f'version = 1\nnamespace = "{NS}"\nscenario = "sim1"\nagents = 1\n[[host]]\nname = "solo"\n'
                       f'address = "127.0.0.1"\nport = {port}\nworld = true\nagents = [0]\n')
        subprocess.run([sys.executable, "-m", "mavswarm", "deploy", "render", str(inv), "--out", str(tmp / "d")],
                       cwd=ROOT, check=True, capture_output=True)
        host = tmp / "d" / "hosts" / "solo"
        procs = [start_router(["--listen", plain_ep], tmp / "plain.log"),
                 start_router(["--config", str(host / "router.json5")], tmp / "secure.log")]
        try:
            def plain() -> zenoh.Config:
                c = zenoh.Config()
                c.insert_json5("mode", '"client"')
                c.insert_json5("connect/endpoints", json.dumps([plain_ep]))
                return c

            results = {"plain TCP": [], "mTLS + ACL": []}
            before = cpu_times()
            for _ in range(3):  # interleaved
                results["plain TCP"] += round_trips(plain(), plain(), a.pings // 3)
                results["mTLS + ACL"] += round_trips(zenoh.Config.from_file(str(host / "zenoh" / "world.json5")),
                                                     zenoh.Config.from_file(str(host / "zenoh" / "agent-0.json5")),
                                                     a.pings // 3)
            steal = steal_percent(before, cpu_times())
        finally:
            for p in procs:
                p.terminate()
                p.wait()
    print("\n| transport | frame -> setpoint round trip p50 [us] | p99 [us] | host steal [%] |")
    print("|---|---:|---:|---:|")
    for name, xs in results.items():
        print(f"| {name} | {statistics.median(xs):.0f} | {np.percentile(xs, 99):.0f} | {steal:.1f} |")
    ratio = statistics.median(results["mTLS + ACL"]) / statistics.median(results["plain TCP"])
    print(f"\nround-trip ratio mTLS+ACL / plain: {ratio:.2f}")
    runs: dict[str, list[tuple[float, float | None]]] = {"plain TCP": [], "mTLS + ACL": []}
    for _ in range(a.repeat):
        runs["plain TCP"].append(rtf(False, a.duration))
        runs["mTLS + ACL"].append(rtf(True, a.duration))
    print(f"\n| transport | sim1 rtf (median of {a.repeat}, {a.duration:g} s, recording on) | rtf (min..max) | host steal [%] |")
    print("|---|---:|---:|---:|")
    for name, rs in runs.items():
        vals = [r for r, _ in rs]
        steals = [s for _, s in rs if s is not None]
        print(f"| {name} | {statistics.median(vals):.2f} | {min(vals):.2f}..{max(vals):.2f} | "
              f"{statistics.median(steals) if steals else float('nan'):.1f} |")
    print(f"\nsim1 rtf ratio mTLS+ACL / plain: "
          f"{statistics.median(r for r, _ in runs['mTLS + ACL']) / statistics.median(r for r, _ in runs['plain TCP']):.2f}")


if __name__ == "__main__":
    main()
