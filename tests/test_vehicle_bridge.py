"""The vehicle bridge's core against the simulated fleet, in one process over real MAVLink on a UDP loopback
pair: the world's simulated autopilot on one socket, the bridge's pymavlink connection on the other, both
driven by the simulation's clock (no Zenoh, no wall time)."""

import math
import socket

import numpy as np
import pytest

from mavswarm.scenario import load
from mavswarm.vehicle.bridge import Bridge, BridgeConfig, BridgeError
from mavswarm.vehicle.link import LinkInput, drain
from mavswarm.wire import frames, pb
from mavswarm.wire.flavours import ARDUPILOT, PX4
from mavswarm.wire.flavours.px4 import HOLD as PX4_HOLD
from mavswarm.wire.flavours.px4 import OFFBOARD as PX4_OFFBOARD
from mavswarm.wire.flavours.px4 import POSCTL as PX4_POSCTL
from mavswarm.wire.mavlink import mav2, mavutil
from mavswarm.world.sim import WorldSim
from mavswarm.world.sitl import MavlinkFleet
from tests.conftest import free_udp_port


class Harness:
    """One simulated vehicle (WorldSim on the ground + its SimAutopilot) and one Bridge, stepped together."""

    def __init__(self, flavour, agents=1, reader_schedule=False, **cfg):
        self.sc = load("exp4").with_overrides(agents=agents, duration_s=60)
        # reader_schedule: poll only when next_deadline says, asked again after the messages of each step —
        # as vehicle.node.LinkReader does — instead of every step
        self.reader_schedule, self.due = reader_schedule, -math.inf
        port = free_udp_port()
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                               source_component=mav2.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.sim = WorldSim(self.sc, ground=True)
        self.fleet = MavlinkFleet(self.sc, flavour, "127.0.0.1", port)
        self.ap = self.fleet.vehicles[0]
        self.bridge = Bridge(BridgeConfig(0, **cfg), self.conn, 0.0)
        self.link = LinkInput(self.conn)
        self.sent: list = []  # what the bridge sent, decoded again
        self.silent = False  # the autopilot stops talking (a cut link)
        self.deaf = False  # the autopilot stops hearing the bridge (the other half of a cut link)
        self.lag = 0.0  # how far the bridge's clock is ahead of the simulation's (the world stalled this long)

    def step(self, setpoint_enu=None, detections=True) -> list[pb.SensorFrame]:
        sim, fleet, b = self.sim, self.fleet, self.bridge
        if self.deaf:
            for sock in fleet.socks:  # what the bridge sends is lost on the way
                while True:
                    try:
                        sock.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
        else:
            fleet.receive(sim.t)
        fleet.control(sim, sim.t)
        sim.advance()
        t = sim.t + self.lag
        if not self.silent:
            fleet.telemetry(sim, t)
        drain(self.link, b, t)  # as vehicle.node.LinkReader reads the link
        if setpoint_enu is not None:
            sp = pb.Setpoint(agent_id=0, tick=sim.tick, frame=pb.SETPOINT_FRAME_LOCAL)
            sp.accel.x, sp.accel.y, sp.accel.z = setpoint_enu
            b.on_setpoint(sp, t)
        if detections and not self.silent:
            det = pb.CameraDetections(agent_id=0, frame=sim.tick)
            det.header.stamp_ns = sim.stamp_ns
            b.on_detections(det, t)
        if not self.reader_schedule or t >= self.due:
            b.poll(t)
        if self.reader_schedule:
            self.due = b.next_deadline(t)  # after the poll, or the messages just handled may move it sooner
        return b.take_frames()

    def stall_world(self, seconds: float) -> None:
        """The world stops (a starved or stopped process) while the bridge's clock runs on: the bridge polls,
        streams and retries into a link nobody reads, for ``seconds``."""
        dt = 1.0 / self.sc.run.sensor_rate_hz
        for _ in range(round(seconds / dt)):
            self.lag += dt
            self.bridge.poll(self.sim.t + self.lag)

    def run_until(self, cond, max_s=30.0, **kw):
        for _ in range(int(max_s * self.sc.run.sensor_rate_hz)):
            self.step(**kw)
            if cond():
                return
        raise AssertionError(f"not reached in {max_s} s: phase {self.bridge.phase}, mode {self.bridge.mode_name()}")

    def close(self):
        self.fleet.close()
        self.conn.close()


