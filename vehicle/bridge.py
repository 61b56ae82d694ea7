"""The vehicle bridge's core, free of Zenoh and of threads (DESIGN.md section 8).

``Bridge`` sits between one MAV's autopilot (a pymavlink connection, passed in) and its agent: it turns
the autopilot's telemetry plus the camera's detections into the agent's ``SensorFrame`` (NED/FRD ->
ENU/FLU), and the agent's acceleration ``Setpoint`` into SET_POSITION_TARGET_LOCAL_NED (ENU -> NED,
clamped to a_max). Around that it runs the flight's life: wait for the heartbeat, request telemetry
(SET_MESSAGE_INTERVAL), take off in the flavour's way (PX4: stream setpoints, OFFBOARD, arm, climb by
setpoints; ArduPilot: GUIDED, arm, NAV_TAKEOFF), fly, hold when the agent falls silent, stop commanding
when a pilot changes the mode, and say when the link is lost.

Time comes in as arguments (``now``: seconds on any monotonic clock), so tests drive it with their own.
Everything that goes wrong in a way the user must fix raises :class:`BridgeError` (one line).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from mavswarm.wire import frames, pb
from mavswarm.wire.flavours import Flavour, Step, flavour_of_autopilot
from mavswarm.wire.mavlink import ACCEL_ONLY, MULTICOPTERS, POSITION_ONLY, mav2

log = logging.getLogger("mavswarm.vehicle")

COMMAND_RETRY_S = 1.0  # [s] a command not acknowledged is sent again after this
COMMAND_TRIES = 5  # a 10 % lossy link loses a command or its ACK 1 time in 5: 5 tries fail 1 in 3 000
EFFECT_WAIT_S = 3.0  # [s] a refused repeat is judged by telemetry this long (the landed state comes at 1 Hz)
MODE_SETTLE_S = 1.5  # [s] after a mode command, the heartbeat may still show the old mode
PRESTREAM_S = 1.0  # [s] Step.PRESTREAM: setpoints streamed before the offboard mode is asked for
CLIMB_SPEED = 1.0  # [m/s] Step.CLIMB_BY_SETPOINTS: take-off by position setpoints
ALT_TOLERANCE = 0.1  # [m] take-off done when this close to the take-off altitude ...
REST_SPEED = 0.1  # [m/s] ... and this slow
PAIR_MS = 5.0  # [ms] telemetry this close to a camera frame's stamp (or newer) is of its instant


class Phase(StrEnum):
    """Where the bridge is in the flight's life (VehicleStatus.phase); each has its handler in ``Bridge.poll``."""

    CONNECTING = "connecting"  # waiting for the autopilot's heartbeat
    CONFIGURING = "configuring"  # telemetry asked for, waiting for attitude and position
    WAITING_PILOT = "waiting_pilot"  # --no-arm: a pilot arms, takes off and switches to the offboard mode
    PRESTREAM = "prestream"  # the start-up steps (Flavour.startup) ...
    SET_MODE = "set_mode"
    ARMING = "arming"
    TAKEOFF_CMD = "takeoff_cmd"
    TAKING_OFF = "taking_off"  # ... the last: climbing to the take-off altitude
    FLYING = "flying"  # the agent's setpoints reach the vehicle
    HOLDING = "holding"  # the agent fell silent: the vehicle holds until it speaks again
    LINK_LOST = "link_lost"
    PILOT = "pilot"  # someone else took the vehicle: the bridge commands it no more
    STOPPED = "stopped"


# the phase each start-up step is taken in
STEP_PHASE = {Step.PRESTREAM: Phase.PRESTREAM, Step.SET_MODE: Phase.SET_MODE, Step.ARM: Phase.ARMING,
              Step.TAKEOFF_COMMAND: Phase.TAKEOFF_CMD, Step.CLIMB_BY_SETPOINTS: Phase.TAKING_OFF, Step.CLIMB: Phase.TAKING_OFF}
STARTUP = frozenset(STEP_PHASE.values())
COMMANDING = STARTUP | {Phase.FLYING, Phase.HOLDING}
# a step that is done when its command is acknowledged
STEP_COMMAND = {Phase.SET_MODE: mav2.MAV_CMD_DO_SET_MODE, Phase.ARMING: mav2.MAV_CMD_COMPONENT_ARM_DISARM,
                Phase.TAKEOFF_CMD: mav2.MAV_CMD_NAV_TAKEOFF}


class BridgeError(Exception):
    """Something the user must fix: no heartbeat, not a multicopter, a refused command, ..."""


@dataclass(frozen=True)
class BridgeConfig:
    agent_id: int
    flavour: Flavour | None = None  # None: whatever the heartbeat says (any registered flavour)
    takeoff_altitude_m: float = 3.0
    arm: bool = True  # False (--no-arm): a pilot arms, takes off and switches to OFFBOARD/GUIDED
    a_max: float = 3.5  # [m/s^2] setpoints are clamped to this norm
    setpoint_timeout_s: float = 0.5  # agent silent this long -> hold
    heartbeat_timeout_s: float = 30.0  # at start
    link_timeout_s: float = 1.0  # autopilot silent (heartbeat and telemetry) this long -> link lost
    stream_period_s: float = 0.05  # setpoints reach the autopilot at >= 20 Hz
    camera_rate_hz: float = 30.0
    camera: str = "world"  # "world": detections from <ns>/agent/<i>/camera/detections; "none": own state only;
    # anything else: the MAV's own camera (vehicle.camera, --camera SOURCE), fed through on_camera()
    sysid: int | None = None  # insist on this autopilot system id
    target_local: tuple[float, float, float] | None = None  # [m] the goal in the vehicle's local ENU frame
    epoch: int = 0  # stamped on every SensorFrame: the bridge's session (pb.SensorFrame.epoch), announced by its node


