"""The simulated autopilot's telemetry: what it reports of its firmware's state and the vehicle's, each message at
its interval (SET_MESSAGE_INTERVAL) or on request, in MAVLink's frames (local NED, body FRD)."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from mavswarm.wire import frames
from mavswarm.wire.mavlink import mav2

EARTH_R = 6_378_137.0  # [m] WGS-84 equatorial radius (flat-earth conversion of the small world)

SENSORS = (mav2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav2.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mav2.MAV_SYS_STATUS_SENSOR_3D_MAG
           | mav2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mav2.MAV_SYS_STATUS_SENSOR_VISION_POSITION
           | mav2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mav2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mav2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mav2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | mav2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav2.MAV_SYS_STATUS_AHRS | mav2.MAV_SYS_STATUS_PREARM_CHECK)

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



class Telemetry:
    """The messages of one vehicle, from its firmware ``fw`` (state, truth), through ``send`` (an encoder's message ->
    the link) and the encoder ``mav``."""

    def __init__(self, fw, mav: mav2.MAVLink, send):
        self.fw = fw
        self.mav = mav
        self._send = send
        self.intervals = dict(DEFAULT_INTERVALS)
        if not fw.fl.sends_odometry:
            del self.intervals[mav2.MAVLINK_MSG_ID_ODOMETRY]  # e.g. ArduPilot takes ODOMETRY (from a VIO), sends none
        self.last_sent: dict[int, float] = {}

    @property
    def landed_state(self) -> int:
        if self.fw.landed and not (self.fw.armed and self.fw.takeoff_alt is not None):
            return mav2.MAV_LANDED_STATE_ON_GROUND
        if self.fw.takeoff_alt is not None:
            return mav2.MAV_LANDED_STATE_TAKEOFF
        if self.fw.landing:
            return mav2.MAV_LANDED_STATE_LANDING
        return mav2.MAV_LANDED_STATE_IN_AIR

    def due(self, now: float) -> None:
        """Send every message whose interval is due."""
        half_tick = 0.5 * self.fw.sc.dt
        for mid, interval in self.intervals.items():
            if interval <= 0:
                continue
            last = self.last_sent.get(mid)
            if last is None or now - last >= interval - half_tick:
                self.last_sent[mid] = now if last is None or now - last > 2 * interval else last + interval
                self.emit(mid)

    def emit(self, mid: int) -> None:
        A, m, tr = mav2, self.mav, self.fw.truth
        ms = int(self.fw.t * 1000) & 0xFFFFFFFF
        if mid == A.MAVLINK_MSG_ID_HEARTBEAT:
            base = A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | A.MAV_MODE_FLAG_STABILIZE_ENABLED | A.MAV_MODE_FLAG_GUIDED_ENABLED
            if self.fw.armed:
                base |= A.MAV_MODE_FLAG_SAFETY_ARMED
            state = A.MAV_STATE_ACTIVE if self.fw.armed else A.MAV_STATE_STANDBY
            self._send(m.heartbeat_encode(A.MAV_TYPE_QUADROTOR, self.fw.fl.autopilot, base, self.fw.custom_mode, state, 3))
        elif mid == A.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSORS if self.fw.prearm_failure is None else SENSORS & ~A.MAV_SYS_STATUS_PREARM_CHECK
            self._send(m.sys_status_encode(SENSORS, SENSORS, health, 200, 16000, 500, 100, 0, 0, 0, 0, 0, 0))
        elif mid == A.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._send(m.extended_sys_state_encode(A.MAV_VTOL_STATE_UNDEFINED, self.landed_state))
        elif mid == A.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (A.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | A.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | A.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | A.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | A.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
            bytewise = self.fw.fl.bytewise_params
            caps |= A.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if bytewise else A.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            self._send(m.autopilot_version_encode(caps, self.fw.fl.version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.fw.sysid))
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
            self._send(m.odometry_encode(int(self.fw.t * 1e6), A.MAV_FRAME_LOCAL_NED, A.MAV_FRAME_BODY_FRD, p[0], p[1], p[2], q,
                                         v_body[0], v_body[1], v_body[2], w[0], w[1], w[2], nan21, nan21, 0,
                                         A.MAV_ESTIMATOR_TYPE_VIO, 100))
        elif mid in (A.MAVLINK_MSG_ID_HOME_POSITION, A.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            ml = self.fw.sc.mavlink
            if mid == A.MAVLINK_MSG_ID_HOME_POSITION:
                lat, lon = _geodetic(ml.origin_lat_deg, ml.origin_lon_deg, self.fw.origin)
                # q: the take-off heading (the local frame's yaw against north)
                h = frames.yaw_enu_to_ned(self.fw.yaw0)
                q = [math.cos(h / 2), 0.0, 0.0, math.sin(h / 2)]
                self._send(m.home_position_encode(lat, lon, int(ml.origin_alt_m * 1000), 0.0, 0.0, 0.0, q, 0.0, 0.0, 0.0,
                                                  int(self.fw.t * 1e6)))
            else:
                p_world = frames.local_to_world(tr.p_local, self.fw.origin, self.fw.yaw0)
                v_world = frames.yaw_matrix(self.fw.yaw0) @ tr.v_local
                lat, lon = _geodetic(ml.origin_lat_deg, ml.origin_lon_deg, p_world)
                vn = frames.enu_to_ned(v_world)
                Rw = frames.yaw_matrix(self.fw.yaw0) @ tr.R_local_body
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


