"""MAVLink vocabulary shared by the vehicle bridge and the world's simulated autopilots: MAVLink 2 with the
ardupilotmega dialect (a superset of common), type masks, signing keys and connection URLs (each autopilot
family's modes and rules: ``mavswarm.wire.flavours``).

pymavlink reads ``MAVLINK20`` when it is first imported; this module sets it before importing, so import
pymavlink through here (``from wire.mavlink import mavutil, mav2``).
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

mavutil.set_dialect("ardupilotmega")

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