@pytest.fixture
def px4():
    h = Harness(PX4)
    yield h
    h.close()


@pytest.fixture
def ardupilot():
    h = Harness(ARDUPILOT)
    yield h
    h.close()


def phases_until_flying(h: Harness) -> list[str]:
    seen = ["connecting"]
    set_phase = h.bridge._set_phase

    def record(phase, now, detail=None):
        if phase != seen[-1]:
            seen.append(phase)
        set_phase(phase, now, detail)

    h.bridge._set_phase = record
    h.run_until(lambda: h.bridge.phase == "flying", max_s=20.0, setpoint_enu=(0.0, 0.0, 0.0))
    return seen


def fly(h: Harness, setpoint=(0.0, 0.0, 0.0)):
    h.run_until(lambda: h.bridge.phase == "flying", setpoint_enu=setpoint)


def local_position(h: Harness) -> np.ndarray:
    return h.ap.truth.p_local


def test_px4_takes_off_by_setpoints_then_flies_the_agents_accelerations(px4):
    h = px4
    phases = phases_until_flying(h)
    assert phases == ["connecting", "configuring", "prestream", "set_mode", "arming", "taking_off", "flying"]
    assert h.bridge.mode_name() == "OFFBOARD" and h.ap.armed
    assert local_position(h)[2] == pytest.approx(h.sc.mavlink.takeoff_altitude_m, abs=0.2)
    # the agent asks for 1 m/s^2 towards local north (+y ENU): the vehicle goes that way, nowhere else
    p0 = local_position(h).copy()
    for _ in range(30):
        h.step(setpoint_enu=(0.0, 1.0, 0.0))
    d = local_position(h) - p0
    assert d[1] > 0.3 and abs(d[0]) < 0.05 and abs(d[2]) < 0.1
    assert h.bridge.counters.setpoints_sent > 0 and h.bridge.counters.setpoints_rejected == 0


def test_ardupilot_guided_arm_takeoff_then_flies(ardupilot):
    h = ardupilot
    phases = phases_until_flying(h)
    assert phases == ["connecting", "configuring", "set_mode", "arming", "takeoff_cmd", "taking_off", "flying"]
    assert h.bridge.mode_name() == "GUIDED"
    # ArduPilot does not send ODOMETRY: the bridge asked, was refused, and flies on the pair instead
    assert h.bridge.telemetry_source == "attitude+position"
    p0 = local_position(h).copy()
    for _ in range(30):
        h.step(setpoint_enu=(-1.0, 0.0, 0.0))  # local west
    assert local_position(h)[0] - p0[0] < -0.3


def test_a_take_off_whose_ack_was_lost_is_carried_out_not_refused(ardupilot):
    """The ACK of ArduPilot's NAV_TAKEOFF lost on the link: the bridge sends it again, the vehicle already
    climbing answers FAILED (as ArduCopter does in the air), and the bridge sees by the telemetry that the
    first one took effect: it flies on instead of giving the vehicle up."""
    h = ardupilot
    ack = h.bridge._ack
    lost, later = [], []

    def lossy(msg, now):
        if msg.command == mav2.MAV_CMD_NAV_TAKEOFF:
            (later if lost else lost).append(msg.result)
            if len(lost) == 1 and not later:
                return
        ack(msg, now)

    h.bridge._ack = lossy
    fly(h)
    assert lost == [mav2.MAV_RESULT_ACCEPTED] and later == [mav2.MAV_RESULT_FAILED]


def _lose_the_take_off_ack_and_the_landed_state(h: Harness, landed_state_back_after_s: float) -> list[int]:
    """The NAV_TAKEOFF's first ACK lost, and every EXTENDED_SYS_STATE (the landed state, 1 Hz) from then on
    for ``landed_state_back_after_s``: the results of the NAV_TAKEOFFs the bridge heard."""
    ack, landed = h.bridge._ack, h.bridge._on_landed_state
    heard, lost_at = [], []

    def lossy_ack(msg, now):
        if msg.command == mav2.MAV_CMD_NAV_TAKEOFF and not lost_at:
            lost_at.append(now)
            return
        if msg.command == mav2.MAV_CMD_NAV_TAKEOFF:
            heard.append(msg.result)
        ack(msg, now)

    def lossy_landed(msg, now):
        if lost_at and now - lost_at[0] < landed_state_back_after_s:
            return
        landed(msg, now)

    h.bridge._ack, h.bridge._on_landed_state = lossy_ack, lossy_landed
    return heard


