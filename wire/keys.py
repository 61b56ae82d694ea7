"""Every Zenoh key expression mavswarm uses, in one place (DESIGN.md section 3)."""

from __future__ import annotations

import re

DEFAULT_NAMESPACE = "mavswarm"
_NS_RE = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


def check_namespace(ns: str) -> str:
    """Return ``ns`` if it is a valid namespace (key chunks of letters, digits, '_' and '-')."""
    if not _NS_RE.match(ns):
        raise ValueError(
            f"namespace {ns!r} is invalid: use '/'-separated chunks of letters, digits, '_' or '-'"
        )
    return ns


def clock(ns: str) -> str:
    return f"{ns}/world/clock"


def replay_clock(ns: str) -> str:
    return f"{ns}/replay/clock"


def truth(ns: str) -> str:
    return f"{ns}/world/truth"


def scene(ns: str) -> str:
    return f"{ns}/world/scene"


def tf(ns: str) -> str:
    return f"{ns}/world/tf"


def events(ns: str) -> str:
    return f"{ns}/world/events"


def sensors(ns: str, i: int) -> str:
    return f"{ns}/agent/{i}/sensors"


def camera(ns: str, i: int, c: int) -> str:
    return f"{ns}/agent/{i}/camera/{c}"


def camera_any(ns: str, i: int) -> str:
    """Every camera image of agent i (not the calibrations, one level below)."""
    return f"{ns}/agent/{i}/camera/*"


def camera_calibration(ns: str, i: int, c: int) -> str:
    return f"{ns}/agent/{i}/camera/{c}/calibration"


def camera_index(key: str) -> int | None:
    """c in ``.../camera/<c>``, or None."""
    head, _, tail = key.rpartition("/camera/")
    return int(tail) if head and tail.isdigit() else None


def is_camera_image(key: str) -> bool:
    """Whether ``key`` is one of image mode's camera images (``.../agent/<i>/camera/<c>``)."""
    return camera_index(key) is not None


def camera_detections(ns: str, i: int) -> str:
    """MAVLink mode: what MAV i's cameras detect (world -> vehicle bridge i)."""
    return f"{ns}/agent/{i}/camera/detections"


def vehicle_status(ns: str, i: int) -> str:
    return f"{ns}/vehicle/{i}/status"


def vehicle_status_any(ns: str) -> str:
    return f"{ns}/vehicle/*/status"


def alive_vehicle(ns: str, i: int) -> str:
    return f"{ns}/alive/vehicle/{i}"


def setpoint(ns: str, i: int) -> str:
    return f"{ns}/agent/{i}/setpoint"


def setpoint_any(ns: str) -> str:
    return f"{ns}/agent/*/setpoint"


def status(ns: str, i: int) -> str:
    return f"{ns}/agent/{i}/status"


def status_any(ns: str) -> str:
    return f"{ns}/agent/*/status"


def alive_world(ns: str) -> str:
    return f"{ns}/alive/world"


def alive_agent(ns: str, i: int) -> str:
    return f"{ns}/alive/agent/{i}"


def alive_any(ns: str) -> str:
    return f"{ns}/alive/**"


def alive_epoch(ns: str, epoch: int) -> str:
    """The token that announces a world session's (or bridge's) epoch (pb.SensorFrame.epoch)."""
    return f"{ns}/alive/epoch/{epoch:016x}"


def alive_epochs(ns: str) -> str:
    return f"{ns}/alive/epoch/*"


def epoch_of(ns: str, key: str) -> int | None:
    """The epoch a ``<ns>/alive/epoch/<hex>`` token announces; None when the key is not one."""
    prefix = f"{ns}/alive/epoch/"
    if not key.startswith(prefix):
        return None
    try:
        return int(key[len(prefix):], 16)
    except ValueError:
        return None


def new_epoch() -> int:
    """A session's epoch: 64 random bits, never 0."""
    import secrets

    return secrets.randbits(64) or 1


def everything(ns: str) -> str:
    return f"{ns}/**"


def agent_id_from_key(key: str, ns: str) -> int | None:
    """Agent index in ``<ns>/agent/<i>/...`` or ``<ns>/alive/agent/<i>``; None when the key is not one."""
    for prefix in (f"{ns}/agent/", f"{ns}/alive/agent/"):
        if key.startswith(prefix):
            head = key[len(prefix):].split("/", 1)[0]
            if head.isdigit():
                return int(head)
    return None
