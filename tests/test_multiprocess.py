"""Real processes over Zenoh: router, world and agent processes, waiting on liveliness and messages."""

import json
import os
import queue
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from mavswarm.wire import codec, keys, pb, tracks, zconf
from tests.conftest import MAVSWARM, ROOT, fly, free_port, leftover, newest, run_cli, start_router


def test_run_four_agents_lockstep(tmp_path, namespace):
    """`mavswarm run`: router + world + 4 agent processes, ~10 s of sim; converges, no collision, nothing left."""
    out = tmp_path / "run"
    r = fly(out, namespace, "--scenario", "exp4", "--agents", "4", "--duration", "10")
    m = json.loads((out / "metrics.json").read_text())
    assert m["agents"] == 4 and m["sim_duration_s"] >= 9.9
    assert m["collisions"] == 0 and m["min_pair_distance_m"] > 0.4
    assert m["equilibrium_time_s"] is not None and m["final_components"] == 1
    assert m["localization_rmse_m"] is not None and m["localization_rmse_m"] < 0.1
    assert m["localization_samples"] > 0
    assert m["agent_malformed_frames"] == 0 and m["world_malformed_setpoints"] == 0
    assert "collisions" in r.stdout  # the summary table
    # agents forked from the preloaded server (the default) share what they imported: the budget is 60 MB
    assert 5 < m["agent_pss_mb_mean"] <= m["agent_pss_mb_max"] < 60
    assert m["processes_measured"] == 4 + 4  # agents, world, router, recorder, the agents' server
    # where the time went: every process's CPU per simulated second, and the bound it sets (no speed asserted)
    cpu = m["cpu_s_per_sim_s"]
    assert {"world", "router", "recorder", "launcher", "agents_sum", "agents_median", "agents_max", "total"} <= set(cpu)
    assert cpu["agents_median"] <= cpu["agents_max"] <= cpu["agents_sum"] <= cpu["total"]
    assert cpu["world"] > 0 and cpu["agents_median"] > 0 and m["rtf_cpu_bound"] == pytest.approx(m["cpu_cores"] / cpu["total"], rel=2e-3)
    assert m["wakeups_per_s"]["world"] > 0 and "CPU per simulated second: world" in r.stdout
    assert leftover(namespace) == []


def test_exec_started_agents_fly_the_same_and_hold_more_memory(tmp_path, namespace, exp4_run):
    """--agent-start exec: each agent a fresh interpreter, as on another machine; the same flight as the
    preloaded agents of the shared exp4 run (lockstep is deterministic), with several times their memory."""
    out = tmp_path / "run"
    fly(out, namespace, "--scenario", "exp4", "--agents", "3", "--duration", "3", "--agent-start", "exec")
    m = json.loads((out / "metrics.json").read_text())
    pre = json.loads((exp4_run[0] / "metrics.json").read_text())
    for k in ("collisions", "min_pair_distance_m", "localization_rmse_m", "polarization", "final_components"):
        assert m[k] == pre[k], k
    assert m["processes_measured"] == 3 + 3  # no server
    assert pre["agent_pss_mb_mean"] < 0.6 * m["agent_pss_mb_mean"]
    assert leftover(namespace) == []


