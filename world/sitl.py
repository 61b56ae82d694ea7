"""The simulated fleet as MAVLink autopilots: each world vehicle also behaves like a PX4 or ArduPilot SITL
instance (DESIGN.md section 8), so a vehicle bridge, MAVSDK or a ground station flies it as it would a
real one.

``SimAutopilot`` is one vehicle's firmware, free of I/O: it takes decoded MAVLink messages, keeps modes,
arming, the landed state, message intervals and parameters, turns setpoints and commands into what the
world's position controller should track (``control``), and emits telemetry through the ``MAVLink``
object it is given. ``MavlinkFleet`` gives each vehicle a UDP socket, as PX4 SITL's offboard API does
(the vehicle sends to UDP ``remote_base + i`` and answers whoever talks to it).

Frames: MAVLink's local frame of vehicle i is its take-off frame (origin on the ground where it stands,
its own yaw offset in the world, NED); the body frame is FRD. Conversions come from ``wire.frames``.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from mavswarm.scenario import Scenario
from mavswarm.wire import frames
from mavswarm.wire.mavlink import (
    AP_BRAKE,
    AP_GUIDED,
    AP_LAND,
    AP_MODES,
    AP_STABILIZE,
    ARDUPILOT,
    IGNORE_ACCEL,
    IGNORE_POSITION,
    IGNORE_VELOCITY,
    IGNORE_YAW,
    PX4,
    PX4_HOLD,
    PX4_LAND,
    PX4_OFFBOARD,
    PX4_POSCTL,
    PX4_TAKEOFF,
    Flavour,
    mav2,
    mode_from_set_mode,
    mode_name,
)

log = logging.getLogger("mavswarm.world.sitl")

# position controller of the simulated firmware, acting on the world autopilot's reference model
KP_POS = 1.0  # [1/s^2]
KD_POS = 1.8  # [1/s]
KV = 4.0  # [1/s] velocity tracking (about 0.25 s to a new velocity, as a tuned PX4)
A_LIMIT = 4.0  # [m/s^2] the shaped acceleration is limited to this
CLIMB_SPEED = 1.0  # [m/s] take-off
LAND_SPEED = 0.7  # [m/s] landing (PX4 MPC_LAND_SPEED)
LANDED_ALT = 0.05  # [m] below this, slow and descending = on the ground
YAW_RATE_MAX = math.radians(60.0)  # [rad/s] a yaw setpoint is approached at this rate (PX4 MPC_YAWRAUTO_MAX)
EARTH_R = 6_378_137.0  # [m] WGS-84 equatorial radius (flat-earth conversion of the small world)

SENSORS = (mav2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav2.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mav2.MAV_SYS_STATUS_SENSOR_3D_MAG
           | mav2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mav2.MAV_SYS_STATUS_SENSOR_VISION_POSITION
           | mav2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mav2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mav2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mav2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | mav2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav2.MAV_SYS_STATUS_AHRS | mav2.MAV_SYS_STATUS_PREARM_CHECK)

# modes in which the simulated firmware holds its position (no RC here: the manual ones hold too)
HOLDING_MODES = {
    "px4": {PX4_HOLD, PX4_POSCTL},
    "ardupilot": {AP_BRAKE, AP_STABILIZE, AP_MODES["LOITER"], AP_MODES["POSHOLD"], AP_MODES["ALT_HOLD"]},
}

# message id -> default interval [s] (0: only on request)
DEFAULT_INTERVALS = {
    mav2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav2.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.1,
    mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    mav2.MAVLINK_MSG_ID_ATTITUDE: 0.0,
    mav2.MAVLINK_MSG_ID_ODOMETRY: 0.0,
    mav2.MAVLINK_MSG_ID_HOME_POSITION: 0.0,
    mav2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.0,
}


@dataclass(frozen=True)
class VehicleTruth:
    """One vehicle's state as its estimator would give it (exact here), in its local frames."""

    t: float  # [s] since boot
    p_local: np.ndarray  # (3,) ENU local [m]
    v_local: np.ndarray  # (3,) [m/s]
    R_local_body: np.ndarray  # (3, 3) FLU body -> ENU local
    omega_body: np.ndarray  # (3,) FLU [rad/s]


@dataclass
class Target:
    """What the firmware's position controller tracks, in the vehicle's local ENU frame."""

    kind: str  # "idle" | "position" | "velocity" | "accel"
    vec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float | None = None  # [rad] local ENU yaw


