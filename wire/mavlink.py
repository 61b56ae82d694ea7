"""MAVLink vocabulary shared by the vehicle bridge and the world's simulated autopilots: MAVLink 2 with the
ardupilotmega dialect (a superset of common), the flight modes of PX4 and ArduPilot Copter, type masks,
signing keys and connection URLs.

pymavlink reads ``MAVLINK20`` when it is first imported; this module sets it before importing, so import
pymavlink through here (``from wire.mavlink import mavutil, mav2``).
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

mavutil.set_dialect("ardupilotmega")

FLAVOURS = ("px4", "ardupilot")

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK)
IGNORE_POSITION = 0b0000_0000_0111
IGNORE_VELOCITY = 0b0000_0011_1000
IGNORE_ACCEL = 0b0001_1100_0000
FORCE_SET = 0b0010_0000_0000
IGNORE_YAW = 0b0100_0000_0000
IGNORE_YAW_RATE = 0b1000_0000_0000
ACCEL_ONLY = IGNORE_POSITION | IGNORE_VELOCITY | IGNORE_YAW | IGNORE_YAW_RATE  # 3135
VELOCITY_ONLY = IGNORE_POSITION | IGNORE_ACCEL | IGNORE_YAW | IGNORE_YAW_RATE
POSITION_ONLY = IGNORE_VELOCITY | IGNORE_ACCEL | IGNORE_YAW | IGNORE_YAW_RATE

MULTICOPTERS = {
    mav2.MAV_TYPE_QUADROTOR, mav2.MAV_TYPE_HEXAROTOR, mav2.MAV_TYPE_OCTOROTOR, mav2.MAV_TYPE_TRICOPTER,
    mav2.MAV_TYPE_COAXIAL, mav2.MAV_TYPE_DODECAROTOR, mav2.MAV_TYPE_DECAROTOR,
}

# ---- PX4: custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h) -------------------------
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6, "FOLLOW_TARGET": 8,
                "PRECLAND": 9}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def px4_mode_parts(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


PX4_OFFBOARD = px4_custom_mode(6)
PX4_HOLD = px4_custom_mode(4, 3)  # AUTO_LOITER
PX4_TAKEOFF = px4_custom_mode(4, 2)
PX4_LAND = px4_custom_mode(4, 6)
PX4_POSCTL = px4_custom_mode(3)

# ---- ArduPilot Copter: custom_mode = the mode number (ArduCopter mode.h) ----------------------------
AP_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
            "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "POSHOLD": 16, "BRAKE": 17, "SMART_RTL": 21}
AP_GUIDED = AP_MODES["GUIDED"]
AP_BRAKE = AP_MODES["BRAKE"]
AP_LAND = AP_MODES["LAND"]
AP_STABILIZE = AP_MODES["STABILIZE"]


def mode_name(flavour: str, custom_mode: int) -> str:
    """A heartbeat's custom_mode by name, e.g. 'OFFBOARD', 'AUTO_LOITER', 'GUIDED'."""
    if flavour == "px4":
        main, sub = px4_mode_parts(custom_mode)
        mname = next((k for k, v in PX4_MAIN.items() if v == main), f"MAIN{main}")
        if mname == "AUTO":
            return "AUTO_" + next((k for k, v in PX4_AUTO_SUB.items() if v == sub), f"SUB{sub}")
        return mname
    return next((k for k, v in AP_MODES.items() if v == custom_mode), f"MODE{custom_mode}")


@dataclass(frozen=True)
class Flavour:
    """What a bridge needs to know of an autopilot family."""

    name: str
    autopilot: int  # MAV_AUTOPILOT_*
    offboard_mode: int  # custom_mode the swarm flies in
    hold_mode: int  # custom_mode commanded when the agent falls silent

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        """MAV_CMD_DO_SET_MODE params 1-3 for ``custom_mode``."""
        base = float(mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.name == "px4":
            main, sub = px4_mode_parts(custom_mode)
            return base, float(main), float(sub)
        return base, float(custom_mode), 0.0


PX4 = Flavour("px4", mav2.MAV_AUTOPILOT_PX4, PX4_OFFBOARD, PX4_HOLD)
ARDUPILOT = Flavour("ardupilot", mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, AP_GUIDED, AP_BRAKE)


def flavour(name: str) -> Flavour:
    if name == "px4":
        return PX4
    if name == "ardupilot":
        return ARDUPILOT
    raise ValueError(f"flavour {name!r}: must be one of {', '.join(FLAVOURS)}")


def flavour_of_autopilot(autopilot: int) -> Flavour | None:
    return {mav2.MAV_AUTOPILOT_PX4: PX4, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUPILOT}.get(autopilot)


def mode_from_set_mode(fl: Flavour, base_mode: float, main: float, sub: float) -> int | None:
    """The custom_mode a MAV_CMD_DO_SET_MODE (params 1-3) asks for; None when it does not use custom modes."""
    if not int(base_mode) & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return None
    if fl.name == "px4":
        return px4_custom_mode(int(main), int(sub))
    return int(main)


# ---- signing keys ----------------------------------------------------------------------------------

class SigningKeyError(ValueError):
    """A signing key file that cannot be used."""


def load_signing_key(path: Path) -> bytes:
    """The 32-byte MAVLink 2 signing key in ``path``: 64 hex digits, or else any passphrase, hashed with
    SHA-256 as MAVProxy's ``signing setup PASSPHRASE`` and QGroundControl do."""
    try:
        text = Path(path).read_text().strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise SigningKeyError(f"--signing-key {path}: cannot read: {exc}") from None
    if not text:
        raise SigningKeyError(f"--signing-key {path}: the file is empty (64 hex digits or a passphrase)")
    if re.fullmatch(r"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode()).digest()


# ---- connection URLs -------------------------------------------------------------------------------

_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin", "serial")


def pymavlink_device(url: str) -> tuple[str, int]:
    """A connection URL as pymavlink's device string and baud rate.

    Takes pymavlink's forms (``udpin:0.0.0.0:14540``, ``udpout:host:port``, ``tcp:host:port``,
    ``/dev/ttyACM0``, ``/dev/ttyUSB0,57600``) and MAVSDK's (``udpin://0.0.0.0:14540``,
    ``udpout://host:port``, ``tcp://host:port``, ``serial:///dev/ttyUSB0:57600``)."""
    m = re.fullmatch(r"([a-z]+)://(.*)", url)
    if m:
        scheme, rest = m.groups()
        if scheme not in _SCHEMES:
            raise ValueError(f"--mavlink {url!r}: scheme {scheme!r} is not one of {', '.join(_SCHEMES)}")
        if scheme == "serial":
            dev, _, baud = rest.rpartition(":")
            if not dev or not baud.isdigit():
                raise ValueError(f"--mavlink {url!r}: expected serial:///dev/ttyUSB0:57600")
            return dev, int(baud)
        url = f"{scheme}:{rest}"
    if url.startswith("/") or url.upper().startswith("COM"):
        dev, _, baud = url.partition(",")
        return dev, int(baud) if baud.isdigit() else 57600
    scheme, _, rest = url.partition(":")
    if scheme not in _SCHEMES or not re.fullmatch(r"[^:]*:\d+", rest):
        raise ValueError(f"--mavlink {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                         "a serial device such as /dev/ttyUSB0,57600, or MAVSDK's udpin://HOST:PORT")
    return url, 115200