def test_a_refused_repeat_waits_for_the_telemetry_that_shows_the_first_took_effect(ardupilot):
    """As above, and the landed state that would show the climb lost too for 2 s (it comes at 1 Hz; the
    FAILED came 0.1 s after the repeat): the bridge waits for the telemetry instead of giving the vehicle
    up on the spot (one ArduPilot run in three over a 10 % lossy link did)."""
    h = ardupilot
    heard = _lose_the_take_off_ack_and_the_landed_state(h, 2.0)
    fly(h)
    assert heard == [mav2.MAV_RESULT_FAILED] and h.bridge.refused is None


def test_a_refused_repeat_whose_effect_never_shows_is_a_refusal(ardupilot):
    h = ardupilot
    heard = _lose_the_take_off_ack_and_the_landed_state(h, math.inf)
    with pytest.raises(BridgeError, match=r"take-off refused by the autopilot \(MAV_RESULT_FAILED\); it said "
                                          r"\"Takeoff: already flying\", and the telemetry did not show it carried out within 3 s"):
        fly(h)
    assert heard == [mav2.MAV_RESULT_FAILED]


def test_sensor_frame_is_the_vehicles_state_in_enu_flu(px4):
    h = px4
    fly(h)
    for _ in range(20):
        frames_out = h.step(setpoint_enu=(0.5, -0.5, 0.2))
    (f,) = frames_out
    tr = h.ap.truth  # the state the world integrated, in the vehicle's local ENU frame
    q = np.array([f.q_local_body.x, f.q_local_body.y, f.q_local_body.z, f.q_local_body.w])
    assert np.allclose(frames.quat_to_matrix(q), tr.R_local_body, atol=1e-5)  # float32 on the wire
    assert [f.v_local.x, f.v_local.y, f.v_local.z] == pytest.approx(tr.v_local.tolist(), abs=1e-5)
    assert [f.omega_body.x, f.omega_body.y, f.omega_body.z] == pytest.approx(tr.omega_body.tolist(), abs=1e-5)
    assert f.header.stamp_ns == int(h.sim.t * 1e6) * 1000  # the autopilot's clock: ODOMETRY's microseconds
    assert h.bridge.telemetry_source == "odometry"
    assert f.agent_id == 0 and f.header.frame_id == "mav0/base_link"


def test_target_vector_in_the_body_frame():
    h = Harness(PX4, target_local=(10.0, 0.0, 3.0))
    try:
        fly(h)
        (f,) = h.step(setpoint_enu=(0.0, 0.0, 0.0))
        tr = h.ap.truth
        want = tr.R_local_body.T @ (np.array([10.0, 0.0, 3.0]) - tr.p_local)
        assert f.has_target and [f.target.p_body.x, f.target.p_body.y, f.target.p_body.z] == pytest.approx(want.tolist(), abs=1e-4)
    finally:
        h.close()


def test_agent_silence_commands_hold_and_setpoints_resume_flight(px4):
    h = px4
    fly(h)
    assert h.bridge.counters.holds == 0
    h.run_until(lambda: h.bridge.phase == "holding", max_s=2.0)  # no setpoint for 0.5 s
    assert h.bridge.counters.holds == 1 and h.bridge.status(h.sim.t).holds == 1
    h.run_until(lambda: h.ap.custom_mode == PX4.hold_mode, max_s=1.0)
    h.run_until(lambda: h.bridge.mode_name() == "AUTO_LOITER", max_s=1.5)  # its next heartbeat says so
    held = local_position(h).copy()
    for _ in range(60):
        h.step()
    assert np.linalg.norm(local_position(h) - held) < 0.2  # it holds instead of repeating an acceleration
    h.run_until(lambda: h.ap.custom_mode == PX4.offboard_mode, max_s=2.0, setpoint_enu=(0.0, 0.0, 0.0))
    assert h.bridge.phase == "flying" and h.bridge.counters.holds == 1


