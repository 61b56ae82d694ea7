"""The paper's scenarios end to end through `mavswarm run` (minutes each: `make test-slow`)."""

import json
import re

import pytest
from mcap.reader import make_reader

from mavswarm.deploy.launcher import MEASURED_KEYS
from mavswarm.recorder.mcap_writer import parse_counts
from tests.conftest import run_cli

pytestmark = pytest.mark.slow


def check_recording(out, live):
    """The run's recording holds every key of the world and of all agents, nothing lost, and gives the same
    metrics from the file alone."""
    with open(out / "run.mcap", "rb") as f:
        counts = {k: parse_counts(v) for m in make_reader(f).iter_metadata() if m.name == "mavswarm.counts"
                  for k, v in m.metadata.items()}
    ns = "mavswarm"
    world = {f"{ns}/world/{k}" for k in ("truth", "scene", "tf", "events", "clock")}
    agents = {f"{ns}/agent/{i}/{k}" for i in range(live["agents"]) for k in ("sensors", "setpoint", "status")}
    assert world | agents <= set(counts)
    for key in world | agents:
        c = counts[key]
        assert c["dropped"] == 0 and c["gaps"] == 0 and c["received"] == c["last_seq"] > 0, (key, c)
    # what the publishers sent, by the world's own count: 'world: T ticks ..., setpoints S, ..., resends R'
    line = (out / "logs" / "world.err.log").read_text().strip().splitlines()[-1]
    ticks = int(re.search(r"world: (\d+) ticks", line).group(1))
    setpoints = int(re.search(r"setpoints (\d+)", line).group(1))
    resends = int(re.search(r"resends (\d+)", line).group(1))
    n = live["agents"]
    assert counts[f"{ns}/world/truth"]["received"] == counts[f"{ns}/world/clock"]["received"] == ticks + 1
    assert sum(counts[f"{ns}/agent/{i}/sensors"]["received"] for i in range(n)) == n * ticks + resends
    assert sum(counts[f"{ns}/agent/{i}/setpoint"]["received"] for i in range(n)) == setpoints
    a = run_cli("analyze", str(out / "run.mcap"), "--out", str(out / "an"), timeout=900)
    assert a.returncode == 0, a.stderr
    offline = json.loads((out / "an" / "metrics.json").read_text())
    live = dict(live)
    for timing in ("wall_s", "rtf"):
        offline.pop(timing), live.pop(timing)
    for k in MEASURED_KEYS:
        live.pop(k, None)
    assert offline == live


def run(tmp_path, scenario):
    out = tmp_path / scenario
    r = run_cli("run", "--scenario", scenario, "--out", str(out), "--quiet", timeout=1800)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads((out / "metrics.json").read_text())


def test_sim1_defaults(tmp_path):
    m = run(tmp_path, "sim1")
    check_recording(tmp_path / "sim1", m)
    assert m["agents"] == 27 and m["collisions"] == 0
    assert m["min_obstacle_clearance_m"] > 0
    assert m["goal_reached_time_s"] is not None
    assert m["equilibrium_time_s"] is not None and m["equilibrium_time_s"] <= 2.0
    assert m["final_components"] == 1
    assert m["localization_rmse_m"] <= 0.10
    print("sim1 rtf", m["rtf"])


@pytest.mark.parametrize("scenario", ["sim2", "exp3", "exp4"])
def test_other_scenarios_collision_free(tmp_path, scenario):
    m = run(tmp_path, scenario)
    assert m["collisions"] == 0 and m["obstacle_collisions"] == 0
    if scenario == "exp4":
        assert m["final_components"] == 1


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_exp4_on_mavlink_vehicles(tmp_path, flavour):
    """10 simulated autopilots, 10 vehicle bridges, 10 agents, router and recorder: collision-free, one
    component, every bridge flew its vehicle to the end, and the recording gives the same metrics."""
    out = tmp_path / flavour
    r = run_cli("run", "--scenario", "exp4", "--vehicles", "mavlink", "--flavour", flavour, "--out", str(out),
                "--quiet", timeout=1800)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["agents"] == 10 and m["mode"] == "realtime"
    assert m["collisions"] == 0 and m["final_components"] == 1
    assert m["localization_rmse_m"] <= 0.10
    assert len(m["vehicles"]) == 10 and m["mavlink_malformed"] == 0 and m["vehicle_setpoints_rejected"] == 0
    for v in m["vehicles"].values():
        assert v["flavour"] == flavour and v["frames_published"] > 600
    a = run_cli("analyze", str(out / "run.mcap"), "--out", str(out / "an"), timeout=900)
    assert a.returncode == 0, a.stderr
    offline = json.loads((out / "an" / "metrics.json").read_text())
    for timing in ("wall_s", "rtf"):
        offline.pop(timing), m.pop(timing)
    for k in MEASURED_KEYS:
        m.pop(k, None)
    assert offline == m
    print(flavour, "min pair", m["min_pair_distance_m"], "frame age p99", m["vehicle_frame_age_p99_ms"])