def test_by_hand_processes_survive_malformed_input_and_a_killed_agent(procs, namespace):
    """Router, world and agents started separately fly together; garbage on an agent's sensor key and on
    the world's setpoint key is counted and dropped; a killed agent's vehicle hovers and the run finishes."""
    endpoint = start_router(procs)
    common = ["--connect", endpoint, "--namespace", namespace]
    world = procs.start(["world", "--scenario", "exp4", "--agents", "4", "--duration", "6", "--await", "tester"] + common)
    agents = [procs.start(["agent", "--id", str(i), "--scenario", "exp4"] + common) for i in range(4)]

    inbox: queue.Queue = queue.Queue()
    conf = zconf.make_config("client", [endpoint])
    with zenoh.open(conf) as s:
        subs = [
            s.declare_subscriber(keys.events(namespace), lambda smp: inbox.put(("event", smp.payload.to_bytes()))),
            s.declare_subscriber(keys.clock(namespace), lambda smp: inbox.put(("clock", smp.payload.to_bytes()))),
            s.declare_subscriber(keys.status(namespace, 0), lambda smp: inbox.put(("status0", smp.payload.to_bytes()))),
        ]
        token = s.liveliness().declare_token(f"{namespace}/alive/tester")
        injected = killed = False
        events, last_status, last_clock = [], None, None
        while True:
            kind, payload = inbox.get(timeout=120)
            if kind == "event":
                ev = pb.WorldEvent.FromString(payload)
                events.append(ev)
                if ev.kind == pb.EVENT_KIND_RUN_FINISHED:
                    break
            elif kind == "status0":
                last_status = pb.AgentStatus.FromString(payload)
            else:
                last_clock = pb.Clock.FromString(payload)
                t = last_clock.header.stamp_ns * 1e-9
                if t >= 1.0 and not injected:
                    injected = True
                    s.put(keys.sensors(namespace, 0), b"\xff\x00garbage", encoding=codec.encoding_for(pb.SensorFrame))
                    s.put(keys.sensors(namespace, 0), b"not protobuf at all")
                    s.put(keys.setpoint(namespace, 1), b"\x08\x96\x01\xff\xff", encoding=codec.encoding_for(pb.Setpoint))
                    s.put(keys.setpoint(namespace, 1), pb.Setpoint(agent_id=3).SerializeToString(),
                          encoding=codec.encoding_for(pb.Setpoint))  # agent 3's setpoint on agent 1's key
                    nan_sp = pb.Setpoint(agent_id=1, tick=1)
                    nan_sp.accel.x = float("nan")
                    s.put(keys.setpoint(namespace, 1), nan_sp.SerializeToString(), encoding=codec.encoding_for(pb.Setpoint))
                    nan_frame = pb.SensorFrame(agent_id=0, tick=1)
                    nan_frame.q_local_body.w = 1.0
                    nan_frame.neighbours_p_body.extend([1.0, float("inf"), 0.0])
                    s.put(keys.sensors(namespace, 0), nan_frame.SerializeToString(), encoding=codec.encoding_for(pb.SensorFrame))
                if t >= 2.0 and not killed:
                    killed = True
                    os.killpg(agents[2].pid, signal.SIGKILL)
        last_status = newest(inbox, "status0", pb.AgentStatus.FromString, last_status)
        token.undeclare()
        for sub in subs:
            sub.undeclare()
    assert world.wait(timeout=30) == 0
    kinds = [e.kind for e in events]
    assert pb.EVENT_KIND_AGENT_LEFT in kinds and pb.EVENT_KIND_FAILSAFE_ENTERED in kinds
    left = [e for e in events if e.kind == pb.EVENT_KIND_AGENT_LEFT]
    fs = [e for e in events if e.kind == pb.EVENT_KIND_FAILSAFE_ENTERED]
    assert list(left[0].agents) == [2] and list(fs[0].agents) == [2]
    # the failsafe comes 0.5 s (sim) after the agent's last setpoint
    assert 0.4 <= (fs[0].header.stamp_ns - left[0].header.stamp_ns) * 1e-9 <= 0.7
    assert pb.EVENT_KIND_COLLISION not in kinds  # the others avoid the hovering MAV
    assert last_clock.rx_malformed >= 3  # world counted and dropped the bad setpoints (garbage, wrong agent, NaN)
    assert last_status.rx_malformed >= 3 and last_status.tick >= 170  # agent 0 counted its three and kept flying
    for a in (agents[0], agents[1], agents[3]):
        assert a.poll() is None  # still running until we stop them