@pytest.mark.parametrize("phase", ["set_mode", "arming", "taking_off"])
@pytest.mark.parametrize("stall_s", [0.5, 0.95, 1.2, 1.7])
def test_a_stalled_autopilot_is_not_taken_for_a_pilot(px4, phase, stall_s):
    """The autopilot's process stalls (its link unread, its heartbeat late) while the bridge starts it up:
    the commands it then answers all at once, and the heartbeats sent before them, must not read as a
    pilot's mode change or disarm (0.95 s in set_mode did, when the settling counted from the mode command
    alone and on the wall clock: the last heartbeat predated the arm just acknowledged); and a stall long
    enough to count as a lost link (1 s) must not strand the start-up step whose ACK came meanwhile (1.2
    and 1.7 s did: the bridge waited in 'arming' for ever)."""
    h = px4
    h.run_until(lambda: h.bridge.phase == phase, max_s=20.0, setpoint_enu=(0.0, 0.0, 0.0))
    h.stall_world(stall_s)
    h.run_until(lambda: h.bridge.phase == "flying", max_s=20.0, setpoint_enu=(0.0, 0.0, 0.0))
    for _ in range(60):
        h.step(setpoint_enu=(0.0, 0.0, 0.0))
    assert h.bridge.phase == "flying", h.bridge.detail


@pytest.mark.parametrize("flavour", [PX4, ARDUPILOT], ids=["px4", "ardupilot"])
def test_polled_when_due_the_bridge_takes_off_and_flies(flavour):
    """The bridge polled only when its own deadline says (as the link reader does, asking again after every
    message), with 30 Hz telemetry: it takes off and flies. A deadline of 'now + the stream period' that each
    message moved on starved poll in the start-up steps — PX4's take-off setpoints went out only on the
    other deadlines (the heartbeat's here; in a run the status's, 2 Hz), and the simulated PX4 failed over
    to AUTO_LOITER."""
    h = Harness(flavour, reader_schedule=True)
    try:
        h.run_until(lambda: h.bridge.phase == "flying", max_s=20.0, setpoint_enu=(0.0, 0.0, 0.0))
        for _ in range(60):
            h.step(setpoint_enu=(0.0, 0.0, 0.0))
        assert h.bridge.phase == "flying", h.bridge.detail
    finally:
        h.close()


def test_the_deadline_never_moves_later_until_poll_runs(px4):
    """In every phase from connecting to flying, asking next_deadline again a little later (messages handled,
    poll not run) never answers a later time: what is due stays due."""
    h = px4
    seen = set()
    for _ in range(int(20 * h.sc.run.sensor_rate_hz)):
        h.step(setpoint_enu=(0.0, 0.0, 0.0))
        t = h.sim.t + h.lag
        d = h.bridge.next_deadline(t)
        for dt in (0.01, 0.02, 0.04):
            if t + dt < d:
                assert h.bridge.next_deadline(t + dt) <= d, (h.bridge.phase, dt)
        seen.add(h.bridge.phase)
        if h.bridge.phase == "flying" and len(seen) > 4:
            break
    assert {"prestream", "taking_off", "flying"} <= seen, seen


def test_a_pilots_mode_change_stops_the_bridge_commanding(px4):
    h = px4
    fly(h)
    h.ap.set_mode(PX4_POSCTL, h.sim.t)  # the pilot flips the RC mode switch to Position
    h.run_until(lambda: h.bridge.phase == "pilot", max_s=3.0, setpoint_enu=(1.0, 0.0, 0.0))
    assert "POSCTL" in h.bridge.detail
    sent = h.bridge.counters.setpoints_sent
    for _ in range(60):
        h.step(setpoint_enu=(1.0, 0.0, 0.0))
    assert h.bridge.counters.setpoints_sent == sent  # not one more setpoint
    assert h.ap.custom_mode == PX4_POSCTL  # and it never switched back


def test_link_loss_stops_sensor_frames_and_is_reported(px4):
    h = px4
    fly(h)
    assert h.step(setpoint_enu=(0.0, 0.0, 0.0))
    h.silent = True
    got = []
    for _ in range(45):  # 1.5 s without a word from the autopilot
        got += h.step(setpoint_enu=(0.0, 0.0, 0.0))
    assert h.bridge.phase == "link_lost" and not h.bridge.link_ok
    assert "from the autopilot" in h.bridge.detail
    assert h.bridge.status(h.sim.t).link_ok is False
    h.silent = False
    h.run_until(lambda: h.bridge.link_ok, max_s=2.0, setpoint_enu=(0.0, 0.0, 0.0))
    assert h.step(setpoint_enu=(0.0, 0.0, 0.0))  # frames again