def test_sim1_in_image_mode(tmp_path):
    """sim1 flown on rendered camera images and the detector: 27 MAVs, 162 cameras, 60 s."""
    out = tmp_path / "sim1img"
    r = run_cli("run", "--scenario", "sim1", "--sensors", "images", "--out", str(out), "--quiet", timeout=7200)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["agents"] == 27 and m["collisions"] == 0 and m["min_obstacle_clearance_m"] > 0
    assert m["goal_reached_time_s"] is not None and m["final_components"] == 1
    assert m["localization_rmse_2m_m"] <= 0.05
    assert m["agent_bad_images"] == 0 and m["agent_missing_images"] == 0


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_exp4_on_mavlink_vehicles_through_hostile_traffic(tmp_path, flavour):
    """The attack of the security issue, during the flight: random bytes, frames cut short, a foreign system's
    valid frames and heartbeats spoofing each vehicle's own system id with another mode, unsigned, ~1 700
    datagrams a second for 17 s to the ten bridges' UDP ports from another address. Collision-free, one
    component, every bridge still flying at the end, the traffic counted as foreign in metrics.json."""
    import socket
    import subprocess
    import sys
    import time

    import numpy as np
    import zenoh

    from mavswarm.deploy.launcher import free_udp_ports
    from mavswarm.wire import pb, zconf
    from mavswarm.wire.mavlink import mav2
    from tests.conftest import ROOT, free_port
    from tests.test_vehicle_bridge import hostile_datagrams

    port = free_udp_ports(10)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / flavour
    run = subprocess.Popen([sys.executable, "-m", "mavswarm", "run", "--scenario", "exp4", "--vehicles", "mavlink",
                            "--flavour", flavour, "--mavlink-port", str(port), "--listen", endpoint, "--duration", "40",
                            "--out", str(out), "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           start_new_session=True)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind(("127.0.0.1", 0))
    sent = 0
    try:
        flying: set[int] = set()
        deadline = time.monotonic() + 600
        while True:  # the router comes up with the run: connect once it listens
            try:
                session = zenoh.open(zconf.make_config("client", [endpoint]))
                break
            except zenoh.ZError:
                assert run.poll() is None and time.monotonic() < deadline, "the run never came up"
                time.sleep(0.2)
        with session:
            sub = session.declare_subscriber("mavswarm/vehicle/*/status", zenoh.handlers.FifoChannel(4096))
            while len(flying) < 10:  # every bridge handed over to its agent
                assert run.poll() is None and time.monotonic() < deadline, f"only {sorted(flying)} flew"
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(0.05)
                    continue
                st = pb.VehicleStatus.FromString(sample.payload.to_bytes())
                if st.phase == "flying":
                    flying.add(st.agent_id)
            sub.undeclare()
        rng = np.random.default_rng(3)
        enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        genuine = enc.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, 0, 0, 0).pack(enc)
        t_end = time.monotonic() + 17.0
        while time.monotonic() < t_end:
            for i in range(10):
                for d in hostile_datagrams(rng, i + 1, genuine):
                    attacker.sendto(d, ("127.0.0.1", port + i))
                    sent += 1
            time.sleep(0.03)
        stdout, stderr = run.communicate(timeout=900)
    finally:
        attacker.close()
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0, stderr.decode()[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["collisions"] == 0 and m["final_components"] == 1
    assert sent > 15000 and m["mavlink_foreign"] >= sent
    for v in m["vehicles"].values():
        assert v["peer"].startswith("127.0.0.1:") and v["failsafes"] == 0, v
    from tests.test_multiprocess import _statuses

    phases: dict[int, list[str]] = {}
    for st in _statuses(out / "run.mcap"):
        phases.setdefault(st.agent_id, []).append(st.phase)
    for i, seq in phases.items():  # once flying, never anything but flying until the bridge stopped at the end
        after = seq[seq.index("flying"):]
        assert set(after) <= {"flying", "stopped"}, (i, sorted(set(after)))


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_exp4_on_mavlink_vehicles_over_a_lossy_slow_autopilot_link(tmp_path, flavour):
    """Every bridge's link to its autopilot loses 10 % of the datagrams each way and delays the rest 50 ms
    (tests.linkfault's UDP relay between the simulated autopilots and the bridges, from the first heartbeat
    to the end): the bridges take off and keep flying, the messages lost are counted (MAVLink sequence gaps),
    the holds too; no collision, one component, every vehicle flying at the end."""
    import subprocess
    import sys

    from mavswarm.deploy.launcher import free_udp_ports
    from tests.conftest import ROOT

    out = tmp_path / flavour
    front = free_udp_ports(10)
    back = free_udp_ports(10)
    assert not set(range(front, front + 10)) & set(range(back, back + 10))
    relay = subprocess.Popen([sys.executable, "-m", "tests.linkfault", "--seed", "5", "udp",
                              *(f"{front + i}:{back + i}" for i in range(10))], cwd=ROOT, stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert relay.stdout.readline().strip() == "ready"
        relay.stdin.write("loss=0.1 delay=0.05\n")
        relay.stdin.flush()
        assert relay.stdout.readline().startswith("ok loss=0.1 delay=0.05")
        r = run_cli("run", "--scenario", "exp4", "--vehicles", "mavlink", "--flavour", flavour, "--mavlink-port", str(front),
                    "--bridge-port", str(back), "--duration", "40", "--out", str(out), "--quiet", timeout=900)
        relay.stdin.close()
        report = relay.stdout.read()
        relay.wait(timeout=30)
    finally:
        if relay.poll() is None:
            relay.kill()
            relay.wait()
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    lost_out = int(re.search(r"'out': (\d+)", report.split("lost", 1)[1]).group(1))  # autopilot -> bridge
    print(f"\n{flavour}: relay {report.strip()}; bridges counted {m['mavlink_dropped']} messages missing, "
          f"holds {m['vehicle_holds']}, failsafes {m['vehicle_failsafes']}, frame age p99 {m['vehicle_frame_age_p99_ms']} ms; "
          f"closest pair {m['min_pair_distance_m']:.2f} m")
    assert m["collisions"] == 0 and m["final_components"] == 1, m
    assert m["vehicles_flying_at_end"] == 10 and m["vehicles_never_flew"] == [], m["vehicles"]
    assert lost_out > 100 and m["mavlink_dropped"] >= 0.8 * lost_out, (lost_out, m["mavlink_dropped"])
