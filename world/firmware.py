"""The simulated autopilot's firmware: its state machine, free of MAVLink's encoding (``world.sitl`` turns messages
into these calls and sends what it says; ``world.telemetry`` reports its state). Modes, arming, take-off, landing,
landed detection and the offboard-loss failsafe, each flavour's rules from ``mavswarm.wire.flavours`` (which call
back the primitives: enter, hold_here, param, statustext, start_takeoff, offboard_fresh, takeoff), and the
position controller whose accelerations the world's autopilot flies.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from mavswarm.scenario import Scenario
from mavswarm.wire import frames
from mavswarm.wire.flavours import Flavour
from mavswarm.wire.mavlink import mav2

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


class Firmware:
    """One simulated vehicle's firmware, of any flavour (its modes, parameters and mode rules)."""

    def __init__(self, index: int, fl: Flavour, sc: Scenario):
        self.index = index
        self.sysid = index + 1
        self.fl = fl
        self.sc = sc
        self.origin, self.yaw0 = sc.home_pose(index)
        self.params = {name: Param(v, integer) for name, (v, integer) in fl.params(sc, self.sysid, CLIMB_SPEED, LAND_SPEED).items()}
        self.param_names = sorted(self.params)
        self.armed = False
        self.custom_mode = fl.boot_mode
        self.landed = True
        self.target = Target("idle")
        self.takeoff_alt: float | None = None  # [m] climbing to this (take-off in progress)
        self.landing = False
        self.landed_since: float | None = None
        self.last_sp_t = -math.inf  # [s] newest setpoint
        self.sp_target: Target | None = None
        self.t = 0.0
        self.truth: VehicleTruth | None = None
        self.events: list[str] = []  # what a log or the world's events should say (drained by the caller)
        self.prearm_failure: str | None = None  # a failing pre-arm check (tests): arming is refused with it
        self.yaw_cmd: float | None = None  # [rad] local ENU yaw handed to the attitude controller, slewing

    # ---- primitives the flavour's rules use -------------------------------------------------------

    def param(self, name: str) -> float:
        return self.params[name].value

    def offboard_fresh(self, now: float) -> bool:
        """A setpoint came within the flavour's offboard-loss timeout."""
        return now - self.last_sp_t <= self.param(self.fl.offboard_timeout_param)

    def statustext(self, severity: int, text: str) -> None:
        """What the firmware says (a STATUSTEXT on the link: the MAVLink side sends it)."""
        self.events.append(text)

    def hold_here(self) -> None:
        p = np.zeros(3) if self.truth is None else self.truth.p_local.copy()
        self.target = Target("idle") if self.landed else Target("position", p)

    def enter(self, mode: int) -> None:
        if mode != self.custom_mode:
            log.info("vehicle %d: mode %s -> %s", self.index, self.fl.mode_name(self.custom_mode), self.fl.mode_name(mode))
        self.custom_mode = mode
        self.landing = mode == self.fl.land_mode
        if mode in self.fl.holding_modes and self.takeoff_alt is None:
            self.hold_here()

    @property
    def in_offboard(self) -> bool:
        return self.custom_mode == self.fl.offboard_mode

    def arm(self, arm: bool, force: bool, now: float) -> int:
        A = mav2
        if arm:
            if self.armed:
                return A.MAV_RESULT_ACCEPTED
            if self.prearm_failure is not None and not force:
                self.statustext(A.MAV_SEVERITY_CRITICAL, f"PreArm: {self.prearm_failure}")
                return A.MAV_RESULT_DENIED
            refusal = self.fl.arm_refusal(self, now)
            if refusal is not None:
                self.statustext(A.MAV_SEVERITY_CRITICAL, refusal)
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
        self.fl.on_disarm(self)
        self.landing = False

    def set_mode(self, mode: int | None, now: float) -> int:
        if mode is None:
            return mav2.MAV_RESULT_UNSUPPORTED
        return self.fl.set_mode(self, mode, now)

    def takeoff(self, alt_param: float) -> int:
        """NAV_TAKEOFF (param 7, in the flavour's sense) or the flavour's take-off mode."""
        if not self.armed:
            self.statustext(mav2.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return mav2.MAV_RESULT_DENIED
        return self.fl.takeoff(self, alt_param)

    def start_takeoff(self, alt: float) -> None:
        """Climb from here to ``alt`` [m above the take-off point]."""
        p = np.zeros(3) if self.truth is None else self.truth.p_local.copy()
        self.takeoff_alt = float(alt)
        self.target = Target("position", np.array([p[0], p[1], p[2]]))

    def land(self) -> int:
        """NAV_LAND."""
        if not self.armed or self.landed:
            return mav2.MAV_RESULT_DENIED
        self.enter(self.fl.land_mode)
        return mav2.MAV_RESULT_ACCEPTED

    def setpoint(self, tgt: Target, now: float) -> None:
        """A position, velocity or acceleration setpoint (local ENU), flown in the offboard mode."""
        self.last_sp_t = now
        self.sp_target = tgt
        if self.in_offboard and self.armed and self.takeoff_alt is None:
            self.target = tgt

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
                self.fl.on_takeoff_complete(self)
                self.statustext(mav2.MAV_SEVERITY_INFO, "Takeoff complete")
        elif self.landing and self.armed:
            self.target = Target("velocity", np.array([0.0, 0.0, -LAND_SPEED]))
            if z < LANDED_ALT and abs(vz) < 0.3:
                self.landed = True
                self.target = Target("idle")
                if self.landed_since is None:
                    self.landed_since = now
                delay = self.param(self.fl.disarm_delay_param)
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
        if self.armed and self.in_offboard and self.takeoff_alt is None and not self.offboard_fresh(now):
            self.fl.on_offboard_loss(self)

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