def test_the_bridge_streams_through_a_heartbeat_gap_and_the_vehicle_never_fails_over(px4):
    """The autopilot's messages stop for 3 s (a one-way loss, or drowned in hostile traffic) while it still
    hears the bridge: the bridge keeps streaming, PX4's offboard-loss failsafe (0.5 s) never fires, and the
    flight goes on when the link is back."""
    h = px4
    fly(h)
    h.silent = True
    for _ in range(36):  # 1.2 s: the link is declared lost
        h.step(setpoint_enu=(0.0, 0.0, 0.0))
    assert h.bridge.phase == "link_lost"
    sent = h.bridge.counters.setpoints_sent
    for _ in range(60):
        h.step(setpoint_enu=(0.0, 0.0, 0.0))
        assert h.ap.custom_mode == PX4_OFFBOARD
    assert h.bridge.phase == "link_lost"
    assert h.bridge.counters.setpoints_sent - sent >= 28  # every stream period the 30 Hz steps allow
    h.silent = False
    h.run_until(lambda: h.bridge.phase == "flying" and h.bridge.link_ok, max_s=2.0, setpoint_enu=(0.0, 0.0, 0.0))
    for _ in range(90):
        h.step(setpoint_enu=(0.0, 0.0, 0.0))
    assert h.bridge.phase == "flying" and h.bridge.counters.failsafes == 0


def test_after_its_own_failsafe_the_vehicle_is_flown_again_not_given_up(px4):
    """A link cut both ways: PX4 holds by its offboard-loss failsafe. That is the bridge's own silence, not a
    pilot: when the link is back the bridge switches to OFFBOARD again and the agent flies on. A pilot's mode
    change (another test) still hands the vehicle over."""
    h = px4
    fly(h)
    h.silent = h.deaf = True
    for _ in range(45):
        h.step(setpoint_enu=(0.0, 0.0, 0.0))
    assert h.ap.custom_mode == PX4_HOLD  # the failsafe fired
    h.silent = h.deaf = False
    h.run_until(lambda: h.ap.custom_mode == PX4_OFFBOARD, max_s=3.0, setpoint_enu=(0.0, 0.0, 0.0))
    for _ in range(90):  # past the mode's settling time: it is not taken for a pilot
        h.step(setpoint_enu=(0.0, 0.0, 0.0))
    assert h.bridge.phase == "flying" and h.ap.custom_mode == PX4_OFFBOARD
    assert h.bridge.counters.failsafes == 1 and h.bridge.status(h.sim.t).failsafes == 1


def hostile_datagrams(rng: np.random.Generator, sysid: int, genuine: bytes) -> list[bytes]:
    """What an attacker on the companion computer's network sends, signing off: random bytes, a genuine
    frame cut short, a foreign system's valid frames, and heartbeats spoofing the vehicle's own system id
    and autopilot component with another mode, disarmed."""
    foreign = mav2.MAVLink(None, srcSystem=200, srcComponent=1)
    spoof = mav2.MAVLink(None, srcSystem=sysid, srcComponent=mav2.MAV_COMP_ID_AUTOPILOT1)
    hb_foreign = foreign.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, 0, PX4_POSCTL, 0).pack(foreign)
    hb_spoof = spoof.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4,
                                      mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_POSCTL, mav2.MAV_STATE_ACTIVE).pack(spoof)
    return [rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes(),
            genuine[: int(rng.integers(2, len(genuine) - 1))], b"\xfd" + bytes(rng.integers(0, 256, 9, dtype=np.uint8)),
            hb_foreign, hb_spoof]