@dataclass
class Param:
    value: float
    integer: bool = False


@dataclass
class Counters:
    rx: int = 0
    tx: int = 0
    malformed: int = 0
    foreign: int = 0  # addressed to another system
    unsupported: int = 0  # commands answered MAV_RESULT_UNSUPPORTED


def _params(fl: Flavour, sc: Scenario, sysid: int) -> dict[str, Param]:
    if fl.name == "px4":
        return {
            "COM_OF_LOSS_T": Param(sc.autopilot.setpoint_timeout), "MIS_TAKEOFF_ALT": Param(sc.mavlink.takeoff_altitude_m),
            "MPC_TKO_SPEED": Param(CLIMB_SPEED), "MPC_LAND_SPEED": Param(LAND_SPEED), "COM_DISARM_LAND": Param(2.0),
            "MAV_SYS_ID": Param(sysid, True), "SYS_AUTOSTART": Param(4001, True), "SYS_HITL": Param(0, True),
            "CAL_GYRO0_ID": Param(1, True), "CAL_ACC0_ID": Param(1, True), "CAL_MAG0_ID": Param(1, True),
        }
    return {
        "GUID_TIMEOUT": Param(3.0), "SYSID_THISMAV": Param(sysid, True), "FRAME_CLASS": Param(1, True),
        "PILOT_SPEED_UP": Param(100.0 * CLIMB_SPEED), "LAND_SPEED": Param(100.0 * LAND_SPEED),
        "DISARM_DELAY": Param(2.0, True),
    }