def test_a_run_over_before_the_launcher_looks_completes(tmp_path, namespace):
    """exp4, 2 agents, 0.1 s (3 lockstep frames): the agents may have flown and left before the launcher
    handled their liveliness — that is a run that started and finished, not one whose agents 'exited before
    the run started' (sweep points on a loaded machine failed so; 4 of 5 such runs did under load)."""
    out = tmp_path / "short"
    fly(out, namespace, "--scenario", "exp4", "--agents", "2", "--duration", "0.1")
    m = json.loads((out / "metrics.json").read_text())
    assert m["agents"] == 2 and m["collisions"] == 0 and m["sim_duration_s"] > 0
    assert leftover(namespace) == []


def test_realtime_mode_and_killed_agent_via_launcher(tmp_path, namespace):
    """Realtime mode follows the wall clock; `--kill-agent` kills a process mid-run and the run finishes."""
    out = tmp_path / "rt"
    fly(out, namespace, "--scenario", "exp4", "--agents", "3", "--duration", "4", "--mode", "realtime",
        "--kill-agent", "1@1.5")
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "realtime" and m["collisions"] == 0
    assert 0.3 <= m["rtf"] <= 1.1  # paced by the wall clock (lockstep would run ~3x faster here)
    assert m["agent_left_events"] == 1 and m["failsafe_events"] == 1
    assert leftover(namespace) == []


@pytest.mark.parametrize(("pipeline", "raw_images"), [(True, False), (False, False), (True, True), (False, True)],
                         ids=["pipelined", "plain", "pipelined-raw-images", "plain-raw-images"])
def test_world_resends_an_unanswered_frame_unchanged(procs, namespace, tmp_path, pipeline, raw_images):
    """A frame an agent does not answer (tick 5's) is sent again after 1 s with the same content; answering it
    goes on. Pipelined, the world has published the next frame meanwhile (answered early, kept for its tick).
    In image mode with raw images (drawn straight into their messages) the images of the frame sent again
    are the same bytes, although the next tick's were drawn meanwhile."""
    from mavswarm.perception import images
    from mavswarm.scenario import load, with_settings

    scenario = tmp_path / "exp4.toml"
    settings = [("run", "pipeline", pipeline)]
    if raw_images:
        settings += [("sensors", "mode", "images"), ("sensors", "image_format", "raw")]
    scenario.write_text(with_settings(load("exp4"), settings).source)
    endpoint = start_router(procs)
    common = ["--connect", endpoint, "--namespace", namespace]
    world = procs.start(["world", "--scenario", str(scenario), "--agents", "2", "--duration", "0.5"] + common)
    procs.start(["agent", "--id", "0", "--scenario", str(scenario), "--agents", "2"] + common)
    conf = zconf.make_config("client", [endpoint])
    frames, shots, inbox = [], [], queue.Queue()
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber(keys.sensors(namespace, 1), lambda smp: inbox.put(smp.payload.to_bytes()))
        cams = [s.declare_subscriber(keys.camera(namespace, 1, c), zenoh.handlers.FifoChannel(64)) for c in range(6)]
        pub = codec.declare(s, keys.setpoint(namespace, 1), pb.Setpoint, realtime=True)
        token = s.liveliness().declare_token(keys.alive_agent(namespace, 1))  # we play agent 1
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                data = inbox.get(timeout=1.0)
            except queue.Empty:
                if world.poll() is not None:
                    break  # the world has ended: what is missing fails below
                continue
            f = pb.SensorFrame.FromString(data)
            frames.append(f)
            if f.tick == 5 and sum(g.tick == 5 for g in frames) == 1:
                continue  # ignore tick 5 once: the world must send it again
            sp = pb.Setpoint(agent_id=1, tick=f.tick, frame=pb.SETPOINT_FRAME_LOCAL)
            sp.header.stamp_ns = f.header.stamp_ns
            pub.put(sp)
            if f.tick == 14:  # the last tick of 0.5 s at 30 Hz
                break
        sub.undeclare()
        for c, cam in enumerate(cams):  # every image came before its frame
            while (got := cam.try_recv()) is not None:
                shots.append((c, got.payload.to_bytes()))
            cam.undeclare()
        token.undeclare()
    assert world.wait(timeout=60) == 0
    first, again = [f for f in frames if f.tick == 5]
    assert list(first.neighbours_p_body) == list(again.neighbours_p_body) and first.q_local_body == again.q_local_body
    assert again.header.seq > first.header.seq
    # plain: the world waited for tick 5 before anything else; pipelined: tick 6 was out before the re-send
    want = list(range(6)) + ([6, 5] if pipeline else [5, 6]) + list(range(7, 15))
    ticks = [f.tick for f in frames]
    assert ticks == want, ticks
    if raw_images:
        stamp = lambda data: images.parse_raw(data)[0].timestamp.ToNanoseconds()  # noqa: E731
        for c in range(6):
            resent = [data for k, data in shots if k == c and stamp(data) == first.header.stamp_ns]
            later = [data for k, data in shots if k == c and stamp(data) != first.header.stamp_ns]
            assert len(resent) == 2 and resent[0] == resent[1], f"camera {c}: tick 5's image sent again changed"
            assert len(later) == 14, len(later)
            assert all(images.parse_raw(d)[0].frame_id == f"mav1/camera{c}" for d in later)