@pytest.mark.parametrize("flavour", [PX4, ARDUPILOT], ids=["px4", "ardupilot"])
def test_hostile_traffic_on_the_link_is_counted_and_never_heard(flavour):
    """Five hostile datagrams per frame (30 Hz) for 5 s from another address, unsigned: the bridge stays
    flying, keeps its link, hears every heartbeat of its autopilot, counts the traffic as foreign, and never
    sends the attacker anything (it answers only the autopilot it locked onto)."""
    h = Harness(flavour)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind(("127.0.0.1", 0))
    attacker.setblocking(False)
    try:
        fly(h)
        assert h.bridge.peer == "{}:{}".format(*h.fleet.socks[0].getsockname())
        rng = np.random.default_rng(7)
        enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        genuine = enc.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, 0, 0, 0).pack(enc)
        target = h.conn.port.getsockname()
        foreign0, hb0, sent = h.bridge.counters.foreign, h.bridge.tm.heartbeats, 0
        for _ in range(150):
            for d in hostile_datagrams(rng, 1, genuine):
                attacker.sendto(d, target)
                sent += 1
            h.step(setpoint_enu=(0.2, 0.0, 0.0))
            assert h.bridge.phase == "flying" and h.bridge.link_ok
        assert h.bridge.counters.foreign - foreign0 == sent
        assert h.bridge.tm.heartbeats - hb0 >= 4  # 1 Hz, none lost
        assert h.ap.custom_mode == flavour.offboard_mode
        with pytest.raises(BlockingIOError):
            attacker.recvfrom(65535)  # not one datagram came back
    finally:
        attacker.close()
        h.close()


def test_a_datagram_cut_short_costs_nothing_of_the_next_one(px4):
    """pymavlink's parser keeps a partial frame across reads; the link parses each datagram on its own, so a
    fragment (even from the autopilot's own address) never swallows the genuine message after it."""
    h = px4
    fly(h)
    ap = h.fleet.socks[0]
    target = h.conn.port.getsockname()
    enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    hb0, malformed0 = h.bridge.tm.heartbeats, h.bridge.counters.malformed
    for _ in range(20):
        hb = enc.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4,
                                  mav2.MAV_MODE_FLAG_SAFETY_ARMED | mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                  PX4_OFFBOARD, mav2.MAV_STATE_ACTIVE).pack(enc)
        ap.sendto(hb[:10], target)  # the first 10 bytes of a frame, then a whole one
        ap.sendto(hb, target)
        drain(h.link, h.bridge, h.sim.t)
    assert h.bridge.tm.heartbeats - hb0 == 20
    assert h.bridge.counters.malformed - malformed0 == 20 and h.link.fragments == 20


def test_non_finite_or_huge_setpoints_never_reach_the_autopilot(px4):
    h = px4
    fly(h)
    sent = h.bridge.counters.setpoints_sent
    sp = pb.Setpoint(agent_id=0, frame=pb.SETPOINT_FRAME_LOCAL)
    sp.accel.x = math.nan
    h.bridge.on_setpoint(sp, h.sim.t)
    sp.accel.x, sp.accel.y = math.inf, 0.0
    h.bridge.on_setpoint(sp, h.sim.t)
    assert h.bridge.counters.setpoints_rejected == 2 and h.bridge.counters.setpoints_sent == sent
    sp.accel.x, sp.accel.y = 100.0, 0.0  # clamped to a_max
    h.bridge.on_setpoint(sp, h.sim.t)
    assert np.linalg.norm(h.bridge.sp_ned) == pytest.approx(h.bridge.cfg.a_max)
    h.step()
    assert h.ap.sp_target.kind == "accel" and np.linalg.norm(h.ap.sp_target.vec) == pytest.approx(h.bridge.cfg.a_max, rel=1e-6)


def test_refused_arming_is_one_line_naming_the_vehicle(px4):
    h = px4
    h.ap.prearm_failure = "Battery low"
    with pytest.raises(BridgeError, match=r"vehicle 0 \(system 1\): arming refused by the autopilot \(MAV_RESULT_DENIED\)"):
        h.run_until(lambda: False, max_s=10.0)
    assert not h.ap.armed


def test_not_a_multicopter_is_refused():
    conn_port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{conn_port}")
    b = Bridge(BridgeConfig(0), conn, 0.0)
    enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = enc.heartbeat_encode(mav2.MAV_TYPE_FIXED_WING, mav2.MAV_AUTOPILOT_PX4, 0, 0, mav2.MAV_STATE_STANDBY)
    hb.pack(enc)
    try:
        with pytest.raises(BridgeError, match="not a multicopter"):
            b.on_mavlink(hb, 0.0)
    finally:
        conn.close()


