"""The flavour contract (``Flavour``: what the vehicle bridge and the simulated fleet know of an autopilot family)
and the registry of flavours by name and by heartbeat autopilot type.

The firmware rules are functions of the simulated firmware (``world.sitl.SimAutopilot``, passed in as ``fw``),
which offers them its state (``custom_mode``, ``armed``, ``landed``, ``takeoff_alt``, ``last_sp_t``, ``sc``) and a
few primitives (``enter(mode)``, ``hold_here()``, ``param(name)``, ``statustext(severity, text)``,
``start_takeoff(alt)``, ``offboard_fresh(now)``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

from mavswarm.wire.mavlink import mav2


class Step(Enum):
    """One step of a flavour's start-up sequence, as the vehicle bridge takes it."""

    PRESTREAM = "prestream"  # stream position setpoints for a while (the offboard mode needs them before)
    SET_MODE = "set_mode"  # DO_SET_MODE to the offboard mode, until acknowledged
    ARM = "arming"  # ARM_DISARM, until acknowledged
    TAKEOFF_COMMAND = "takeoff_cmd"  # NAV_TAKEOFF to the take-off altitude, until acknowledged
    CLIMB_BY_SETPOINTS = "climb_by_setpoints"  # climb by streamed position setpoints to the take-off altitude
    CLIMB = "climb"  # wait while the autopilot climbs to the take-off altitude by itself


@dataclass(frozen=True)
class Flavour:
    name: str
    autopilot: int  # MAV_AUTOPILOT_* in its heartbeat
    modes: Mapping[str, int]  # custom_mode by name (mode_name's answers)
    offboard_mode: int  # the mode the swarm flies in
    hold_mode: int  # commanded when the agent falls silent
    boot_mode: int  # the mode after boot
    land_mode: int
    holding_modes: frozenset[int]  # modes in which the firmware holds its position
    # the bridge
    startup: tuple[Step, ...]  # from a vehicle on the ground to one at take-off altitude
    stream_before_offboard: bool  # the offboard mode needs setpoints streaming before it is entered (and while)
    encode_mode: Callable[[int], tuple[float, float]]  # DO_SET_MODE params 2-3 for a custom_mode
    decode_mode: Callable[[float, float], int]  # ... and back
    name_of: Callable[[int], str]  # a custom_mode by name, e.g. 'AUTO_LOITER'
    # the simulated firmware
    # (scenario, sysid, climb speed [m/s], landing speed [m/s] the firmware flies) -> name: (value, integer)
    params: Callable[[Any, int, float, float], dict[str, tuple[float, bool]]]
    offboard_timeout_param: str  # the offboard/guided setpoint-loss timeout [s]
    disarm_delay_param: str  # landed this long -> disarm [s]
    bytewise_params: bool  # integer parameters byte-wise in PARAM_VALUE's float (else cast)
    version: int  # AUTOPILOT_VERSION.flight_sw_version
    sends_odometry: bool
    set_mode: Callable[[Any, int, float], int]  # (fw, custom_mode, now) -> MAV_RESULT
    arm_refusal: Callable[[Any, float], str | None]  # (fw, now) -> the STATUSTEXT refusing to arm, or None
    takeoff: Callable[[Any, float], int]  # (fw, NAV_TAKEOFF param 7) -> MAV_RESULT (calls fw.start_takeoff)
    on_disarm: Callable[[Any], None]
    on_takeoff_complete: Callable[[Any], None]
    on_offboard_loss: Callable[[Any], None]  # setpoints stopped for offboard_timeout_param in the offboard mode

    def mode_name(self, custom_mode: int) -> str:
        return self.name_of(custom_mode)

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        """MAV_CMD_DO_SET_MODE params 1-3 for ``custom_mode``."""
        return (float(mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), *self.encode_mode(custom_mode))

    def mode_from_set_mode(self, base_mode: float, p2: float, p3: float) -> int | None:
        """The custom_mode a MAV_CMD_DO_SET_MODE (params 1-3) asks for; None when it does not use custom modes."""
        if not int(base_mode) & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return self.decode_mode(p2, p3)


_REGISTRY: dict[str, Flavour] = {}


def register(fl: Flavour) -> Flavour:
    """Make ``fl`` known by name and by its heartbeat's autopilot type (a later one of either replaces it)."""
    for old in [n for n, f in _REGISTRY.items() if f.autopilot == fl.autopilot and n != fl.name]:
        del _REGISTRY[old]
    _REGISTRY[fl.name] = fl
    return fl


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def flavour(name: str) -> Flavour:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"flavour {name!r}: must be one of {', '.join(_REGISTRY)}") from None


def flavour_of_autopilot(autopilot: int) -> Flavour | None:
    return next((f for f in _REGISTRY.values() if f.autopilot == autopilot), None)
