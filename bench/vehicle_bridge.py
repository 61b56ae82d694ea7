"""Benchmark: the vehicle bridge's CPU share and the age of its sensor frames, flying the MAVLink fleet.

`mavswarm run --scenario exp4 --vehicles mavlink --agents N` (the world as N PX4-like autopilots, N
bridges, N agents, router, recorder) for each N. From each bridge's final VehicleStatus: its CPU time over
the wall time since the autopilot's first heartbeat (a 30 Hz camera, two telemetry messages per frame,
setpoints at >= 20 Hz) and, "in flight", since the agent took over (the steady 30 Hz work without the
connection and the take-off), and the age of each SensorFrame when published (newest telemetry received ->
frame out). Medians over the bridges, then over the runs; host steal from /proc/stat. Not a test.

The floor row: what the same traffic costs a process that does nothing with it — one thread polling a UDP
socket and a wire.channel.Inbox, a datagram in and two Zenoh samples in per frame at 30 Hz, a Zenoh put
and a datagram out per frame, no parsing — driven by this script (router, publishers, a UDP sender in
one process) instead of the whole fleet. It says how much of the bridge's share is Python and Zenoh
waking up at all on this host.

    .venv/bin/python bench/vehicle_bridge.py [--agents 1 3 10] [--duration 20] [--repeat 3] [--no-floor]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lockstep_rtf import ROOT, cpu_model, cpu_times, steal_percent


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
        # from the hand-over on (phase flying): the 30 Hz work alone, without the connection and the take-off
        "flight_pct": statistics.median(100.0 * v["flight_cpu_s"] / v["flight_s"] if v["flight_s"] > 0 else math.nan
                                        for v in vs),
        "flight_s": statistics.median(v["flight_s"] for v in vs),
        "age_p50": statistics.median(v["frame_age_p50_ms"] for v in vs),
        "age_p99": statistics.median(v["frame_age_p99_ms"] for v in vs),
        "age_p99_max": max(v["frame_age_p99_ms"] for v in vs),
        "collisions": m["collisions"],
        "steal": steal_percent(before, cpu_times()),
    }


def floor_child(port: int, udp: int, duration: float) -> None:
    """The bare bridge (see the module's docstring); prints its CPU share, from the first datagram on."""
    import select
    import socket
    import time

    import zenoh

    from mavswarm.wire import pb, zconf
    from mavswarm.wire.channel import Inbox

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", udp))
    sock.setblocking(False)
    with zenoh.open(zconf.make_config("client", connect=[f"tcp/127.0.0.1:{port}"])) as ses:
        inbox = Inbox(16)
        pub = ses.declare_publisher("floor/sensors", express=True, priority=zenoh.Priority.REAL_TIME)
        frame = pb.SensorFrame(agent_id=0)
        frame.neighbours_p_body.extend([1.0] * 27)
        payload, peer = frame.SerializeToString(), []
        subs = [ses.declare_subscriber("floor/detections", inbox.callback(lambda s: pub.put(payload))),
                ses.declare_subscriber("floor/setpoint", inbox.callback(lambda s: peer and sock.sendto(b"s" * 63, peer[0])))]
        poller = select.poll()
        poller.register(sock.fileno(), select.POLLIN)
        poller.register(inbox.fd, select.POLLIN)
        end, cpu0, wall0 = time.monotonic() + duration, None, None
        while time.monotonic() < end:
            for fd, _ in poller.poll(250):
                if fd == inbox.fd:
                    inbox.drain()
                    continue
                while True:
                    try:
                        _, addr = sock.recvfrom(4096)
                    except BlockingIOError:
                        break
                    if not peer:
                        peer.append(addr)
                        cpu0, wall0 = time.process_time(), time.monotonic()
        for sub in subs:
            sub.undeclare()
    print(json.dumps({"cpu_pct": 100.0 * (time.process_time() - cpu0) / (time.monotonic() - wall0)}))


def floor(duration: float) -> dict:
    """Run floor_child against a 30 Hz driver; its CPU share and the host's steal."""
    import socket
    import time

    import zenoh

    sys.path.insert(0, str(ROOT))
    from mavswarm.deploy.launcher import free_port, free_udp_ports
    from mavswarm.wire import pb, zconf

    port, udp = free_port(), free_udp_ports(1)
    before = cpu_times()
    with zenoh.open(zconf.make_config("router", listen=[f"tcp/127.0.0.1:{port}"])), \
            zenoh.open(zconf.make_config("client", connect=[f"tcp/127.0.0.1:{port}"])) as ses, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        pub_det = ses.declare_publisher("floor/detections", express=True)
        pub_sp = ses.declare_publisher("floor/setpoint", express=True)
        det = pb.CameraDetections(agent_id=0)
        det.neighbours_p_body.extend([1.0] * 27)
        det_bytes, sp_bytes = det.SerializeToString(), pb.Setpoint(agent_id=0).SerializeToString()
        child = subprocess.Popen([sys.executable, __file__, "--floor-child", str(port), str(udp), str(duration)],
                                 cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            time.sleep(2.0)  # the child's imports and session; it counts from the first datagram
            t = time.monotonic()
            end = t + duration
            while time.monotonic() < end and child.poll() is None:
                pub_det.put(det_bytes)
                sock.sendto(b"o" * 245, ("127.0.0.1", udp))  # an ODOMETRY's size
                time.sleep(0.004)  # the agent's answer comes a few ms later
                pub_sp.put(sp_bytes)
                t += 1.0 / 30.0
                time.sleep(max(t - time.monotonic(), 0.0))
            out, _ = child.communicate(timeout=30)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
    return {"cpu_pct": json.loads(out.strip().splitlines()[-1])["cpu_pct"], "steal": steal_percent(before, cpu_times())}


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--floor-child":
        floor_child(int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]))
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, nargs="+", default=[1, 3, 10])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--flavour", default="px4")
    ap.add_argument("--no-floor", action="store_true", help="leave out the floor row")
    a = ap.parse_args()
    print(f"# vehicle bridges flying the MAVLink fleet ({a.flavour}), exp4 layout, {a.duration:g} s, "
          f"{a.repeat} runs each, {cpu_model()}")
    print("| vehicles | bridge CPU [% of a core] | in flight [% of a core] (flight [s]) | frame age p50 [ms] "
          "| frame age p99 [ms] (worst bridge) | collisions | host steal [%] |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n in a.agents:
        runs = [one(n, a.duration, a.flavour) for _ in range(a.repeat)]
        med = {k: statistics.median(r[k] for r in runs)
               for k in ("cpu_pct", "flight_pct", "flight_s", "age_p50", "age_p99", "age_p99_max")}
        steal = [r["steal"] for r in runs if r["steal"] is not None]
        st = f"{min(steal):.0f}..{max(steal):.0f}" if steal else "n/a"
        print(f"| {n} | {med['cpu_pct']:.1f} | {med['flight_pct']:.1f} ({med['flight_s']:.1f}) | {med['age_p50']:.2f} "
              f"| {med['age_p99']:.2f} ({med['age_p99_max']:.2f}) "
              f"| {max(r['collisions'] for r in runs)} | {st} |", flush=True)
    if not a.no_floor:
        runs = [floor(a.duration) for _ in range(a.repeat)]
        steal = [r["steal"] for r in runs if r["steal"] is not None]
        st = f"{min(steal):.0f}..{max(steal):.0f}" if steal else "n/a"
        print(f"| floor (bare process, same traffic, 1 vehicle) | {statistics.median(r['cpu_pct'] for r in runs):.1f} "
              f"| | | | | {st} |", flush=True)


if __name__ == "__main__":
    main()