@dataclass
class Counters:
    rx: int = 0
    tx: int = 0
    malformed: int = 0
    foreign: int = 0
    frames: int = 0
    setpoints_sent: int = 0
    setpoints_rejected: int = 0
    unpaired: int = 0  # camera frames sent without telemetry of their instant (it came too late)
    dropped: int = 0  # messages from the autopilot lost on the link (sequence gaps)
    holds: int = 0  # times the agent fell silent in flight and the vehicle was told to hold
    failsafes: int = 0  # times the autopilot held by its own failsafe while the link was down, and flew on


@dataclass
class _Pending:
    """A COMMAND_LONG waiting for its COMMAND_ACK."""

    command: int
    params: tuple[float, ...]
    what: str
    sent_at: float
    tries: int = 1


@dataclass
class _Refused:
    """A repeated command the autopilot refused: the first try may have been carried out with its ACK lost
    (ArduPilot answers a second NAV_TAKEOFF in the air with FAILED). Judged by the telemetry until ``until``:
    carried out once the telemetry shows it, refused if it never does."""

    pending: _Pending
    why: str
    until: float


@dataclass
class Telemetry:
    armed: bool = False
    custom_mode: int | None = None
    landed_state: int = mav2.MAV_LANDED_STATE_UNDEFINED
    heartbeat_rx: float = -math.inf
    heartbeats: int = 0  # received so far
    any_rx: float = -math.inf  # newest message of any kind from the autopilot
    # the last samples, to pair a camera frame with the state of its instant:
    # attitude (time_boot_ms, q_wxyz body FRD -> local NED, rates FRD, rx time), position (ms, p_ned, v_ned, rx)
    att_hist: deque = field(default_factory=lambda: deque(maxlen=16))
    pos_hist: deque = field(default_factory=lambda: deque(maxlen=16))

    @property
    def known(self) -> bool:
        """Attitude and position have both arrived."""
        return bool(self.att_hist) and bool(self.pos_hist)

    @property
    def att_ms(self) -> float:
        return self.att_hist[-1][0] if self.att_hist else 0.0

    @property
    def att_rx(self) -> float:
        return self.att_hist[-1][3] if self.att_hist else -math.inf

    @property
    def pos_rx(self) -> float:
        return self.pos_hist[-1][3] if self.pos_hist else -math.inf

    @property
    def p_ned(self) -> np.ndarray:
        return np.array(self.pos_hist[-1][1])

    @property
    def v_ned(self) -> np.ndarray:
        return np.array(self.pos_hist[-1][2])


def _nearest(hist: deque, ms: float):
    """The sample of ``hist`` whose time_boot_ms is nearest ``ms``."""
    return min(hist, key=lambda h: abs(h[0] - ms))