def test_no_heartbeat_times_out():
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{free_udp_port()}")
    b = Bridge(BridgeConfig(0, heartbeat_timeout_s=2.0), conn, 0.0)
    try:
        b.poll(1.9)
        with pytest.raises(BridgeError, match="no heartbeat from an autopilot within 2 s"):
            b.poll(2.1)
    finally:
        conn.close()


def test_garbage_and_other_systems_on_the_link_are_counted_not_fatal():
    h = Harness(PX4, agents=2)
    try:
        h.step()
        assert h.bridge.sysid == 1
        # vehicle 2 (system 2) talks on the same link; so does a radio with garbage bytes
        other = h.fleet.vehicles[1]
        other.mav.file.peers.append(h.conn.port.getsockname())
        h.fleet.telemetry(h.sim, h.sim.t)
        h.fleet.socks[0].sendto(b"\xfd\x09\x00\x00garbage-garbage" + bytes(range(40)), h.conn.port.getsockname())
        for _ in range(3):
            h.step()
        c = h.bridge.counters
        assert c.foreign > 0 and c.malformed > 0
        assert h.bridge.phase != "connecting" and h.bridge.sysid == 1
    finally:
        h.close()


def test_sequence_gaps_count_as_dropped(px4):
    h = px4
    h.step()
    enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    drops = []
    for seq in (10, 11, 15):  # 12, 13 and 14 lost on the way
        enc.seq = seq
        hb = enc.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, 0, 0, mav2.MAV_STATE_STANDBY)
        (msg,) = h.conn.mav.parse_buffer(hb.pack(enc))
        h.bridge.on_mavlink(msg, h.sim.t)
        drops.append(h.bridge.counters.dropped)
    assert drops[1] - drops[0] == 0 and drops[2] - drops[1] == 3
    assert h.bridge.status(h.sim.t).mavlink_dropped == h.bridge.counters.dropped


def test_sensor_frame_from_attitude_and_position_when_there_is_no_odometry(ardupilot):
    h = ardupilot
    fly(h)
    for _ in range(10):
        frames_out = h.step(setpoint_enu=(0.3, 0.2, 0.0))
    (f,) = frames_out
    tr = h.ap.truth
    q = np.array([f.q_local_body.x, f.q_local_body.y, f.q_local_body.z, f.q_local_body.w])
    assert np.allclose(frames.quat_to_matrix(q), tr.R_local_body, atol=1e-5)
    assert [f.v_local.x, f.v_local.y, f.v_local.z] == pytest.approx(tr.v_local.tolist(), abs=1e-5)
    assert f.header.stamp_ns == int(h.sim.t * 1000) * 1_000_000  # ATTITUDE_QUATERNION's whole milliseconds


def test_no_arm_waits_for_the_pilot_then_flies():
    """--no-arm: the bridge arms nothing; a pilot arms, takes off and switches to OFFBOARD (possible because
    the bridge streams hold setpoints meanwhile); from then on the agent flies the vehicle."""
    from mavswarm.wire.flavours.px4 import OFFBOARD as PX4_OFFBOARD

    h = Harness(PX4, arm=False)
    try:
        h.run_until(lambda: h.bridge.phase == "waiting_pilot", max_s=3.0)
        for _ in range(60):
            h.step(setpoint_enu=(0.0, 0.0, 0.0))
        assert not h.ap.armed and h.bridge.counters.setpoints_sent > 0  # hold setpoints, no commands
        h.ap.arm(True, force=False, now=h.sim.t)  # the pilot
        h.ap.takeoff(float("nan"))
        h.run_until(lambda: h.ap.takeoff_alt is None and h.ap.truth.p_local[2] > 2.8, max_s=15.0, setpoint_enu=(0.0, 0.0, 0.0))
        assert h.ap.set_mode(PX4_OFFBOARD, h.sim.t) == mav2.MAV_RESULT_ACCEPTED  # needs the streamed setpoints
        h.run_until(lambda: h.bridge.phase == "flying", max_s=3.0, setpoint_enu=(0.0, 0.0, 0.0))
        p0 = local_position(h).copy()
        for _ in range(30):
            h.step(setpoint_enu=(1.0, 0.0, 0.0))
        assert local_position(h)[0] - p0[0] > 0.3
    finally:
        h.close()


