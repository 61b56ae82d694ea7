"""PX4: custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h); the swarm flies in OFFBOARD, which
needs setpoints streaming before it is entered; take-off by position setpoints; offboard loss (COM_OF_LOSS_T)
switches to Hold (AUTO_LOITER), as PX4 does without RC (COM_OBL_RC_ACT)."""

from __future__ import annotations

import math

from mavswarm.wire.flavours.base import Flavour, Step, register
from mavswarm.wire.mavlink import mav2

MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6, "FOLLOW_TARGET": 8, "PRECLAND": 9}


def custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def mode_parts(mode: int) -> tuple[int, int]:
    return (mode >> 16) & 0xFF, (mode >> 24) & 0xFF


OFFBOARD = custom_mode(6)
HOLD = custom_mode(4, 3)  # AUTO_LOITER
TAKEOFF = custom_mode(4, 2)
LAND = custom_mode(4, 6)
POSCTL = custom_mode(3)
MODES = {**{k: custom_mode(v) for k, v in MAIN.items() if k != "AUTO"}, **{f"AUTO_{k}": custom_mode(4, v) for k, v in AUTO_SUB.items()}}
HOLDING = frozenset({HOLD, POSCTL})  # no RC here: Position holds too


def name_of(mode: int) -> str:
    main, sub = mode_parts(mode)
    mname = next((k for k, v in MAIN.items() if v == main), f"MAIN{main}")
    if mname == "AUTO":
        return "AUTO_" + next((k for k, v in AUTO_SUB.items() if v == sub), f"SUB{sub}")
    return mname


def params(sc, sysid: int, climb: float, land: float) -> dict[str, tuple[float, bool]]:
    return {
        "COM_OF_LOSS_T": (sc.autopilot.setpoint_timeout, False), "MIS_TAKEOFF_ALT": (sc.mavlink.takeoff_altitude_m, False),
        "MPC_TKO_SPEED": (climb, False), "MPC_LAND_SPEED": (land, False), "COM_DISARM_LAND": (2.0, False),
        "MAV_SYS_ID": (sysid, True), "SYS_AUTOSTART": (4001, True), "SYS_HITL": (0, True),
        "CAL_GYRO0_ID": (1, True), "CAL_ACC0_ID": (1, True), "CAL_MAG0_ID": (1, True),
    }


def set_mode(fw, mode: int, now: float) -> int:
    A = mav2
    if mode == OFFBOARD:
        if not fw.offboard_fresh(now):
            fw.statustext(A.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return A.MAV_RESULT_TEMPORARILY_REJECTED
        fw.takeoff_alt = None
        fw.enter(mode)
        return A.MAV_RESULT_ACCEPTED
    if mode in HOLDING:
        fw.takeoff_alt = None
        fw.enter(mode)
        return A.MAV_RESULT_ACCEPTED
    if mode == TAKEOFF:
        return fw.takeoff(math.nan)
    if mode == LAND:
        if fw.landed:
            return A.MAV_RESULT_DENIED
        fw.enter(mode)
        return A.MAV_RESULT_ACCEPTED
    return A.MAV_RESULT_UNSUPPORTED


def arm_refusal(fw, now: float) -> str | None:
    if fw.custom_mode == OFFBOARD and not fw.offboard_fresh(now):
        return "Arming denied: no offboard setpoints"
    return None


def takeoff(fw, alt_param: float) -> int:
    # param 7 is an altitude above mean sea level; NaN takes MIS_TAKEOFF_ALT
    alt = alt_param - fw.sc.mavlink.origin_alt_m if math.isfinite(alt_param) else fw.param("MIS_TAKEOFF_ALT")
    if alt <= 0.5:
        return mav2.MAV_RESULT_DENIED
    fw.custom_mode = TAKEOFF
    fw.start_takeoff(alt)
    return mav2.MAV_RESULT_ACCEPTED


def on_disarm(fw) -> None:
    if fw.custom_mode in (LAND, TAKEOFF):
        fw.custom_mode = HOLD


def on_takeoff_complete(fw) -> None:
    fw.custom_mode = HOLD  # PX4 loiters after a take-off


def on_offboard_loss(fw) -> None:
    fw.custom_mode = HOLD
    fw.hold_here()
    fw.statustext(mav2.MAV_SEVERITY_WARNING, "Failsafe activated: offboard signal lost, holding")


FLAVOUR = register(Flavour(
    name="px4", autopilot=mav2.MAV_AUTOPILOT_PX4, modes=MODES, offboard_mode=OFFBOARD, hold_mode=HOLD, boot_mode=HOLD,
    land_mode=LAND, holding_modes=HOLDING,
    startup=(Step.PRESTREAM, Step.SET_MODE, Step.ARM, Step.CLIMB_BY_SETPOINTS), stream_before_offboard=True,
    encode_mode=lambda mode: tuple(float(x) for x in mode_parts(mode)), decode_mode=lambda p2, p3: custom_mode(int(p2), int(p3)),
    name_of=name_of, params=params, offboard_timeout_param="COM_OF_LOSS_T", disarm_delay_param="COM_DISARM_LAND",
    bytewise_params=True, version=(1 << 24) | (15 << 16) | (0 << 8) | 255, sends_odometry=True,
    set_mode=set_mode, arm_refusal=arm_refusal, takeoff=takeoff, on_disarm=on_disarm,
    on_takeoff_complete=on_takeoff_complete, on_offboard_loss=on_offboard_loss,
))
