"""The simulated fleet (``mavswarm world --mavlink``) flown by MAVLink clients nobody here wrote: MAVSDK
(PX4 flavour) and pymavlink's mavutil as a ground station (ArduPilot flavour), and MAVLink 2 signing."""

import subprocess
import time

import pytest

from mavswarm.wire.mavlink import mav2, mavutil
from tests.conftest import free_udp_port, start_router


def start_world(procs, namespace, flavour, port, *extra):
    endpoint = start_router(procs)
    return procs.start(["world", "--mavlink", "--flavour", flavour, "--scenario", "exp4", "--agents", "1",
                        "--duration", "300", "--mavlink-port", str(port), "--connect", endpoint,
                        "--namespace", namespace, *extra], stderr=subprocess.DEVNULL)


def wait_for(cond, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout} s")


def test_mavsdk_flies_the_px4_flavour(procs, namespace):
    """MAVSDK: connect, healthy local position, arm, take off, offboard 1 m/s north for 2 s (>= 1.5 m north
    in the vehicle's local frame), land, disarm."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
    from mavsdk.plugins.telemetry import Telemetry

    port = free_udp_port()
    start_world(procs, namespace, "px4", port)
    with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = sdk.first_autopilot(timeout_s=60)
        assert system is not None, "MAVSDK found no autopilot"
        tel, action, offboard = Telemetry(system), Action(system), Offboard(system)
        wait_for(lambda: tel.health().is_local_position_ok and tel.health().is_home_position_ok, 30, "healthy local position")
        action.arm()
        wait_for(tel.armed, 5, "armed")
        action.takeoff()
        wait_for(lambda: tel.position_velocity_ned().position.down_m < -2.3 and tel.in_air(), 30, "take-off")
        time.sleep(1.0)  # let it settle at the take-off altitude
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        offboard.start()
        start = tel.position_velocity_ned().position
        offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
        time.sleep(2.0)
        end = tel.position_velocity_ned().position
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        assert end.north_m - start.north_m >= 1.5
        assert abs(end.east_m - start.east_m) < 0.3
        offboard.stop()
        action.land()
        wait_for(lambda: not tel.in_air(), 30, "landed")
        action.disarm()
        wait_for(lambda: not tel.armed(), 5, "disarmed")


def newest(conn, mtype, timeout=5.0):
    """The newest message of ``mtype`` (everything older that queued up is read and dropped)."""
    msg = conn.recv_match(type=mtype, blocking=True, timeout=timeout)
    while True:
        more = conn.recv_match(type=mtype, blocking=False)
        if more is None:
            return msg
        msg = more


def ack(conn, command, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if m is not None and m.command == command:
            return m.result
    return None


def test_pymavlink_ground_station_flies_the_ardupilot_flavour(procs, namespace):
    """mavutil as a GCS: GUIDED, arm, takeoff, an acceleration setpoint north: the vehicle moves north."""
    port = free_udp_port()
    start_world(procs, namespace, "ardupilot", port)
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    try:
        hb = conn.wait_heartbeat(timeout=60)
        assert hb is not None and hb.autopilot == mav2.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == mav2.MAV_TYPE_QUADROTOR
        assert conn.flightmode == "STABILIZE"
        conn.set_mode("GUIDED")
        wait_for(lambda: newest(conn, "HEARTBEAT").custom_mode == 4, 5, "GUIDED")
        conn.arducopter_arm()
        assert ack(conn, mav2.MAV_CMD_COMPONENT_ARM_DISARM) == mav2.MAV_RESULT_ACCEPTED
        conn.mav.command_long_send(conn.target_system, conn.target_component, mav2.MAV_CMD_NAV_TAKEOFF, 0,
                                   0, 0, 0, 0, 0, 0, 3.0)
        assert ack(conn, mav2.MAV_CMD_NAV_TAKEOFF) == mav2.MAV_RESULT_ACCEPTED
        wait_for(lambda: newest(conn, "LOCAL_POSITION_NED").z < -2.85, 20, "take-off to 3 m")
        wait_for(lambda: abs(newest(conn, "LOCAL_POSITION_NED").vz) < 0.1, 10, "at rest")
        p0 = newest(conn, "LOCAL_POSITION_NED")
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:  # 1 m/s^2 north, acceleration type_mask, at 20 Hz
            conn.mav.set_position_target_local_ned_send(0, conn.target_system, conn.target_component,
                                                        mav2.MAV_FRAME_LOCAL_NED, 0b110000111111, 0, 0, 0, 0, 0, 0,
                                                        1.0, 0.0, 0.0, 0, 0)
            time.sleep(0.05)
        p1 = newest(conn, "LOCAL_POSITION_NED")
        assert p1.x - p0.x > 0.5 and p1.vx > 0.5  # north, and still speeding north
        assert abs(p1.y - p0.y) < 0.2 and abs(p1.z - p0.z) < 0.3
    finally:
        conn.close()


def test_signing_refuses_an_unsigned_arm_and_takes_a_signed_one(procs, namespace, tmp_path):
    key_file = tmp_path / "swarm.key"
    key_file.write_text("a passphrase only this swarm knows\n")
    port = free_udp_port()
    start_world(procs, namespace, "px4", port, "--signing-key", str(key_file))
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    try:
        hb = conn.wait_heartbeat(timeout=60)
        assert hb is not None and hb.get_msgbuf()[2] & mav2.MAVLINK_IFLAG_SIGNED  # the vehicle signs what it sends
        conn.mav.command_long_send(conn.target_system, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert ack(conn, mav2.MAV_CMD_COMPONENT_ARM_DISARM, timeout=2.0) is None  # ignored: no answer at all
        assert not newest(conn, "HEARTBEAT").base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED
        import hashlib

        conn.setup_signing(hashlib.sha256(b"a passphrase only this swarm knows").digest(), sign_outgoing=True)
        conn.mav.command_long_send(conn.target_system, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert ack(conn, mav2.MAV_CMD_COMPONENT_ARM_DISARM) == mav2.MAV_RESULT_ACCEPTED
        wait_for(lambda: newest(conn, "HEARTBEAT").base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED, 3, "armed")
    finally:
        conn.close()


def test_parameters_and_message_intervals_over_mavutil(procs, namespace):
    """The parameter protocol (read, list, set; PX4 encodes integers byte-wise) and SET_MESSAGE_INTERVAL."""
    port = free_udp_port()
    start_world(procs, namespace, "px4", port)
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    try:
        assert conn.wait_heartbeat(timeout=60) is not None
        conn.param_fetch_one("COM_OF_LOSS_T")
        v = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
        assert v.param_id == "COM_OF_LOSS_T" and v.param_value == pytest.approx(0.5)
        conn.param_set_send("MIS_TAKEOFF_ALT", 4.0)
        v = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
        assert v.param_id == "MIS_TAKEOFF_ALT" and v.param_value == pytest.approx(4.0)
        conn.param_fetch_all()
        names = set()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if m is not None:
                names.add(m.param_id)
                if len(names) == m.param_count:
                    break
        assert {"COM_OF_LOSS_T", "MIS_TAKEOFF_ALT", "MAV_SYS_ID"} <= names
        conn.mav.command_long_send(conn.target_system, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                   mav2.MAVLINK_MSG_ID_ODOMETRY, 100_000, 0, 0, 0, 0, 0)
        assert ack(conn, mav2.MAV_CMD_SET_MESSAGE_INTERVAL) == mav2.MAV_RESULT_ACCEPTED
        odo = conn.recv_match(type="ODOMETRY", blocking=True, timeout=5)
        assert odo is not None and odo.frame_id == mav2.MAV_FRAME_LOCAL_NED and odo.child_frame_id == mav2.MAV_FRAME_BODY_FRD
        conn.mav.command_long_send(conn.target_system, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0,
                                   mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        av = conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=5)
        assert av is not None and av.capabilities & mav2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    finally:
        conn.close()