class Bridge:
    def __init__(self, cfg: BridgeConfig, conn, now: float):
        """``conn``: a pymavlink connection (``mavutil.mavlink_connection``); only ``conn.mav`` is used to send."""
        self.cfg = cfg
        self.conn = conn
        self.fl: Flavour | None = cfg.flavour
        self.sysid: int | None = cfg.sysid
        self.tm = Telemetry()
        self.counters = Counters()
        self.phase = Phase.CONNECTING
        self.detail = ""
        self.t_start = now
        self.t_phase = now
        self.pending: _Pending | None = None
        self.refused: _Refused | None = None
        self.expected_mode: int | None = None
        self.mode_cmd_at = -math.inf
        self.mode_cmd_hb = 0  # heartbeats received when the last mode or arm command went out
        self.last_hb_sent = -math.inf
        self.last_stream = -math.inf
        self.last_poll = -math.inf
        self.sp_ned: tuple[float, float, float] | None = None  # newest agent acceleration, NED [m/s^2]
        self.sp_rx = -math.inf
        self.sp_tick = -1
        self.climb_z: float | None = None  # Step.CLIMB_BY_SETPOINTS: the position setpoint's altitude, climbing [m up]
        self.hold_xy: np.ndarray | None = None
        self.link_ok = False
        self.ages_ms: deque[float] = deque(maxlen=4096)
        self.last_text = ""  # the autopilot's newest STATUSTEXT (named when it refuses a command)
        self.last_frame_pos_rx = -math.inf
        self._phase_before_loss = Phase.CONFIGURING
        self._step = -1  # the start-up step (index into the flavour's startup) under way
        self._mode_at_loss: int | None = None
        self._gap_point: np.ndarray | None = None  # [m] NED: where the vehicle is held while the link is down
        self.pending_det: pb.CameraDetections | None = None
        self.camera_frames = 0  # frames of the MAV's own camera (on_camera)
        self._last_seq: dict[int, int] = {}
        self.frames_out: list[pb.SensorFrame] = []
        self.t_intervals = now
        self.telemetry_source = ""  # "odometry?" (asked), "odometry" or "attitude+position"
        self.peer = ""  # the autopilot's address the link is locked to (UDP), once heard

    # ---- small helpers -----------------------------------------------------------------------------

    @property
    def commanding(self) -> bool:
        """True while the bridge sends the vehicle setpoints or commands."""
        return self.phase in COMMANDING

    def _set_phase(self, phase: Phase, now: float, detail: str | None = None) -> None:
        if phase != self.phase:
            log.info("vehicle %d: %s -> %s%s", self.cfg.agent_id, self.phase, phase, f" ({detail})" if detail else "")
        self.phase, self.t_phase = phase, now
        if detail is not None:
            self.detail = detail

    def _send(self, msg) -> None:
        self.conn.mav.send(msg)
        self.counters.tx += 1

    def _command(self, command: int, params: tuple[float, ...], what: str, now: float) -> None:
        p = tuple(params) + (0.0,) * (7 - len(params))
        self._send(self.conn.mav.command_long_encode(self.sysid, mav2.MAV_COMP_ID_AUTOPILOT1, command, 0, *p))
        self.pending = _Pending(command, p, what, now)
        self.refused = None  # (a new command: whatever a refused one did no longer decides anything)
        self._changes_state(command, now)

    def _changes_state(self, command: int, now: float) -> None:
        """A command that changes what the heartbeat reports went out (or out again): until it settled, a
        heartbeat that disagrees may predate it (see _check_pilot)."""
        if command in (mav2.MAV_CMD_DO_SET_MODE, mav2.MAV_CMD_COMPONENT_ARM_DISARM):
            self.mode_cmd_at, self.mode_cmd_hb = now, self.tm.heartbeats

    def _set_mode(self, mode: int, what: str, now: float) -> None:
        self.expected_mode = mode
        self._command(mav2.MAV_CMD_DO_SET_MODE, self.fl.set_mode_params(mode), what, now)

    def mode_name(self) -> str:
        if self.tm.custom_mode is None or self.fl is None:
            return ""
        return self.fl.mode_name(self.tm.custom_mode)

    def _fail(self, why: str) -> None:
        raise BridgeError(f"vehicle {self.cfg.agent_id}{'' if self.sysid is None else f' (system {self.sysid})'}: {why}")

    # ---- inputs ------------------------------------------------------------------------------------

    def heard_from(self, peer: str) -> None:
        """The link now hears and answers only the autopilot at ``peer`` (vehicle.link)."""
        self.peer = peer
        log.info("vehicle %d: autopilot system %s at %s; anything else on the link is ignored", self.cfg.agent_id,
                 self.sysid, peer)

    def on_mavlink(self, msg, now: float) -> None:
        self.counters.rx += 1
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters.malformed += 1
            return
        src = msg.get_srcSystem()
        if self.sysid is None:
            if mtype == "HEARTBEAT" and msg.get_srcComponent() == mav2.MAV_COMP_ID_AUTOPILOT1 \
                    and msg.autopilot != mav2.MAV_AUTOPILOT_INVALID:
                self.sysid = src
            else:  # before the autopilot's heartbeat: nothing to act on yet
                return
        if src != self.sysid:
            self.counters.foreign += 1
            return
        # sequence gaps per component: messages lost on the link
        comp, seq = msg.get_srcComponent(), msg.get_seq()
        last = self._last_seq.get(comp)
        if last is not None:
            self.counters.dropped += (seq - last - 1) % 256
        self._last_seq[comp] = seq
        self.tm.any_rx = now
        handler = self._MESSAGE_HANDLERS.get(mtype)
        if handler is not None:
            getattr(self, handler)(msg, now)

    # ---- one handler per MAVLink message (on_mavlink) ----------------------------------------------

    def _on_heartbeat(self, msg, now: float) -> None:
        if msg.get_srcComponent() == mav2.MAV_COMP_ID_AUTOPILOT1:
            self._heartbeat(msg, now)

    def _on_attitude(self, msg, now: float) -> None:
        if self.telemetry_source == "odometry":
            return
        q = (msg.q1, msg.q2, msg.q3, msg.q4)
        n = math.sqrt(sum(c * c for c in q))
        if not math.isfinite(n) or abs(n - 1.0) > 1e-2:
            self.counters.malformed += 1
            return
        self.tm.att_hist.append((msg.time_boot_ms, tuple(c / n for c in q), (msg.rollspeed, msg.pitchspeed, msg.yawspeed), now))
        self._try_pending(now)

    def _on_position(self, msg, now: float) -> None:
        if self.telemetry_source == "odometry":
            return
        p, v = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)
        if not all(map(math.isfinite, p + v)):
            self.counters.malformed += 1
            return
        self.tm.pos_hist.append((msg.time_boot_ms, p, v, now))
        self._try_pending(now)

    def _on_landed_state(self, msg, now: float) -> None:
        self.tm.landed_state = msg.landed_state

    def _on_statustext(self, msg, now: float) -> None:
        log.info("vehicle %d autopilot: %s", self.cfg.agent_id, msg.text)
        self.last_text = msg.text

    def _odometry(self, msg, now: float) -> None:
        """ODOMETRY in the local NED frame, body FRD child frame (PX4's): one sample of attitude, rates,
        position and velocity (the velocity in the child frame, as MAVLink specifies)."""
        tm = self.tm
        if msg.frame_id not in (mav2.MAV_FRAME_LOCAL_NED, mav2.MAV_FRAME_LOCAL_FRD) or msg.child_frame_id != mav2.MAV_FRAME_BODY_FRD:
            self.counters.malformed += 1
            return
        q = tuple(msg.q)
        p = (msg.x, msg.y, msg.z)
        v_body = (msg.vx, msg.vy, msg.vz)
        w = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        n = math.sqrt(sum(c * c for c in q))
        if not (all(map(math.isfinite, p + v_body)) and math.isfinite(n) and abs(n - 1.0) < 1e-2):
            self.counters.malformed += 1
            return
        q = tuple(c / n for c in q)
        # v_ned = R_ned_frd v_frd, R from the quaternion (w, x, y, z)
        v = frames.quat_rotate((q[1], q[2], q[3], q[0]), v_body)
        ms = msg.time_usec * 1e-3
        if self.telemetry_source != "odometry":
            self.telemetry_source = "odometry"
            log.info("vehicle %d: telemetry from ODOMETRY", self.cfg.agent_id)
            # the companion link does not need the pair any more (PX4 streams both by default)
            for mid in (mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
                self._interval(mid, -1)
        tm.att_hist.append((ms, q, w, now))
        tm.pos_hist.append((ms, p, v, now))
        self._try_pending(now)

    def _heartbeat(self, msg, now: float) -> None:
        tm = self.tm
        if self.fl is None:
            self.fl = flavour_of_autopilot(msg.autopilot)
            if self.fl is None:
                self._fail(f"autopilot type {msg.autopilot} is of no known flavour (use --flavour)")
        elif self.phase == Phase.CONNECTING and flavour_of_autopilot(msg.autopilot) not in (None, self.fl):
            self._fail(f"--flavour {self.fl.name}, but the heartbeat says autopilot {msg.autopilot} "
                       f"({flavour_of_autopilot(msg.autopilot).name})")
        if msg.type not in MULTICOPTERS:
            self._fail(f"MAV_TYPE {msg.type} is not a multicopter; the swarm rules fly multicopters only")
        tm.armed = bool(msg.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED)
        tm.custom_mode = msg.custom_mode
        tm.heartbeat_rx = now
        tm.heartbeats += 1
        if not self.link_ok:
            self.link_ok = True
            if self.phase == Phase.LINK_LOST:
                self._set_phase(self._phase_before_loss, now, "link back")
                self._send_step_command(now)
                self._recover_from_failsafe(now)
        if self.phase == Phase.CONNECTING:
            self.conn.mav.srcSystem = self.sysid
            self._set_phase(Phase.CONFIGURING, now, f"{self.fl.name} autopilot, system {self.sysid}")
            self._request_intervals(now)
        self._check_pilot(now)

    def _recover_from_failsafe(self, now: float) -> None:
        """The link came back and the vehicle is in the flavour's hold mode, which it was not in when the link
        was lost: that is the autopilot's own failsafe for a silent link (PX4 holds after COM_OF_LOSS_T
        without setpoints), not a pilot — fly on in the offboard mode instead of giving the vehicle up. A
        pilot's other modes, or a disarm, still hand the vehicle over (_check_pilot)."""
        fl, tm = self.fl, self.tm
        if (self.phase in (Phase.FLYING, Phase.TAKING_OFF) and self.expected_mode == fl.offboard_mode and tm.armed
                and tm.custom_mode == fl.hold_mode and self._mode_at_loss != fl.hold_mode):
            self.counters.failsafes += 1
            log.warning("vehicle %d: the autopilot held while the link was down (its failsafe): back to %s",
                        self.cfg.agent_id, fl.mode_name(fl.offboard_mode))
            if fl.stream_before_offboard and self.sp_ned is not None and now - self.sp_rx < self.cfg.setpoint_timeout_s:
                self._stream_accel(now)
            self._set_mode(fl.offboard_mode, "mode change back to " + fl.mode_name(fl.offboard_mode), now)
            self.pending = None  # a refusal is not fatal: the vehicle holds, and the next link-back tries again

    def _stream_through_gap(self, now: float) -> None:
        """The autopilot fell silent, but it may still hear us (a one-way loss, or its messages drowned in
        hostile traffic): keep streaming what the phase before the loss streamed, so that the offboard-loss
        failsafe does not fire because of the bridge's own silence — the agent's accelerations while they are
        fresh, else the position where the vehicle was when the link went."""
        before = self._phase_before_loss
        if before not in (Phase.FLYING, Phase.TAKING_OFF, Phase.PRESTREAM, Phase.SET_MODE, Phase.ARMING) \
                or self._gap_point is None or now - self.last_stream < self.cfg.stream_period_s:
            return
        if before == Phase.FLYING and self.sp_ned is not None and now - self.sp_rx < self.cfg.setpoint_timeout_s:
            self._stream_accel(now)
        elif self.fl.stream_before_offboard or before == Phase.FLYING:
            self._stream_position(self._gap_point, now)

    def _interval(self, mid: int, interval_us: float) -> None:
        self._send(self.conn.mav.command_long_encode(self.sysid, mav2.MAV_COMP_ID_AUTOPILOT1,
                                                     mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, interval_us, 0, 0, 0, 0, 0))

    def _request_intervals(self, now: float) -> None:
        """ODOMETRY at the camera rate (attitude, position, velocity and rates in one message, microsecond
        stamps: half the messages to parse); EXTENDED_SYS_STATE at 5 Hz. An autopilot that refuses ODOMETRY
        or does not send it within a second gets the pair ATTITUDE_QUATERNION + LOCAL_POSITION_NED."""
        self._interval(mav2.MAVLINK_MSG_ID_ODOMETRY, 1e6 / self.cfg.camera_rate_hz)
        self._interval(mav2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2e5)
        self.t_intervals = now
        self.telemetry_source = "odometry?"

    def _fall_back_to_attitude_and_position(self, now: float, why: str) -> None:
        log.info("vehicle %d: %s: asking for ATTITUDE_QUATERNION and LOCAL_POSITION_NED", self.cfg.agent_id, why)
        for mid in (mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
            self._interval(mid, 1e6 / self.cfg.camera_rate_hz)
        self.telemetry_source = "attitude+position"
        self.t_intervals = now

    def _ack(self, msg, now: float) -> None:
        if msg.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            if msg.result != mav2.MAV_RESULT_ACCEPTED and self.telemetry_source == "odometry?":
                self._fall_back_to_attitude_and_position(now, "ODOMETRY refused")
            return
        p = self.pending
        if p is None or msg.command != p.command:
            return
        self.pending = None
        if msg.result == mav2.MAV_RESULT_IN_PROGRESS:
            self.pending = p
            return
        if msg.result != mav2.MAV_RESULT_ACCEPTED:
            result = mav2.enums["MAV_RESULT"][msg.result].name if msg.result in mav2.enums["MAV_RESULT"] else str(msg.result)
            said = f'; it said "{self.last_text}"' if self.last_text else ""
            why = f"{p.what} refused by the autopilot ({result}){said}"
            if p.tries == 1:
                self._fail(why)
            # a repeat, refused perhaps because the first one did it: the telemetry tells (see _judge_refused)
            self.refused = _Refused(p, why, now + EFFECT_WAIT_S)
            self._judge_refused(now)
            return
        self._carried_out(p.command, now)

    def _carried_out(self, command: int, now: float) -> None:
        if STEP_COMMAND.get(self.phase) == command:
            self._next_step(now)

    def _judge_refused(self, now: float) -> None:
        """A refused repeat: carried out once the telemetry shows its effect, else a refusal when the wait is
        over (the landed state that shows a take-off comes at 1 Hz, and may be lost too)."""
        r = self.refused
        if r is None:
            return
        if self._took_effect(r.pending.command):
            self.refused = None
            log.info("vehicle %d: %s repeated and refused, but the first one took effect", self.cfg.agent_id, r.pending.what)
            self._carried_out(r.pending.command, now)
        elif now >= r.until:
            self._fail(f"{r.why}, and the telemetry did not show it carried out within {EFFECT_WAIT_S:g} s")

    _MESSAGE_HANDLERS = {  # the message type -> the method that handles it
        "HEARTBEAT": "_on_heartbeat", "ATTITUDE_QUATERNION": "_on_attitude", "LOCAL_POSITION_NED": "_on_position",
        "ODOMETRY": "_odometry", "EXTENDED_SYS_STATE": "_on_landed_state", "COMMAND_ACK": "_ack",
        "STATUSTEXT": "_on_statustext",
    }

    def _took_effect(self, command: int) -> bool:
        """What ``command`` asks for is what the telemetry shows."""
        tm = self.tm
        if command == mav2.MAV_CMD_NAV_TAKEOFF:
            return tm.armed and tm.landed_state in (mav2.MAV_LANDED_STATE_TAKEOFF, mav2.MAV_LANDED_STATE_IN_AIR)
        if command == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
            return tm.armed
        if command == mav2.MAV_CMD_DO_SET_MODE:
            return self.expected_mode is not None and tm.custom_mode == self.expected_mode
        return False

    def on_setpoint(self, sp: pb.Setpoint, now: float) -> None:
        """The agent's newest acceleration setpoint (local ENU); not finite -> dropped and counted."""
        a = (sp.accel.x, sp.accel.y, sp.accel.z)
        n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        if not math.isfinite(n) or sp.frame not in (pb.SETPOINT_FRAME_LOCAL, pb.SETPOINT_FRAME_UNSPECIFIED):
            self.counters.setpoints_rejected += 1
            return
        if n > self.cfg.a_max:
            a = tuple(c * self.cfg.a_max / n for c in a)
        self.sp_ned, self.sp_rx, self.sp_tick = frames.enu_ned3(a), now, sp.tick
        if self.phase == Phase.FLYING:
            self._stream_accel(now)
        elif self.phase == Phase.HOLDING:
            self._resume(now)

    # ---- the agent's sensor frame ------------------------------------------------------------------

    def on_detections(self, det: pb.CameraDetections, now: float) -> None:
        """A camera frame: it becomes a SensorFrame (in ``frames_out``) with the autopilot's state of the same
        instant, at once when that telemetry is here, else when it comes (at most one frame waits: a newer
        camera frame sends the waiting one with the nearest state there is)."""
        if not self.link_ok or not self.tm.known:
            return  # no state to pair it with (not connected yet, or the link is down)
        if self.pending_det is not None:
            self.emit_frame(self.pending_det, now)
            self.counters.unpaired += 1
        self.pending_det = det
        self._try_pending(now)

    def on_camera(self, neighbours_body: np.ndarray, t_capture: float, now: float) -> None:
        """A frame of the MAV's own camera: the neighbours its detector found (M, 3), body frame FLU [m],
        captured at ``t_capture`` (this host's monotonic clock). Stamped in the autopilot's clock: the newest
        attitude sample's time minus how long before the capture it arrived (the link's latency aside)."""
        tm = self.tm
        if not self.link_ok or not tm.known:
            return
        att_ms, _, _, att_rx = tm.att_hist[-1]
        det = pb.CameraDetections(agent_id=self.cfg.agent_id, frame=self.camera_frames)
        det.header.stamp_ns = int(round((att_ms + 1e3 * (t_capture - att_rx)) * 1e6))
        det.header.frame_id = f"mav{self.cfg.agent_id}/base_link"
        det.neighbours_p_body.extend(np.asarray(neighbours_body, float).ravel().tolist())
        self.camera_frames += 1
        self.on_detections(det, now)

    def _try_pending(self, now: float) -> None:
        det, tm = self.pending_det, self.tm
        if det is None or not tm.known:
            return
        ms = det.header.stamp_ns * 1e-6
        if tm.att_hist[-1][0] >= ms - PAIR_MS and tm.pos_hist[-1][0] >= ms - PAIR_MS:
            self.pending_det = None
            self.emit_frame(det, now)

    def emit_frame(self, det: pb.CameraDetections | None, now: float) -> None:
        f = self.frame(det, now)
        if f is not None:
            self.frames_out.append(f)

    def take_frames(self) -> list[pb.SensorFrame]:
        out, self.frames_out = self.frames_out, []
        return out

    def frame(self, det: pb.CameraDetections | None, now: float) -> pb.SensorFrame | None:
        """The SensorFrame for the agent from the telemetry nearest ``det``'s instant (None: no camera, the
        newest); None while the link is down or the state is not known yet."""
        tm = self.tm
        if not self.link_ok or not tm.known or self.phase == Phase.CONNECTING:
            return None
        if det is not None:
            # the state at the camera's instant (the same clock in simulation), not merely the newest
            ms = det.header.stamp_ns * 1e-6
            att_ms, q_wxyz, rates, att_rx = _nearest(tm.att_hist, ms)
            _, p_ned, v_ned, pos_rx = _nearest(tm.pos_hist, ms)
        else:
            att_ms, q_wxyz, rates, att_rx = tm.att_hist[-1]
            _, p_ned, v_ned, pos_rx = tm.pos_hist[-1]
        msg = pb.SensorFrame(agent_id=self.cfg.agent_id, tick=self.counters.frames, epoch=self.cfg.epoch)
        msg.header.stamp_ns = int(round(att_ms * 1e6))  # the autopilot's clock (ms or, from ODOMETRY, us)
        msg.header.frame_id = f"mav{self.cfg.agent_id}/base_link"
        q = frames.q_enu_flu_from_mavlink(q_wxyz)
        msg.q_local_body.x, msg.q_local_body.y, msg.q_local_body.z, msg.q_local_body.w = q
        msg.omega_body.x, msg.omega_body.y, msg.omega_body.z = frames.flu_frd3(rates)
        msg.v_local.x, msg.v_local.y, msg.v_local.z = frames.enu_ned3(v_ned)
        if det is not None:
            msg.neighbours_p_body.extend(det.neighbours_p_body)
            msg.obstacles_center_body.extend(det.obstacles_center_body)
            msg.obstacles_radius.extend(det.obstacles_radius)
        if self.cfg.target_local is not None:
            p = frames.enu_ned3(p_ned)
            tb = frames.quat_rotate(q, [t - c for t, c in zip(self.cfg.target_local, p)], inverse=True)
            msg.has_target = True
            msg.target.p_body.x, msg.target.p_body.y, msg.target.p_body.z = tb
        self.counters.frames += 1
        self.ages_ms.append(1e3 * (now - min(att_rx, pos_rx)))
        self.last_frame_pos_rx = tm.pos_rx
        return msg

    def frame_due(self) -> bool:
        """camera = none: a frame for every new position sample."""
        return self.tm.known and self.tm.pos_rx > self.last_frame_pos_rx

    # ---- outputs -----------------------------------------------------------------------------------

    def _stream_accel(self, now: float) -> None:
        a = self.sp_ned
        self._send(self.conn.mav.set_position_target_local_ned_encode(
            int(1e3 * (now - self.t_start)) & 0xFFFFFFFF, self.sysid, mav2.MAV_COMP_ID_AUTOPILOT1,
            mav2.MAV_FRAME_LOCAL_NED, ACCEL_ONLY, 0, 0, 0, 0, 0, 0, float(a[0]), float(a[1]), float(a[2]), 0, 0))
        self.counters.setpoints_sent += 1
        self.last_stream = now

    def _stream_position(self, p_ned: np.ndarray, now: float) -> None:
        self._send(self.conn.mav.set_position_target_local_ned_encode(
            int(1e3 * (now - self.t_start)) & 0xFFFFFFFF, self.sysid, mav2.MAV_COMP_ID_AUTOPILOT1,
            mav2.MAV_FRAME_LOCAL_NED, POSITION_ONLY, float(p_ned[0]), float(p_ned[1]), float(p_ned[2]), 0, 0, 0, 0, 0, 0, 0, 0))
        self.counters.setpoints_sent += 1
        self.last_stream = now

    def _hold_point(self) -> np.ndarray:
        p = self.tm.p_ned
        z = -self.climb_z if self.climb_z is not None else p[2]
        return np.array([self.hold_xy[0], self.hold_xy[1], z]) if self.hold_xy is not None else np.array([p[0], p[1], z])

    # ---- the flight's life -------------------------------------------------------------------------

    def _begin(self, now: float) -> None:
        """Attitude and position are known: take off by the flavour's start-up steps (or wait for a pilot)."""
        fl, tm = self.fl, self.tm
        if not self.cfg.arm:
            self._set_phase(Phase.WAITING_PILOT, now, "waiting for a pilot to arm, take off and switch to "
                            + fl.mode_name(fl.offboard_mode))
            return
        if tm.armed and tm.landed_state == mav2.MAV_LANDED_STATE_IN_AIR:
            self._fail("the vehicle is already flying; start the bridge with --no-arm to take it over in the air")
        self.hold_xy = tm.p_ned[:2].copy()
        self.climb_z = -tm.p_ned[2] if Step.CLIMB_BY_SETPOINTS in fl.startup else None
        self._step = -1
        self._next_step(now)

    def _next_step(self, now: float) -> None:
        """On to the next start-up step: its phase, and its command if it has one."""
        self._step += 1
        step = self.fl.startup[self._step]
        detail = {Step.PRESTREAM: "streaming setpoints before " + self.fl.mode_name(self.fl.offboard_mode),
                  Step.CLIMB_BY_SETPOINTS: f"climbing to {self.cfg.takeoff_altitude_m:g} m by setpoints",
                  Step.CLIMB: f"climbing to {self.cfg.takeoff_altitude_m:g} m"}.get(step)
        self._set_phase(STEP_PHASE[step], now, detail)
        self._send_step_command(now)

    def _send_step_command(self, now: float) -> None:
        """The command of the start-up step the bridge is in (none for the steps that wait on telemetry).
        Sent on entering the step, and again when the link comes back in it: the command may have been
        lost, or answered while the link was down (an ACK then has no step to advance) — each is harmless
        to repeat (a mode already set, a vehicle already armed or climbing)."""
        fl = self.fl
        if self.phase == Phase.SET_MODE:
            self._set_mode(fl.offboard_mode, "mode change to " + fl.mode_name(fl.offboard_mode), now)
        elif self.phase == Phase.ARMING:
            self._command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), "arming", now)
        elif self.phase == Phase.TAKEOFF_CMD:
            self._command(mav2.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, self.cfg.takeoff_altitude_m), "take-off", now)

    def _resume(self, now: float) -> None:
        """Agent setpoints came back while holding: fly again (streaming first where the offboard mode needs it)."""
        if self.fl.stream_before_offboard:
            self._stream_accel(now)
        self._set_mode(self.fl.offboard_mode, "mode change back to " + self.fl.mode_name(self.fl.offboard_mode), now)
        self.pending = None  # a refusal here is not fatal: the vehicle keeps holding and we try again
        self._set_phase(Phase.FLYING, now, "agent setpoints resumed")

    def _check_pilot(self, now: float) -> None:
        """Someone else changed the mode or disarmed the vehicle: stop commanding it."""
        if self.phase not in (Phase.TAKING_OFF, Phase.FLYING, Phase.HOLDING) or self.expected_mode is None:
            return
        # after our own mode or arm command, the heartbeat may still show the state before it: judge only once
        # it had time to settle and two heartbeats came since (wall time alone is not enough: an autopilot
        # that stalled answers late, and its heartbeats of before the command keep arriving after it)
        if now - self.mode_cmd_at < MODE_SETTLE_S or self.tm.heartbeats - self.mode_cmd_hb < 2:
            return
        tm = self.tm
        if tm.custom_mode != self.expected_mode or not tm.armed:
            what = "disarmed" if not tm.armed else f"mode changed to {self.mode_name()}"
            self._set_phase(Phase.PILOT, now, f"{what} by a pilot or a failsafe: not commanding this vehicle any more")
            log.warning("vehicle %d: %s", self.cfg.agent_id, self.detail)

    def poll(self, now: float) -> None:
        """Timed work: heartbeat out, link watchdog, command retries, then the phase's own (its handler)."""
        cfg = self.cfg
        self.last_poll = now
        if now - self.last_hb_sent >= 1.0:
            self._send(self.conn.mav.heartbeat_encode(mav2.MAV_TYPE_ONBOARD_CONTROLLER, mav2.MAV_AUTOPILOT_INVALID, 0, 0,
                                                      mav2.MAV_STATE_ACTIVE))
            self.last_hb_sent = now
        if self.phase == Phase.CONNECTING:
            if now - self.t_start > cfg.heartbeat_timeout_s:
                self._fail(f"no heartbeat from an autopilot within {cfg.heartbeat_timeout_s:g} s (--heartbeat-timeout)")
            return
        self._watch_link(now)
        if self.phase == Phase.LINK_LOST:
            self._stream_through_gap(now)
            return
        self._judge_refused(now)
        self._retry(now)
        handler = self._HANDLERS.get(self.phase)
        if handler is not None:
            getattr(self, handler)(now)
        self._check_pilot(now)

    def _watch_link(self, now: float) -> None:
        """Lost: nothing at all for link_timeout, or a heartbeat (1 Hz) more than link_timeout late."""
        cfg, tm = self.cfg, self.tm
        silent = now - tm.any_rx > cfg.link_timeout_s
        if self.link_ok and (silent or now - tm.heartbeat_rx > 1.0 + cfg.link_timeout_s):
            self.link_ok = False
            self._phase_before_loss = self.phase
            self._mode_at_loss = tm.custom_mode
            if tm.known:
                self._gap_point = tm.p_ned.copy() if self.phase == Phase.FLYING else self._hold_point()
            what = "no message" if silent else "no heartbeat"
            self._set_phase(Phase.LINK_LOST, now, f"{what} from the autopilot for {cfg.link_timeout_s:g} s: sensor frames stopped")
            log.warning("vehicle %d: MAVLink link lost", cfg.agent_id)

    def _retry(self, now: float) -> None:
        p = self.pending
        if p is not None and now - p.sent_at > COMMAND_RETRY_S:
            if p.tries >= COMMAND_TRIES:
                self._fail(f"{p.what}: no COMMAND_ACK after {COMMAND_TRIES} tries")
            self._send(self.conn.mav.command_long_encode(self.sysid, mav2.MAV_COMP_ID_AUTOPILOT1, p.command, p.tries, *p.params))
            p.sent_at, p.tries = now, p.tries + 1
            self._changes_state(p.command, now)

    def _stream_hold_point(self, now: float) -> None:
        if now - self.last_stream >= self.cfg.stream_period_s:
            self._stream_position(self._hold_point(), now)

    # ---- one handler per phase (poll) --------------------------------------------------------------

    def _on_configuring(self, now: float) -> None:
        if self.telemetry_source == "odometry?" and now - self.t_intervals > 1.0:
            self._fall_back_to_attitude_and_position(now, "no ODOMETRY within 1 s")
        elif now - self.t_intervals > 5.0 and not self.tm.known:
            self._fail(f"no attitude and position telemetry ({self.telemetry_source}) 5 s after asking for it")
        if self.tm.known:
            self._begin(now)

    def _on_prestream(self, now: float) -> None:
        self._stream_hold_point(now)
        if now - self.t_phase >= PRESTREAM_S:
            self._next_step(now)

    def _on_command_step(self, now: float) -> None:
        """SET_MODE, ARMING, TAKEOFF_CMD wait for their ACK (_ack); the offboard mode may need the stream on."""
        if self.fl.stream_before_offboard and self.phase != Phase.TAKEOFF_CMD:
            self._stream_hold_point(now)

    def _on_taking_off(self, now: float) -> None:
        cfg, tm = self.cfg, self.tm
        if Step.CLIMB_BY_SETPOINTS in self.fl.startup:
            if self.last_stream > -math.inf:
                self.climb_z = min(self.climb_z + CLIMB_SPEED * max(now - self.last_stream, 0.0), cfg.takeoff_altitude_m)
            self._stream_hold_point(now)
        # done when there and at rest: accelerations alone would carry a climb rate on for ever
        if abs(-tm.p_ned[2] - cfg.takeoff_altitude_m) < ALT_TOLERANCE and float(np.linalg.norm(tm.v_ned)) < REST_SPEED:
            self._set_phase(Phase.FLYING, now, "at take-off altitude: the agent flies")
            if now - self.sp_rx >= cfg.setpoint_timeout_s:
                self._hold(now)

    def _on_flying(self, now: float) -> None:
        if now - self.sp_rx >= self.cfg.setpoint_timeout_s:
            self._hold(now)
        elif now - self.last_stream >= self.cfg.stream_period_s:
            self._stream_accel(now)

    def _on_waiting_pilot(self, now: float) -> None:
        tm, fl = self.tm, self.fl
        if fl.stream_before_offboard and now - self.last_stream >= self.cfg.stream_period_s:
            self.hold_xy, self.climb_z = tm.p_ned[:2].copy(), -tm.p_ned[2]
            self._stream_position(self._hold_point(), now)  # lets the pilot switch to the offboard mode
        if tm.armed and tm.custom_mode == fl.offboard_mode and tm.landed_state == mav2.MAV_LANDED_STATE_IN_AIR:
            self.expected_mode = fl.offboard_mode
            self._set_phase(Phase.FLYING, now, "the pilot handed over")

    _HANDLERS = {  # the phase -> the method that does its timed work
        Phase.CONFIGURING: "_on_configuring", Phase.PRESTREAM: "_on_prestream", Phase.SET_MODE: "_on_command_step",
        Phase.ARMING: "_on_command_step", Phase.TAKEOFF_CMD: "_on_command_step", Phase.TAKING_OFF: "_on_taking_off",
        Phase.FLYING: "_on_flying", Phase.WAITING_PILOT: "_on_waiting_pilot",
        # HOLDING waits for agent setpoints (on_setpoint); PILOT and STOPPED command nothing
    }

    def next_deadline(self, now: float) -> float:
        """The latest time ``poll`` must run again (sooner is harmless): the process sleeps until then
        instead of waking at a fixed rate, ≈ 4 wake-ups a second in flight instead of 50. Every time in it
        is absolute: asked again later without poll having run, it never answers later (the link reader
        asks after every message it handled, and a message never postpones work that is due)."""
        cfg = self.cfg
        t = [self.last_hb_sent + 1.0, self.last_poll + 0.25]
        if self.phase == Phase.CONNECTING:
            t.append(self.t_start + cfg.heartbeat_timeout_s)
        elif self.phase in STARTUP | {Phase.CONFIGURING, Phase.WAITING_PILOT}:
            # the start-up steps follow telemetry and stream position setpoints: every stream period from the
            # last poll — a time fixed until poll runs, never "now + period", which every message handled
            # moved on (at 30 Hz telemetry, poll then ran only on the status deadline: PX4's take-off
            # setpoints went out at 2 Hz, and a simulated PX4 with COM_OF_LOSS_T 0.5 s failed over)
            t.append(self.last_poll + cfg.stream_period_s)
        elif self.phase == Phase.FLYING:
            t += [self.last_stream + cfg.stream_period_s, self.sp_rx + cfg.setpoint_timeout_s]
        elif self.phase == Phase.LINK_LOST and self._gap_point is not None:
            t.append(self.last_stream + cfg.stream_period_s)
        if self.link_ok:
            t.append(self.tm.any_rx + cfg.link_timeout_s)
        if self.pending is not None:
            t.append(self.pending.sent_at + COMMAND_RETRY_S)
        if self.refused is not None:
            t.append(self.refused.until)
        return min(t)

    def _hold(self, now: float) -> None:
        self._set_phase(Phase.HOLDING, now, f"no agent setpoint for {self.cfg.setpoint_timeout_s:g} s: holding position")
        self.counters.holds += 1
        self._set_mode(self.fl.hold_mode, "mode change to " + self.fl.mode_name(self.fl.hold_mode), now)
        self.pending = None  # best effort: a vehicle that refuses holds by its own offboard-loss failsafe

    def stop(self, now: float) -> None:
        """Leaving: a vehicle we were flying is told to hold, so none is left being commanded."""
        if self.phase in STARTUP - {Phase.PRESTREAM} | {Phase.FLYING} and self.fl is not None and self.link_ok:
            self._set_mode(self.fl.hold_mode, "hold on exit", now)
            self.pending = None
        self._set_phase(Phase.STOPPED, now)

    def status(self, now: float) -> pb.VehicleStatus:
        c = self.counters
        st = pb.VehicleStatus(agent_id=self.cfg.agent_id, system_id=self.sysid or 0, flavour=self.fl.name if self.fl else "",
                              phase=self.phase.value, autopilot_mode=self.mode_name(), armed=self.tm.armed, link_ok=self.link_ok,
                              mavlink_rx=c.rx, mavlink_tx=c.tx, mavlink_malformed=c.malformed, mavlink_foreign=c.foreign,
                              frames_published=c.frames, setpoints_sent=c.setpoints_sent,
                              setpoints_rejected=c.setpoints_rejected, detail=self.detail,
                              frames_unpaired=c.unpaired, holds=c.holds, failsafes=c.failsafes, peer=self.peer)
        st.mavlink_dropped = c.dropped
        st.header.stamp_ns = int(round(self.tm.att_ms * 1e6))
        st.header.frame_id = f"mav{self.cfg.agent_id}/base_link"
        if self.ages_ms:
            a = np.asarray(self.ages_ms)
            st.frame_age_p50_ms, st.frame_age_p99_ms = float(np.percentile(a, 50)), float(np.percentile(a, 99))
        return st