def _statuses(mcap_path: Path) -> list[pb.VehicleStatus]:
    from mcap.reader import make_reader

    out = []
    with open(mcap_path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith("/status") and "/vehicle/" in channel.topic:
                out.append(pb.VehicleStatus.FromString(message.data))
    return out


def test_mavlink_vehicles_fly_with_bridges_through_a_stalled_world(tmp_path, namespace):
    """`mavswarm run --vehicles mavlink`: the world as 3 PX4-like autopilots, a vehicle bridge and an agent
    per MAV: they take off, the agents fly them, nothing collides, and the bridges' MAVLink counters reach
    metrics.json and the recording. During the take-off the world is stopped for 0.8 s (SIGSTOP, as a
    starved host would): the bridges stream their take-off setpoints on, and the world does not run the
    lost time in a burst that its own autopilots would take for an offboard loss — a vehicle taken from
    its bridge for good, as CI once saw on a loaded machine — but gives it up and reports it as slipped."""
    from mcap.reader import make_reader

    out = tmp_path / "mav"
    port = free_port()
    run = subprocess.Popen(MAVSWARM + ["run", "--scenario", "exp4", "--agents", "3", "--duration", "15", "--vehicles",
                                       "mavlink", "--out", str(out), "--namespace", namespace, "--quiet",
                                       "--listen", f"tcp/127.0.0.1:{port}"],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        statuses: queue.Queue = queue.Queue()
        conf = zconf.make_config("client", connect=[f"tcp/127.0.0.1:{port}"])
        conf.insert_json5("connect/timeout_ms", "120000")  # the launcher's router may not listen yet: wait for it
        climbing: set[int] = set()
        with zenoh.open(conf) as s:
            sub = s.declare_subscriber(f"{namespace}/vehicle/*/status", lambda sample: statuses.put(sample.payload.to_bytes()))
            while len(climbing) < 3:  # every bridge says it takes off (its status, twice a second)
                st = pb.VehicleStatus.FromString(statuses.get(timeout=120))
                assert st.phase != "pilot", f"vehicle {st.agent_id} taken from its bridge: {st.detail}"
                if st.phase in ("taking_off", "flying"):
                    climbing.add(st.agent_id)
            sub.undeclare()
        world = [int(line.split()[0]) for line in subprocess.run(["pgrep", "-af", namespace], capture_output=True,
                                                                   text=True).stdout.splitlines()
                 if " world " in f" {line} " and "pgrep" not in line]
        assert len(world) == 1, world
        os.kill(world[0], signal.SIGSTOP)
        try:
            time.sleep(0.8)  # the stall itself (nothing is waited for here)
        finally:
            os.kill(world[0], signal.SIGCONT)
        _, err = run.communicate(timeout=240)
        assert run.returncode == 0, err[-2000:]
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "realtime" and m["collisions"] == 0 and m["final_components"] == 1
    assert m["min_pair_distance_m"] > 0.5
    assert m["localization_rmse_m"] is not None and m["localization_rmse_m"] < 0.1
    assert m["realtime_slipped_s"] >= 0.5  # the stall, given up rather than caught up
    assert set(m["vehicles"]) == {"0", "1", "2"}
    for v in m["vehicles"].values():  # (the message: each bridge's last status, what it did and why)
        assert v["flavour"] == "px4" and v["mavlink_rx"] > 300 and v["mavlink_malformed"] == 0, v
        assert v["frames_published"] > 300 and v["setpoints_sent"] > 100 and v["setpoints_rejected"] == 0, v
        # its CPU counted from the first heartbeat and, a part of that, from the hand-over on
        assert 0 < v["flight_s"] < v["connected_s"] and 0 < v["flight_cpu_s"] <= v["cpu_s"], v
    assert m["mavlink_rx"] == sum(v["mavlink_rx"] for v in m["vehicles"].values())
    # no bridge ever found its vehicle taken from it (an offboard-loss failsafe reads as a pilot's mode change)
    phases = {(st.agent_id, st.phase) for st in _statuses(out / "run.mcap")}
    assert not {p for _, p in phases} & {"pilot", "waiting_pilot"}, phases
    assert {i for i, p in phases if p == "flying"} == {0, 1, 2}
    with open(out / "run.mcap", "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    for i in range(3):
        assert {keys.vehicle_status(namespace, i), keys.camera_detections(namespace, i), keys.sensors(namespace, i),
                keys.setpoint(namespace, i)} <= topics
    assert leftover(namespace) == []


def test_vehicle_bridge_without_heartbeat_exits_2(procs, namespace):
    endpoint = start_router(procs)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = procs.start(["vehicle", "--id", "0", "--mavlink", f"udpin:127.0.0.1:{port}", "--scenario", "exp4",
                     "--heartbeat-timeout", "1", "--connect", endpoint, "--namespace", namespace])
    assert p.wait(timeout=60) == 2
    err = p.stderr.read().decode()
    assert "vehicle 0: no heartbeat from an autopilot within 1 s" in err and "Traceback" not in err


def test_vehicle_bridge_with_a_key_refuses_an_unsigned_autopilot(procs, namespace, tmp_path):
    from tests.conftest import free_udp_port

    endpoint = start_router(procs)
    port = free_udp_port()
    procs.start(["world", "--mavlink", "--scenario", "exp4", "--agents", "1", "--duration", "60", "--mavlink-port",
                 str(port), "--connect", endpoint, "--namespace", namespace])
    key = tmp_path / "k.key"
    key.write_text("0123456789abcdef" * 4)
    p = procs.start(["vehicle", "--id", "0", "--mavlink", f"udpin:127.0.0.1:{port}", "--scenario", "exp4",
                     "--signing-key", str(key), "--heartbeat-timeout", "5", "--connect", endpoint, "--namespace", namespace])
    assert p.wait(timeout=60) == 2
    err = p.stderr.read().decode()
    assert "no heartbeat from an autopilot within 5 s" in err and "unsigned or wrongly signed messages refused" in err


def test_run_names_a_recorder_that_died_and_how_to_recover(tmp_path, namespace):
    """The recorder killed mid-run: the run finishes, and its summary says when the recording stops and
    gives the `mavswarm recover` command (exit status 1: the run is not whole)."""
    import subprocess
    import sys

    from tests.conftest import ROOT, free_port

    out = tmp_path / "run"
    port = free_port()
    run = subprocess.Popen([sys.executable, "-m", "mavswarm", "run", "--scenario", "exp4", "--agents", "3", "--duration", "8",
                            "--out", str(out), "--namespace", namespace, "--quiet", "--listen", f"tcp/127.0.0.1:{port}"],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        clocks: queue.Queue = queue.Queue()
        deadline = time.monotonic() + 120
        while True:  # until the launcher's router listens
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            except OSError:
                assert time.monotonic() < deadline and run.poll() is None, "the launcher's router did not come up"
                time.sleep(0.1)
        with zenoh.open(zconf.make_config("client", [f"tcp/127.0.0.1:{port}"])) as s:
            sub = s.declare_subscriber(keys.clock(namespace), lambda smp: clocks.put(pb.Clock.FromString(smp.payload.to_bytes())))
            while clocks.get(timeout=180).header.stamp_ns < 2_000_000_000:
                pass
            sub.undeclare()
        recorder = [p for p in leftover(namespace) if " record " in p]
        assert len(recorder) == 1
        os.kill(int(recorder[0].split()[0]), signal.SIGKILL)
        stdout, stderr = run.communicate(timeout=240)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    assert run.returncode == 1, stderr[-2000:]
    assert "recording: the recorder exited with status -9 at t = " in stdout
    assert f"mavswarm recover {out / 'run.mcap.active'}" in stdout
    assert (out / "metrics.json").exists() and leftover(namespace) == []


def test_a_recorder_that_cannot_start_ends_the_launch_instead_of_hanging_it(tmp_path, namespace):
    """A second run into the first one's folder: the recorder refuses to overwrite run.mcap and exits 2 before
    the run starts. The world awaits the recorder, so the launcher must end the launch with the recorder's own
    line (it waited for ever before), and leave no process behind."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.mcap").write_bytes(b"an earlier recording")
    r = subprocess.run([*MAVSWARM, "run", "--scenario", "exp4", "--agents", "2", "--duration", "2", "--out", str(out),
                        "--namespace", namespace, "--quiet", "--listen", f"tcp/127.0.0.1:{free_port()}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "recorder exited with status 2 before the run started" in r.stderr, r.stderr[-2000:]
    assert "run.mcap exists" in r.stderr
    assert (out / "run.mcap").read_bytes() == b"an earlier recording"
    assert leftover(namespace) == []


def test_null_agents_answer_every_frame_with_a_hover(tmp_path, namespace):
    """--null-agents (the benchmark's transport floor): every frame answered, nothing localized, the swarm
    keeps its start grid (zero acceleration is a hover)."""
    out = tmp_path / "run"
    fly(out, namespace, "--scenario", "exp4", "--agents", "3", "--duration", "2", "--null-agents", "--no-record")
    m = json.loads((out / "metrics.json").read_text())
    line = (out / "logs" / "world.err.log").read_text().strip().splitlines()[-1]
    ticks = int(re.search(r"world: (\d+) ticks", line).group(1))
    # every frame answered once, the last one too
    assert int(re.search(r"setpoints (\d+)", line).group(1)) == 3 * ticks and ticks == 60
    assert m["collisions"] == 0 and abs(m["min_pair_distance_m"] - 0.5) < 0.01
    assert m["localization_samples"] == 0
    assert leftover(namespace) == []


def test_forked_agents_are_found_by_their_run_and_none_outlives_it(tmp_path, namespace):
    """Agents forked from the preloaded server carry the run in their environment (their command line is
    the server's): while the run flies, the server and each agent are found by the run's namespace and
    named agentI; after Ctrl-C none is left."""
    from tests.conftest import MAVSWARM, ROOT, free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen(MAVSWARM + ["run", "--scenario", "exp4", "--agents", "2", "--duration", "600", "--no-record",
                                     "--quiet", "--listen", endpoint, "--namespace", namespace, "--out", str(tmp_path / "run")],
                         cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        up: queue.Queue = queue.Queue()
        conf = zconf.make_config("client", [endpoint])
        conf.insert_json5("connect/timeout_ms", "120000")  # the launcher's router may not listen yet: wait for it
        with zenoh.open(conf) as s:
            sub = s.liveliness().declare_subscriber(keys.alive_any(namespace), lambda smp: up.put(str(smp.key_expr)), history=True)
            want = {keys.alive_agent(namespace, 0), keys.alive_agent(namespace, 1)}
            seen: set[str] = set()
            while not want <= seen:
                seen.add(up.get(timeout=120))
            sub.undeclare()
        forked = [line for line in leftover(namespace) if " forked: MAVSWARM_RUN=" in line]
        assert len(forked) == 3, forked  # the server and two agents
        names = {Path(f"/proc/{line.split()[0]}/comm").read_text().strip() for line in forked}
        assert {"agent0", "agent1"} <= names
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(timeout=60)
    assert leftover(namespace) == []


def test_a_recorded_frame_sent_again_is_not_believed_and_a_restarted_world_is_followed(procs, namespace):
    """Frames are tied to their world session (SensorFrame.epoch, announced by a liveliness token): agent 0's
    frame of t = 1 s, put again at t = 2.5 s by someone allowed to publish it, is counted as stale and not
    answered (before, the agent took its older tick for a world restart and dropped its tracks). A world
    started again afterwards (a new epoch) is followed by the same agent processes: it flies to its end."""
    endpoint = start_router(procs)
    common = ["--connect", endpoint, "--namespace", namespace]
    world = procs.start(["world", "--scenario", "exp4", "--agents", "2", "--duration", "4", "--await", "tester"] + common)
    for i in range(2):
        procs.start(["agent", "--id", str(i), "--scenario", "exp4", "--agents", "2"] + common)
    inbox: queue.Queue = queue.Queue()
    conf = zconf.make_config("client", [endpoint])
    with zenoh.open(conf) as s:
        subs = [s.declare_subscriber(keys.clock(namespace), lambda smp: inbox.put(("clock", smp.payload.to_bytes()))),
                s.declare_subscriber(keys.status(namespace, 0), lambda smp: inbox.put(("status0", smp.payload.to_bytes()))),
                s.declare_subscriber(keys.sensors(namespace, 0), lambda smp: inbox.put(("frame0", smp.payload.to_bytes())))]
        token = s.liveliness().declare_token(f"{namespace}/alive/tester")
        recorded = None
        replayed = 0
        hits_before = hits_after = 0
        epochs = set()
        while True:
            kind, payload = inbox.get(timeout=120)
            if kind == "frame0":
                f = pb.SensorFrame.FromString(payload)
                epochs.add(f.epoch)
                if recorded is None and f.tick >= 30:
                    recorded = payload
            elif kind == "status0":
                st = pb.AgentStatus.FromString(payload)
                hits = int(tracks.of(st)[1].max(initial=0))
                if replayed:
                    hits_after = max(hits_after, hits)
                else:
                    hits_before = max(hits_before, hits)
            else:
                t = pb.Clock.FromString(payload).header.stamp_ns * 1e-9
                if t >= 2.5 and recorded is not None and not replayed:
                    for _ in range(5):
                        s.put(keys.sensors(namespace, 0), recorded, encoding=codec.encoding_for(pb.SensorFrame))
                    replayed = 5
                if t >= 3.9:
                    break
        assert world.wait(timeout=30) == 0
        last = newest(inbox, "status0", pb.AgentStatus.FromString)
        assert len(epochs) == 1 and 0 not in epochs
        assert last.rx_stale == replayed == 5
        assert hits_after > hits_before > 10  # the tracks went on, not started again
        # a new world in the same namespace: the agents follow its session (new epoch) from its first frame
        again = procs.start(["world", "--scenario", "exp4", "--agents", "2", "--duration", "2"] + common)
        assert again.wait(timeout=60) == 0
        token.undeclare()
        for sub in subs:
            sub.undeclare()


def test_a_mavlink_run_whose_vehicle_never_flew_exits_non_zero_and_says_so(tmp_path):
    """Vehicle 1's autopilot refuses to arm (an injected pre-arm failure): its bridge ends with one line and
    exit 2, the others fly; the run's summary names it and the run exits 1 — not as if all had flown."""
    from mavswarm.scenario import load, with_settings

    scenario = tmp_path / "exp4.toml"
    scenario.write_text(with_settings(load("exp4"), [("mavlink", "prearm_failures", [1]), ("swarm", "agents", 3),
                                                     ("run", "duration_s", 8.0)]).source)
    out = tmp_path / "run"
    r = run_cli("run", "--scenario", str(scenario), "--vehicles", "mavlink", "--out", str(out), "--quiet", "--no-record",
                timeout=300)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "vehicle1 (its vehicle bridge) exited with status 2" in r.stdout, r.stdout
    assert "vehicle 1 never flew" in r.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["vehicles_never_flew"] == [1] and m["vehicles_flying_at_end"] == 2
    assert m["vehicles"]["0"]["flew"] and m["vehicles"]["0"]["phase_at_end"] in ("flying", "holding")


def test_the_end_of_a_run_is_the_worlds_not_who_exits_first():
    """The order processes leave in at the end (injected): once the world finished the run, a process that
    exited 0 left with it (agents follow the world's token, which can go before its last events arrive); a
    crash or kill is a failure whenever it came; before the end every exit is."""
    from mavswarm.deploy.launcher import real_deaths, vehicle_lines

    died = {"agent3": (49.7, 0), "agent5": (12.0, -9), "recorder": (49.9, 0)}
    assert real_deaths(died, finished=True) == {"agent5": (12.0, -9)}
    assert real_deaths(died, finished=False) == died
    flying = {"flew": True, "phase_at_end": "flying", "detail": ""}
    m = {"agents": 3, "vehicles": {"0": flying, "1": {"flew": False, "phase_at_end": "pilot", "detail": "mode changed"},
                                   "2": {"flew": True, "phase_at_end": "link_lost", "detail": "no heartbeat"}}}
    lines = vehicle_lines(m)
    assert lines == ["  vehicle 1 never flew: its bridge ended in phase pilot (mode changed)",
                     "  vehicle 2 was not flying when the run ended: phase link_lost (no heartbeat)"]
    assert vehicle_lines({"agents": 1, "vehicles": {"0": flying}}) == []


def test_the_launcher_finds_which_children_ended_forked_or_started():
    """`ProcessGroup.exited`: forked children (multiprocessing processes, as the preloaded server's agents)
    through one wait on their descriptors, started ones by their exit status; a child still running is not
    among them, and is once it ends."""
    import multiprocessing
    import sys

    from mavswarm.deploy.launcher import Child, ProcessGroup
    from mavswarm.deploy.spawn import Forked

    ctx = multiprocessing.get_context("spawn")  # fork and exec: this process may hold Zenoh sessions
    quick, slow = ctx.Process(target=time.sleep, args=(0.0,)), ctx.Process(target=time.sleep, args=(120.0,))
    g = ProcessGroup()
    started = subprocess.Popen([sys.executable, "-c", "pass"])
    try:
        for p in (quick, slow):
            p.start()
        g.children += [Child("agent0", Forked(quick), None), Child("agent1", Forked(slow), None), Child("world", started, None)]
        quick.join(60)
        started.wait(60)
        assert {c.name for c in g.exited()} == {"agent0", "world"}
        assert quick.exitcode == 0
    finally:
        slow.kill()
        slow.join(60)
        started.wait(60)
    assert {c.name for c in g.exited()} == {"agent0", "agent1", "world"}


def test_an_agent_takes_only_the_first_stop_signal(monkeypatch):
    """The first SIGINT/SIGTERM leaves the agent's receive loop; one more arriving while it cleans up (the launcher's
    SIGTERM after a Ctrl-C) is not raised into the cleanup (it printed a traceback in the agent's log)."""
    from mavswarm.agent import node

    monkeypatch.setattr(node, "_SHUTTING_DOWN", [])
    with pytest.raises(node.Shutdown):
        node._raise_shutdown(15, None)
    node._raise_shutdown(15, None)  # nothing raised
