"""ArduPilot Copter: custom_mode = the mode number (ArduCopter mode.h); the swarm flies in GUIDED, where a
NAV_TAKEOFF takes off; GUID_TIMEOUT without setpoints stops velocity and acceleration commands (the vehicle
holds, still in GUIDED); it sends no ODOMETRY (it takes one, from a VIO)."""

from __future__ import annotations

import math

from mavswarm.wire.flavours.base import Flavour, Step, register
from mavswarm.wire.mavlink import mav2

MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
         "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "POSHOLD": 16, "BRAKE": 17, "SMART_RTL": 21}
GUIDED, BRAKE, LAND, STABILIZE = MODES["GUIDED"], MODES["BRAKE"], MODES["LAND"], MODES["STABILIZE"]
HOLDING = frozenset({BRAKE, STABILIZE, MODES["LOITER"], MODES["POSHOLD"], MODES["ALT_HOLD"]})  # no RC: these hold
NOT_ARMABLE = frozenset({LAND, MODES["RTL"], MODES["AUTO"]})


def name_of(mode: int) -> str:
    return next((k for k, v in MODES.items() if v == mode), f"MODE{mode}")


def params(sc, sysid: int, climb: float, land: float) -> dict[str, tuple[float, bool]]:
    return {
        "GUID_TIMEOUT": (3.0, False), "SYSID_THISMAV": (sysid, True), "FRAME_CLASS": (1, True),
        "PILOT_SPEED_UP": (100.0 * climb, False), "LAND_SPEED": (100.0 * land, False),  # [cm/s]
        "DISARM_DELAY": (2.0, True),
    }


def set_mode(fw, mode: int, now: float) -> int:
    A = mav2
    if mode not in MODES.values():
        return A.MAV_RESULT_UNSUPPORTED
    if mode not in HOLDING | {GUIDED, LAND}:
        return A.MAV_RESULT_DENIED
    if mode == LAND and fw.landed:
        fw.enter(mode)
        return A.MAV_RESULT_ACCEPTED
    if mode != GUIDED:
        fw.takeoff_alt = None
    fw.enter(mode)
    if mode == GUIDED:
        fw.hold_here()
    return A.MAV_RESULT_ACCEPTED


def arm_refusal(fw, now: float) -> str | None:
    return "Arm: Mode not armable" if fw.custom_mode in NOT_ARMABLE else None


def takeoff(fw, alt_param: float) -> int:
    if fw.custom_mode != GUIDED or not fw.landed:
        fw.statustext(mav2.MAV_SEVERITY_CRITICAL, "Takeoff: not in GUIDED" if fw.custom_mode != GUIDED else "Takeoff: already flying")
        return mav2.MAV_RESULT_FAILED
    fw.start_takeoff(alt_param if math.isfinite(alt_param) and alt_param > 0 else fw.sc.mavlink.takeoff_altitude_m)
    return mav2.MAV_RESULT_ACCEPTED


def on_offboard_loss(fw) -> None:
    if fw.target.kind in ("velocity", "accel"):  # velocity and acceleration commands stop, the vehicle holds
        fw.hold_here()
        fw.statustext(mav2.MAV_SEVERITY_WARNING, "Guided command timeout: holding")


FLAVOUR = register(Flavour(
    name="ardupilot", autopilot=mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, modes=MODES, offboard_mode=GUIDED, hold_mode=BRAKE,
    boot_mode=STABILIZE, land_mode=LAND, holding_modes=HOLDING,
    startup=(Step.SET_MODE, Step.ARM, Step.TAKEOFF_COMMAND, Step.CLIMB), stream_before_offboard=False,
    encode_mode=lambda mode: (float(mode), 0.0), decode_mode=lambda p2, p3: int(p2),
    name_of=name_of, params=params, offboard_timeout_param="GUID_TIMEOUT", disarm_delay_param="DISARM_DELAY",
    bytewise_params=False, version=(4 << 24) | (5 << 16) | (0 << 8) | 255, sends_odometry=False,
    set_mode=set_mode, arm_refusal=arm_refusal, takeoff=takeoff, on_disarm=lambda fw: None,
    on_takeoff_complete=lambda fw: None, on_offboard_loss=on_offboard_loss,
))