@pytest.mark.parametrize("same_key", [True, False])
def test_signed_link(same_key):
    """With a key on both sides the bridge flies; with another key on the bridge it hears nothing it may
    trust, never commands the vehicle, and says so."""
    import hashlib

    h = Harness(PX4, heartbeat_timeout_s=3.0)
    try:
        key = hashlib.sha256(b"swarm").digest()
        for v in h.fleet.vehicles:
            v.mav.signing.secret_key, v.mav.signing.sign_outgoing = key, True
            v.mav.signing.timestamp = 1
        h.conn.setup_signing(key if same_key else hashlib.sha256(b"other").digest(), sign_outgoing=True)
        if same_key:
            fly(h)
            assert h.ap.armed
        else:
            with pytest.raises(BridgeError, match="no heartbeat"):
                h.run_until(lambda: False, max_s=5.0)
            assert h.bridge.counters.malformed > 0 and h.conn.mav.signing.badsig_count > 0
            # only the bridge's heartbeats went out, and the vehicle refused them: wrongly signed
            assert not h.ap.armed and h.ap.counters.rx == h.ap.counters.malformed > 0
    finally:
        h.close()


def test_simulated_autopilot_counts_garbage_and_other_systems():
    h = Harness(PX4)
    try:
        h.step()
        ap_addr = h.fleet.socks[0].getsockname()
        h.conn.port.sendto(b"\xfe\x05garbage" + bytes(range(30)), ap_addr)
        enc = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        arm_for_5 = enc.command_long_encode(5, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        h.conn.port.sendto(arm_for_5.pack(enc), ap_addr)
        h.step()
        c = h.ap.counters
        assert c.malformed >= 1 and c.foreign == 1 and not h.ap.armed
        h.run_until(lambda: h.bridge.phase == "flying", max_s=20.0, setpoint_enu=(0.0, 0.0, 0.0))  # none of it fatal
    finally:
        h.close()


def test_own_camera_frames_carry_the_detectors_neighbours_at_the_autopilots_clock():
    """--camera SOURCE: a rendered image of a neighbour's cube in front of the MAV goes through the detector;
    the SensorFrame carries its centre in the body frame, stamped in the autopilot's clock at capture."""
    from mavswarm.camera import CameraModel
    from mavswarm.vehicle.camera import CameraConfig, CameraSource
    from mavswarm.world.render import CameraRenderer, Look, body_panels

    h = Harness(PX4, camera="/dev/video0")
    try:
        fly(h)
        cam = CameraModel.from_fov(90.0, 480)
        got = []
        src = CameraSource(CameraConfig("/dev/video0", cam), lambda nb, t: got.append((nb, t)))
        # the front camera (axis +x body): a neighbour 1.6 m ahead, 0.3 m left, 0.2 m up, yawed 0.4 rad
        x_nb = np.array([1.6, 0.3, 0.2])
        yaw = 0.4
        R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        B = src.rig.bases[0]  # camera rows in the body frame
        img = CameraRenderer(cam, Look(), 1).render(B, np.zeros(3), [body_panels(x_nb, R, 0.3, 0.2, 50 / 122)],
                                                     rng=np.random.default_rng(0))
        t_cap = h.sim.t
        nb = src.run_once(img, t_cap)
        assert nb.shape == (1, 3) and np.linalg.norm(nb[0] - x_nb) < 0.03
        h.bridge.on_camera(got[0][0], got[0][1], t_cap)
        frames = h.step(setpoint_enu=(0.0, 0.0, 0.0), detections=False)
        mine = [f for f in frames if f.neighbours_p_body]
        assert len(mine) == 1
        assert np.allclose(np.reshape(mine[0].neighbours_p_body, (-1, 3)), nb)
        att_ms = h.bridge.tm.att_hist[-1][0]
        assert abs(mine[0].header.stamp_ns * 1e-6 - att_ms) < 1e3 / 30 + 5  # within a frame of the newest state
        with pytest.raises(Exception, match="480 x 480"):
            src.run_once(np.zeros((240, 320), np.uint8), t_cap)
    finally:
        h.close()


def test_own_camera_that_cannot_be_opened_is_one_line(tmp_path):
    from tests.conftest import run_cli

    r = run_cli("vehicle", "--id", "0", "--mavlink", "udpin:127.0.0.1:1", "--camera", str(tmp_path / "none.avi"),
                "--heartbeat-timeout", "1", "--connect", "tcp/127.0.0.1:1")
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "none.avi" in lines[0], r.stderr
