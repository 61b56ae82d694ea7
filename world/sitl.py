"""The simulated fleet as MAVLink autopilots: each world vehicle also behaves like a PX4 or ArduPilot SITL
instance (DESIGN.md section 8), so a vehicle bridge, MAVSDK or a ground station flies it as it would a
real one.

One vehicle's autopilot is three parts: the message dispatch here (``SimAutopilot.handle``: decoded MAVLink
messages into its firmware's calls, the answers, the parameter protocol), the firmware's state machine
(``world.firmware``: modes, arming, take-off, landing, failsafes by the flavour's rules, the position controller
the world's autopilot follows) and its telemetry (``world.telemetry``), all through the ``MAVLink`` object it is
given, free of sockets. ``MavlinkFleet`` gives each vehicle a UDP socket, as PX4 SITL's offboard API does
(the vehicle sends to UDP ``remote_base + i`` and answers whoever talks to it).

Frames: MAVLink's local frame of vehicle i is its take-off frame (origin on the ground where it stands,
its own yaw offset in the world, NED); the body frame is FRD. Conversions come from ``wire.frames``.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
from dataclasses import dataclass

import numpy as np

from mavswarm.scenario import Scenario
from mavswarm.wire import frames
from mavswarm.wire.flavours import Flavour
from mavswarm.wire.mavlink import IGNORE_ACCEL, IGNORE_POSITION, IGNORE_VELOCITY, IGNORE_YAW, mav2
from mavswarm.world.firmware import Firmware, Target, VehicleTruth
from mavswarm.world.telemetry import DEFAULT_INTERVALS, Telemetry

log = logging.getLogger("mavswarm.world.sitl")


@dataclass
class Counters:
    rx: int = 0
    tx: int = 0
    malformed: int = 0
    foreign: int = 0  # addressed to another system
    unsupported: int = 0  # commands answered MAV_RESULT_UNSUPPORTED


class SimAutopilot(Firmware):
    """One simulated vehicle's autopilot on MAVLink: the messages it takes turned into its firmware's calls
    (``world.firmware.Firmware``), its answers and its telemetry (``world.telemetry.Telemetry``) sent back."""

    def __init__(self, index: int, fl: Flavour, sc: Scenario, mav: mav2.MAVLink):
        super().__init__(index, fl, sc)
        self.mav = mav
        self.counters = Counters()
        self.telem = Telemetry(self, mav, self._send)

    def _send(self, msg) -> None:
        self.mav.send(msg)
        self.counters.tx += 1

    def statustext(self, severity: int, text: str) -> None:
        self._send(self.mav.statustext_encode(severity, text.encode()[:50]))
        super().statustext(severity, text)

    def _ack(self, command: int, result: int, msg) -> None:
        self._send(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    @property
    def intervals(self) -> dict[int, float]:
        return self.telem.intervals

    def telemetry(self, now: float) -> None:
        """Send every message whose interval is due."""
        self.telem.due(now)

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
            result = self.set_mode(mode, now)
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
            self._ack(cmd, self.arm(p[0] >= 0.5, force=abs(p[1] - 21196.0) < 0.5, now=now), msg)
        elif cmd == A.MAV_CMD_DO_SET_MODE:
            self._ack(cmd, self.set_mode(self.fl.mode_from_set_mode(p[0], p[1], p[2]), now), msg)
        elif cmd == A.MAV_CMD_NAV_TAKEOFF:
            self._ack(cmd, self.takeoff(p[6]), msg)
        elif cmd == A.MAV_CMD_NAV_LAND:
            self._ack(cmd, self.land(), msg)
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
                self.telem.emit(mid)
            else:
                self._ack(cmd, A.MAV_RESULT_UNSUPPORTED, msg)
        elif cmd == A.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(cmd, A.MAV_RESULT_ACCEPTED, msg)
            self.telem.emit(A.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        else:
            self.counters.unsupported += 1
            self._ack(cmd, A.MAV_RESULT_UNSUPPORTED, msg)

    def _setpoint(self, msg, now: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED decoded into the firmware's local ENU target."""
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
        self.setpoint(tgt, now)

    def _param_value(self, k: int) -> None:
        name = self.param_names[k]
        prm = self.params[name]
        if prm.integer:
            ptype = mav2.MAV_PARAM_TYPE_INT32
            # integers byte-wise in the float field (PX4) or cast (ArduPilot)
            value = struct.unpack("<f", struct.pack("<i", int(prm.value)))[0] if self.fl.bytewise_params else float(prm.value)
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
            v = struct.unpack("<i", struct.pack("<f", msg.param_value))[0] if self.fl.bytewise_params else int(round(msg.param_value))
        else:
            v = float(msg.param_value)
        prm.value = v
        self._param_value(self.param_names.index(name))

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