class SimAutopilot:
    """One simulated vehicle's autopilot firmware on MAVLink (PX4 or ArduPilot Copter flavour)."""

    def __init__(self, index: int, fl: Flavour, sc: Scenario, mav: mav2.MAVLink):
        self.index = index
        self.sysid = index + 1
        self.fl = fl
        self.sc = sc
        self.mav = mav
        self.origin, self.yaw0 = sc.home_pose(index)
        self.params = _params(fl, sc, self.sysid)
        self.param_names = sorted(self.params)
        self.armed = False
        self.custom_mode = PX4_HOLD if fl is PX4 else AP_STABILIZE
        self.landed = True
        self.target = Target("idle")
        self.takeoff_alt: float | None = None  # [m] climbing to this (take-off in progress)
        self.landing = False
        self.landed_since: float | None = None
        self.last_sp_t = -math.inf  # [s] newest SET_POSITION_TARGET_LOCAL_NED
        self.sp_target: Target | None = None
        self.intervals = dict(DEFAULT_INTERVALS)
        if fl is ARDUPILOT:
            del self.intervals[mav2.MAVLINK_MSG_ID_ODOMETRY]  # ArduPilot takes ODOMETRY (from a VIO) but does not send it
        self.last_sent: dict[int, float] = {}
        self.counters = Counters()
        self.t = 0.0
        self.truth: VehicleTruth | None = None
        self.events: list[str] = []  # what a log or the world's events should say (drained by the caller)
        self.prearm_failure: str | None = None  # a failing pre-arm check (tests): arming is refused with it
        self.yaw_cmd: float | None = None  # [rad] local ENU yaw handed to the attitude controller, slewing

    # ---- helpers -----------------------------------------------------------------------------------

    def _send(self, msg) -> None:
        self.mav.send(msg)
        self.counters.tx += 1

    def _param(self, name: str) -> float:
        return self.params[name].value

    def statustext(self, severity: int, text: str) -> None:
        self._send(self.mav.statustext_encode(severity, text.encode()[:50]))
        self.events.append(text)

    def _ack(self, command: int, result: int, msg) -> None:
        self._send(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _hold_here(self) -> None:
        p = np.zeros(3) if self.truth is None else self.truth.p_local.copy()
        self.target = Target("idle") if self.landed else Target("position", p)

    def _enter(self, mode: int) -> None:
        if mode != self.custom_mode:
            log.info("vehicle %d: mode %s -> %s", self.index, mode_name(self.fl.name, self.custom_mode), mode_name(self.fl.name, mode))
        self.custom_mode = mode
        self.landing = mode == (PX4_LAND if self.fl is PX4 else AP_LAND)
        if mode in HOLDING_MODES[self.fl.name] and self.takeoff_alt is None:
            self._hold_here()

    @property
    def in_offboard(self) -> bool:
        return self.custom_mode == self.fl.offboard_mode

    # ---- incoming ----------------------------------------------------------------------------------

    def handle(self, msg, now: float) -> None:
        """One decoded message from the link (a ``MAVLink_bad_data`` counts as malformed)."""
        self.counters.rx += 1
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters.malformed += 1
            return
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.sysid):
            self.counters.foreign += 1
            return
        if mtype == "COMMAND_LONG":
            self._command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7], msg, now)
        elif mtype == "COMMAND_INT":
            self._command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z], msg, now)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg, now)
        elif mtype == "SET_MODE":
            mode = msg.custom_mode if msg.base_mode & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else None
            result = self._set_mode(mode, now)
            self._ack(mav2.MAVLINK_MSG_ID_SET_MODE, result, msg)
        elif mtype == "PARAM_REQUEST_READ":
            self._param_read(msg)
        elif mtype == "PARAM_REQUEST_LIST":
            for k in range(len(self.param_names)):
                self._param_value(k)
        elif mtype == "PARAM_SET":
            self._param_set(msg)
        elif mtype == "TIMESYNC" and msg.tc1 == 0:
            self._send(self.mav.timesync_encode(int(now * 1e9), msg.ts1))

    def _command(self, cmd: int, p: list[float], msg, now: float) -> None:
        A = mav2
        if cmd == A.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(cmd, self._arm(p[0] >= 0.5, force=abs(p[1] - 21196.0) < 0.5, now=now), msg)
        elif cmd == A.MAV_CMD_DO_SET_MODE:
            self._ack(cmd, self._set_mode(mode_from_set_mode(self.fl, p[0], p[1], p[2]), now), msg)
        elif cmd == A.MAV_CMD_NAV_TAKEOFF:
            self._ack(cmd, self._takeoff(p[6]), msg)
        elif cmd == A.MAV_CMD_NAV_LAND:
            if not self.armed or self.landed:
                self._ack(cmd, A.MAV_RESULT_DENIED, msg)
            else:
                self._enter(PX4_LAND if self.fl is PX4 else AP_LAND)
                self._ack(cmd, A.MAV_RESULT_ACCEPTED, msg)
        elif cmd == A.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, us = int(p[0]), p[1]
            if mid not in self.intervals:
                self._ack(cmd, A.MAV_RESULT_UNSUPPORTED, msg)
                return
            self.intervals[mid] = DEFAULT_INTERVALS[mid] if us == 0 else (0.0 if us < 0 else us * 1e-6)
            self._ack(cmd, A.MAV_RESULT_ACCEPTED, msg)
        elif cmd == A.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p[0])
            if mid == A.MAVLINK_MSG_ID_AUTOPILOT_VERSION or mid in self.intervals:
                self._ack(cmd, A.MAV_RESULT_ACCEPTED, msg)
                self._emit(mid)
            else:
                self._ack(cmd, A.MAV_RESULT_UNSUPPORTED, msg)
        elif cmd == A.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(cmd, A.MAV_RESULT_ACCEPTED, msg)
            self._emit(A.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        else:
            self.counters.unsupported += 1
            self._ack(cmd, A.MAV_RESULT_UNSUPPORTED, msg)

    def _arm(self, arm: bool, force: bool, now: float) -> int:
        A = mav2
        if arm:
            if self.armed:
                return A.MAV_RESULT_ACCEPTED
            if self.prearm_failure is not None and not force:
                self.statustext(A.MAV_SEVERITY_CRITICAL, f"PreArm: {self.prearm_failure}")
                return A.MAV_RESULT_DENIED
            if self.fl is PX4 and self.in_offboard and now - self.last_sp_t > self._param("COM_OF_LOSS_T"):
                self.statustext(A.MAV_SEVERITY_CRITICAL, "Arming denied: no offboard setpoints")
                return A.MAV_RESULT_DENIED
            if self.fl is ARDUPILOT and self.custom_mode in (AP_LAND, AP_MODES["RTL"], AP_MODES["AUTO"]):
                self.statustext(A.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
                return A.MAV_RESULT_DENIED
            self.armed = True
            self.landed_since = now
            self.target = Target("idle") if self.landed else self.target
            self.statustext(A.MAV_SEVERITY_INFO, "Armed")
            return A.MAV_RESULT_ACCEPTED
        if not self.armed:
            return A.MAV_RESULT_ACCEPTED
        if not self.landed and not force:
            self.statustext(A.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return A.MAV_RESULT_DENIED
        self._disarm()
        return A.MAV_RESULT_ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self.takeoff_alt = None
        self.target = Target("idle")
        self.statustext(mav2.MAV_SEVERITY_INFO, "Disarmed")
        if self.fl is PX4 and self.custom_mode in (PX4_LAND, PX4_TAKEOFF):
            self.custom_mode = PX4_HOLD
        self.landing = False

    def _set_mode(self, mode: int | None, now: float) -> int:
        A = mav2
        if mode is None:
            return A.MAV_RESULT_UNSUPPORTED
        if self.fl is PX4:
            if mode == PX4_OFFBOARD:
                if now - self.last_sp_t > self._param("COM_OF_LOSS_T"):
                    self.statustext(A.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                    return A.MAV_RESULT_TEMPORARILY_REJECTED
                self.takeoff_alt = None
                self._enter(mode)
                return A.MAV_RESULT_ACCEPTED
            if mode in HOLDING_MODES["px4"]:
                self.takeoff_alt = None
                self._enter(mode)
                return A.MAV_RESULT_ACCEPTED
            if mode == PX4_TAKEOFF:
                return self._takeoff(math.nan)
            if mode == PX4_LAND:
                if self.landed:
                    return A.MAV_RESULT_DENIED
                self._enter(mode)
                return A.MAV_RESULT_ACCEPTED
            return A.MAV_RESULT_UNSUPPORTED
        if mode not in AP_MODES.values():
            return A.MAV_RESULT_UNSUPPORTED
        if mode not in HOLDING_MODES["ardupilot"] | {AP_GUIDED, AP_LAND}:
            return A.MAV_RESULT_DENIED
        if mode == AP_LAND and self.landed:
            self._enter(mode)
            return A.MAV_RESULT_ACCEPTED
        if mode != AP_GUIDED:
            self.takeoff_alt = None
        self._enter(mode)
        if mode == AP_GUIDED:
            self._hold_here()
        return A.MAV_RESULT_ACCEPTED

    def _takeoff(self, alt_param: float) -> int:
        A = mav2
        if not self.armed:
            self.statustext(A.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return A.MAV_RESULT_DENIED
        if self.fl is ARDUPILOT:
            if self.custom_mode != AP_GUIDED or not self.landed:
                self.statustext(A.MAV_SEVERITY_CRITICAL, "Takeoff: not in GUIDED" if self.custom_mode != AP_GUIDED
                                else "Takeoff: already flying")
                return A.MAV_RESULT_FAILED
            alt = alt_param if math.isfinite(alt_param) and alt_param > 0 else self.sc.mavlink.takeoff_altitude_m
        else:
            # PX4: param 7 is an altitude above mean sea level; NaN takes MIS_TAKEOFF_ALT
            alt = alt_param - self.sc.mavlink.origin_alt_m if math.isfinite(alt_param) else self._param("MIS_TAKEOFF_ALT")
            if alt <= 0.5:
                return A.MAV_RESULT_DENIED
            self.custom_mode = PX4_TAKEOFF
        p = np.zeros(3) if self.truth is None else self.truth.p_local.copy()
        self.takeoff_alt = float(alt)
        self.target = Target("position", np.array([p[0], p[1], p[2]]))
        return A.MAV_RESULT_ACCEPTED

    def _setpoint(self, msg, now: float) -> None:
        mask = msg.type_mask
        frame = msg.coordinate_frame
        yaw_local_now = 0.0
        if self.truth is not None:
            Rb = self.truth.R_local_body
            yaw_local_now = math.atan2(Rb[1, 0], Rb[0, 0])
        if frame in (mav2.MAV_FRAME_LOCAL_NED, mav2.MAV_FRAME_LOCAL_OFFSET_NED):
            rot = np.eye(3)
        elif frame in (mav2.MAV_FRAME_BODY_NED, mav2.MAV_FRAME_BODY_OFFSET_NED, mav2.MAV_FRAME_BODY_FRD):
            rot = frames.yaw_matrix(yaw_local_now)  # heading-aligned axes
        else:
            self.counters.unsupported += 1
            return
        vals = [msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw]
        if not all(math.isfinite(v) for v in vals[:9]):
            self.counters.malformed += 1
            return

        def local(v: tuple[float, float, float]) -> np.ndarray:
            return rot @ frames.ned_to_enu(np.array(v, float))

        yaw = None if mask & IGNORE_YAW or not math.isfinite(msg.yaw) else frames.yaw_ned_to_enu(msg.yaw)
        if (mask & IGNORE_POSITION) != IGNORE_POSITION:
            p = local((msg.x, msg.y, msg.z))
            if frame != mav2.MAV_FRAME_LOCAL_NED and self.truth is not None:
                p = p + self.truth.p_local
            tgt = Target("position", p, yaw)
        elif (mask & IGNORE_VELOCITY) != IGNORE_VELOCITY:
            tgt = Target("velocity", local((msg.vx, msg.vy, msg.vz)), yaw)
        elif (mask & IGNORE_ACCEL) != IGNORE_ACCEL:
            tgt = Target("accel", local((msg.afx, msg.afy, msg.afz)), yaw)
        else:
            return
        self.last_sp_t = now
        self.sp_target = tgt
        if self.in_offboard and self.armed and self.takeoff_alt is None:
            self.target = tgt

    def _param_value(self, k: int) -> None:
        name = self.param_names[k]
        prm = self.params[name]
        if prm.integer:
            ptype = mav2.MAV_PARAM_TYPE_INT32
            # PX4 sends integers byte-wise in the float field; ArduPilot casts them
            value = struct.unpack("<f", struct.pack("<i", int(prm.value)))[0] if self.fl is PX4 else float(prm.value)
        else:
            ptype, value = mav2.MAV_PARAM_TYPE_REAL32, float(prm.value)
        self._send(self.mav.param_value_encode(name.encode(), value, ptype, len(self.param_names), k))

    @staticmethod
    def _param_name(msg) -> str:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        return name.rstrip("\x00")

    def _param_read(self, msg) -> None:
        name = self._param_name(msg)
        if msg.param_index >= 0:
            if msg.param_index < len(self.param_names):
                self._param_value(msg.param_index)
            return
        if name in self.params:
            self._param_value(self.param_names.index(name))

    def _param_set(self, msg) -> None:
        name = self._param_name(msg)
        if name not in self.params or not math.isfinite(msg.param_value):
            return
        prm = self.params[name]
        if prm.integer:
            v = struct.unpack("<i", struct.pack("<f", msg.param_value))[0] if self.fl is PX4 else int(round(msg.param_value))
        else:
            v = float(msg.param_value)
        prm.value = v
        self._param_value(self.param_names.index(name))

    # ---- the firmware's control loop ---------------------------------------------------------------

    def update(self, truth: VehicleTruth, now: float) -> None:
        """Advance the firmware's state machines on the newest state: take-off and landing progress,
        landed detection, the offboard-loss failsafe."""
        self.truth, self.t = truth, now
        z, vz = truth.p_local[2], truth.v_local[2]
        idle = self.takeoff_alt is None and self.target.kind == "idle"
        on_ground = z < LANDED_ALT and abs(vz) < 0.3 and (self.landing or not self.armed or idle)
        if self.armed and self.takeoff_alt is not None:
            self.landed = False
            tz = min(self.target.vec[2] + CLIMB_SPEED * self.sc.dt, self.takeoff_alt)
            self.target = Target("position", np.array([self.target.vec[0], self.target.vec[1], tz]))
            if abs(z - self.takeoff_alt) < 0.1:
                self.takeoff_alt = None
                if self.fl is PX4:
                    self.custom_mode = PX4_HOLD  # PX4 loiters after a take-off
                self.statustext(mav2.MAV_SEVERITY_INFO, "Takeoff complete")
        elif self.landing and self.armed:
            self.target = Target("velocity", np.array([0.0, 0.0, -LAND_SPEED]))
            if z < LANDED_ALT and abs(vz) < 0.3:
                self.landed = True
                self.target = Target("idle")
                if self.landed_since is None:
                    self.landed_since = now
                delay = self._param("COM_DISARM_LAND") if self.fl is PX4 else self._param("DISARM_DELAY")
                if now - self.landed_since >= delay:
                    self.statustext(mav2.MAV_SEVERITY_INFO, "Landing detected")
                    self._disarm()
            else:
                self.landed_since = None
        else:
            if self.armed and self.target.kind != "idle":
                self.landed = False
            elif on_ground:
                self.landed = True
        if self.armed and self.in_offboard and self.takeoff_alt is None:
            timeout = self._param("COM_OF_LOSS_T") if self.fl is PX4 else self._param("GUID_TIMEOUT")
            if now - self.last_sp_t > timeout:
                if self.fl is PX4:
                    # PX4's offboard-loss failsafe without RC (COM_OBL_RC_ACT): switch to Hold
                    self.custom_mode = PX4_HOLD
                    self._hold_here()
                    self.statustext(mav2.MAV_SEVERITY_WARNING, "Failsafe activated: offboard signal lost, holding")
                elif self.target.kind in ("velocity", "accel"):
                    # ArduPilot's guided timeout: velocity and acceleration commands stop, the vehicle holds
                    self._hold_here()
                    self.statustext(mav2.MAV_SEVERITY_WARNING, "Guided command timeout: holding")

    def control(self, x_d: np.ndarray, v_d: np.ndarray) -> tuple[bool, np.ndarray, float | None]:
        """(armed, acceleration command [m/s^2] in the local ENU frame, yaw [rad] or None) for the world's
        autopilot, from the target and its reference state (x_d, v_d, local ENU)."""
        tg = self.target
        if not self.armed or tg.kind == "idle":
            return self.armed, np.zeros(3), None
        yaw = None
        if tg.yaw is not None:
            # turn towards the setpoint's yaw at a bounded rate: a 90 deg step handed to the attitude
            # controller at once would saturate the rotors and cost height
            if self.yaw_cmd is None:
                R = self.truth.R_local_body
                self.yaw_cmd = math.atan2(R[1, 0], R[0, 0])
            err = frames.wrap_pi(tg.yaw - self.yaw_cmd)
            step = YAW_RATE_MAX * self.sc.dt
            self.yaw_cmd = frames.wrap_pi(self.yaw_cmd + max(-step, min(step, err)))
            yaw = self.yaw_cmd
        else:
            self.yaw_cmd = None
        if tg.kind == "position":
            a = KP_POS * (tg.vec - x_d) - KD_POS * v_d
        elif tg.kind == "velocity":
            a = KV * (tg.vec - v_d)
        else:
            a = tg.vec.copy()
        n = float(np.linalg.norm(a))
        if n > A_LIMIT:
            a *= A_LIMIT / n
        return True, a, yaw

    # ---- telemetry ---------------------------------------------------------------------------------

    @property
    def landed_state(self) -> int:
        if self.landed and not (self.armed and self.takeoff_alt is not None):
            return mav2.MAV_LANDED_STATE_ON_GROUND
        if self.takeoff_alt is not None:
            return mav2.MAV_LANDED_STATE_TAKEOFF
        if self.landing:
            return mav2.MAV_LANDED_STATE_LANDING
        return mav2.MAV_LANDED_STATE_IN_AIR

    def telemetry(self, now: float) -> None:
        """Send every message whose interval is due."""
        half_tick = 0.5 * self.sc.dt
        for mid, interval in self.intervals.items():
            if interval <= 0:
                continue
            last = self.last_sent.get(mid)
            if last is None or now - last >= interval - half_tick:
                self.last_sent[mid] = now if last is None or now - last > 2 * interval else last + interval
                self._emit(mid)

    def _emit(self, mid: int) -> None:
        A, m, tr = mav2, self.mav, self.truth
        ms = int(self.t * 1000) & 0xFFFFFFFF
        if mid == A.MAVLINK_MSG_ID_HEARTBEAT:
            base = A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | A.MAV_MODE_FLAG_STABILIZE_ENABLED | A.MAV_MODE_FLAG_GUIDED_ENABLED
            if self.armed:
                base |= A.MAV_MODE_FLAG_SAFETY_ARMED
            state = A.MAV_STATE_ACTIVE if self.armed else A.MAV_STATE_STANDBY
            self._send(m.heartbeat_encode(A.MAV_TYPE_QUADROTOR, self.fl.autopilot, base, self.custom_mode, state, 3))
        elif mid == A.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSORS if self.prearm_failure is None else SENSORS & ~A.MAV_SYS_STATUS_PREARM_CHECK
            self._send(m.sys_status_encode(SENSORS, SENSORS, health, 200, 16000, 500, 100, 0, 0, 0, 0, 0, 0))
        elif mid == A.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._send(m.extended_sys_state_encode(A.MAV_VTOL_STATE_UNDEFINED, self.landed_state))
        elif mid == A.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (A.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | A.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | A.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | A.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | A.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
            caps |= A.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if self.fl is PX4 else A.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            version = (1 << 24) | (15 << 16) | (0 << 8) | 255 if self.fl is PX4 else (4 << 24) | (5 << 16) | (0 << 8) | 255
            self._send(m.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid))
        elif tr is None:
            return
        elif mid == A.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q = frames.mavlink_q_from_enu_flu(_quat(tr.R_local_body))
            w = frames.flu_to_frd(tr.omega_body)
            self._send(m.attitude_quaternion_encode(ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2]))
        elif mid == A.MAVLINK_MSG_ID_ATTITUDE:
            R = frames.R_ned_frd_from_enu_flu(tr.R_local_body)
            roll, pitch, yaw = math.atan2(R[2, 1], R[2, 2]), -math.asin(max(-1.0, min(1.0, R[2, 0]))), math.atan2(R[1, 0], R[0, 0])
            w = frames.flu_to_frd(tr.omega_body)
            self._send(m.attitude_encode(ms, roll, pitch, yaw, w[0], w[1], w[2]))
        elif mid == A.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = frames.enu_to_ned(tr.p_local), frames.enu_to_ned(tr.v_local)
            self._send(m.local_position_ned_encode(ms, p[0], p[1], p[2], v[0], v[1], v[2]))
        elif mid == A.MAVLINK_MSG_ID_ODOMETRY:
            p = frames.enu_to_ned(tr.p_local)
            q = frames.mavlink_q_from_enu_flu(_quat(tr.R_local_body))
            v_body = frames.flu_to_frd(tr.R_local_body.T @ tr.v_local)
            w = frames.flu_to_frd(tr.omega_body)
            nan21 = [math.nan] + [0.0] * 20
            self._send(m.odometry_encode(int(self.t * 1e6), A.MAV_FRAME_LOCAL_NED, A.MAV_FRAME_BODY_FRD, p[0], p[1], p[2], q,
                                         v_body[0], v_body[1], v_body[2], w[0], w[1], w[2], nan21, nan21, 0,
                                         A.MAV_ESTIMATOR_TYPE_VIO, 100))
        elif mid in (A.MAVLINK_MSG_ID_HOME_POSITION, A.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            ml = self.sc.mavlink
            if mid == A.MAVLINK_MSG_ID_HOME_POSITION:
                lat, lon = _geodetic(ml.origin_lat_deg, ml.origin_lon_deg, self.origin)
                # q: the take-off heading (the local frame's yaw against north)
                h = frames.yaw_enu_to_ned(self.yaw0)
                q = [math.cos(h / 2), 0.0, 0.0, math.sin(h / 2)]
                self._send(m.home_position_encode(lat, lon, int(ml.origin_alt_m * 1000), 0.0, 0.0, 0.0, q, 0.0, 0.0, 0.0,
                                                  int(self.t * 1e6)))
            else:
                p_world = frames.local_to_world(tr.p_local, self.origin, self.yaw0)
                v_world = frames.yaw_matrix(self.yaw0) @ tr.v_local
                lat, lon = _geodetic(ml.origin_lat_deg, ml.origin_lon_deg, p_world)
                vn = frames.enu_to_ned(v_world)
                Rw = frames.yaw_matrix(self.yaw0) @ tr.R_local_body
                hdg = int(round(math.degrees(frames.yaw_enu_to_ned(math.atan2(Rw[1, 0], Rw[0, 0]))) * 100)) % 36000
                self._send(m.global_position_int_encode(ms, lat, lon, int((ml.origin_alt_m + p_world[2]) * 1000),
                                                        int(tr.p_local[2] * 1000), *(int(round(c * 100)) for c in vn), hdg))


def _quat(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_quat()


def _geodetic(lat0: float, lon0: float, p_enu: np.ndarray) -> tuple[int, int]:
    """A world ENU point as (lat, lon) in 1e-7 degrees, flat-earth about the world origin."""
    lat = lat0 + math.degrees(p_enu[1] / EARTH_R)
    lon = lon0 + math.degrees(p_enu[0] / (EARTH_R * math.cos(math.radians(lat0))))
    return int(round(lat * 1e7)), int(round(lon * 1e7))


class _UdpOut:
    """The file object a ``MAVLink`` encoder writes to: each packet to the vehicle's peers."""

    def __init__(self, sock: socket.socket, peers: list[tuple[str, int]]):
        self.sock = sock
        self.peers = peers
        self.errors = 0

    def write(self, buf: bytes) -> None:
        for peer in self.peers:
            try:
                self.sock.sendto(buf, peer)
            except OSError:  # nobody listening yet (ICMP port unreachable) or a full buffer: UDP drops
                self.errors += 1


class MavlinkFleet:
    """N simulated autopilots on UDP: vehicle i sends to ``(host, remote_base + i)`` (PX4's offboard API
    ports: 14540 + i) from a socket of its own, and answers whoever sends to it."""

    def __init__(self, sc: Scenario, fl: Flavour, host: str = "127.0.0.1", remote_base: int = 14540,
                 signing_key: bytes | None = None):
        self.sc = sc
        self.fl = fl
        self.vehicles: list[SimAutopilot] = []
        self.socks: list[socket.socket] = []
        self.outs: list[_UdpOut] = []
        for i in range(sc.swarm.agents):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((host, 0))
            s.setblocking(False)
            out = _UdpOut(s, [(host, remote_base + i)])
            mav = mav2.MAVLink(out, srcSystem=i + 1, srcComponent=mav2.MAV_COMP_ID_AUTOPILOT1)
            mav.robust_parsing = True
            if signing_key is not None:
                mav.signing.secret_key = signing_key
                mav.signing.sign_outgoing = True
                mav.signing.link_id = 0
                mav.signing.timestamp = _signing_timestamp()
            self.socks.append(s)
            self.outs.append(out)
            self.vehicles.append(SimAutopilot(i, fl, sc, mav))
            if i in sc.mavlink.prearm_failures:
                self.vehicles[-1].prearm_failure = "Accel #0 inconsistent (injected: [mavlink] prearm_failures)"

    def receive(self, now: float) -> int:
        """Handle every datagram waiting on every vehicle's socket; returns how many messages."""
        n = 0
        for s, out, v in zip(self.socks, self.outs, self.vehicles):
            while True:
                try:
                    data, addr = s.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # e.g. ICMP port unreachable reported on a later recv
                    continue
                if addr not in out.peers:
                    out.peers.append(addr)
                try:
                    msgs = v.mav.parse_buffer(data) or []
                except Exception:  # pymavlink raises on some garbage even in robust mode
                    v.counters.rx += 1
                    v.counters.malformed += 1
                    continue
                for msg in msgs:
                    v.handle(msg, now)
                    n += 1
        return n

    def _truth(self, sim, i: int) -> VehicleTruth:
        R_wl = sim.R_world_local[i]
        vs = sim.vs
        return VehicleTruth(sim.t, R_wl.T @ (vs.x[i] - sim.local_origin[i]), R_wl.T @ vs.v[i], R_wl.T @ vs.R[i], vs.W[i].copy())

    def control(self, sim, now: float) -> None:
        """Each firmware's state machines on the current state, then its commands into the world's
        autopilot (``sim`` is the world's ``WorldSim``, started with ``ground=True``)."""
        for i, v in enumerate(self.vehicles):
            v.update(self._truth(sim, i), now)
            R_wl = sim.R_world_local[i]
            armed, a_local, yaw = v.control(R_wl.T @ (sim.ap.x_d[i] - sim.local_origin[i]), R_wl.T @ sim.ap.v_d[i])
            sim.armed[i] = armed
            sim.set_setpoint(i, a_local)
            if yaw is not None:
                sim.set_yaw(i, yaw)

    def telemetry(self, sim, now: float) -> None:
        """Each vehicle's due telemetry for the state just integrated."""
        for i in range(len(self.vehicles)):
            self.telemetry_one(sim, i, now)

    def telemetry_one(self, sim, i: int, now: float) -> None:
        v = self.vehicles[i]
        v.truth, v.t = self._truth(sim, i), now
        v.telemetry(now)

    def close(self) -> None:
        for s in self.socks:
            s.close()

    @property
    def counters(self) -> Counters:
        total = Counters()
        for v in self.vehicles:
            for f in ("rx", "tx", "malformed", "foreign", "unsupported"):
                setattr(total, f, getattr(total, f) + getattr(v.counters, f))
        return total


def _signing_timestamp() -> int:
    """MAVLink 2 signing timestamp: 10 us units since 2015-01-01 (as pymavlink's setup_signing)."""
    import time

    return int((time.time() - 1420070400) * 100_000)
