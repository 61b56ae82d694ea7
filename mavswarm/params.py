"""The parameters every process reads from a scenario: the vehicle, its sensors and autopilot, the swarm
rules, the tracker — data only, in the configuration layer, so that a scenario (and the vehicle bridge, the
recorder, the CLI) is read without importing the roles that use them (world, agent, vehicle)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mavswarm.camera import CameraModel
from mavswarm.fields import spec

G = 9.80665  # [m/s^2] standard gravity


@dataclass(frozen=True)
class VehicleParams:
    """One quadrotor's physical parameters (SI units). Defaults: a ~1 kg, 0.2 m arm MAV (DESIGN.md section 5)."""

    mass: float = spec(1.0, gt=0)  # [kg]
    arm: float = spec(0.2, gt=0)  # [m] rotor distance from the centre
    inertia: tuple[float, float, float] = (0.010, 0.010, 0.018)  # [kg m^2] diag(J)
    thrust_to_weight: float = spec(2.4, gt=0)  # [-] all four rotors at full thrust over weight
    yaw_moment_coeff: float = 0.0135  # [m] rotor drag torque per newton of thrust
    drag: float = spec(0.05, ge=0)  # [N s/m] linear body drag
    motor_tau: float = spec(0.0, ge=0)  # [s] first-order motor lag; 0 = instantaneous
    collision_radius: float = spec(0.2, gt=0)  # [m]

    @property
    def rotor_max(self) -> float:
        """[N] maximum thrust of one rotor."""
        return self.thrust_to_weight * self.mass * G / 4.0

    @property
    def J(self) -> np.ndarray:
        return np.diag(self.inertia)


def _axes(axes: tuple[tuple[float, float, float], ...]) -> tuple[tuple[float, float, float], ...]:
    if not axes or any(np.linalg.norm(a) == 0 for a in axes):
        raise ValueError("expected a non-empty list of non-zero [x, y, z] axes")
    return axes


def _cube_rig() -> tuple[tuple[float, float, float], ...]:
    # optical axes of the six cameras, body frame (FLU): front, back, left, right, up, down
    return ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))


@dataclass(frozen=True)
class SensorParams:
    camera_axes: tuple[tuple[float, float, float], ...] = spec(default_factory=_cube_rig, check=_axes)
    fov_deg: float = spec(90.0, gt=0)  # [deg] full field of view of each (square) camera
    image_px: int = spec(480, gt=0)  # [px] image width = height
    pattern_diameter: float = spec(0.2, gt=0)  # [m] outer diameter D of the black-ring/white-disc pattern
    min_pixels: float = spec(14.0, gt=0)  # [px] smallest apparent pattern diameter the detector finds
    sigma_a_px: float = spec(0.2, ge=0)  # [px] WhyCon pattern-size noise (drives range noise)
    sigma_bearing_px: float = spec(0.1, ge=0)  # [px] image-position noise (drives bearing noise)
    dropout: float = spec(0.02, ge=0, lt=1)  # [-] probability that a visible neighbour is missed
    occluder_radius: float = spec(0.15, ge=0)  # [m] radius of a MAV's body as an occluder
    obstacle_range: float = spec(6.0, ge=0)  # [m] obstacles sensed within this surface clearance
    obstacle_sigma: float = spec(0.02, ge=0)  # [m] noise on obstacle centres
    target_sigma: float = spec(0.02, ge=0)  # [m] noise on the target vector
    # image mode (DESIGN.md section 6): the world renders each camera, the agent detects the patterns
    # "detections": the world hands out noisy detections; "images": camera images
    mode: str = spec("detections", choices=("detections", "images"))
    inner_ratio: float = spec(50.0 / 122.0, gt=0, lt=0.9)  # [-] white disc diameter / outer diameter (WhyCon's printed pattern)
    body_side: float = spec(0.3, gt=0)  # [m] each MAV is a cube this wide with one pattern panel on each face
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # OpenCV k1, k2, p1, p2, k3
    blur_px: float = spec(0.6, ge=0)  # [px] Gaussian blur sigma
    noise_px: float = spec(2.0, ge=0)  # [grey levels] pixel noise sigma
    exposure: float = spec(1.0, gt=0)  # [-] gain on the scene's radiance
    # on the wire: "jpeg" or "png" (Foxglove CompressedImage), "raw" (RawImage mono8)
    image_format: str = spec("auto", choices=("auto", "jpeg", "png", "raw"))  # auto: raw through shared memory on one host, JPEG to others
    jpeg_quality: int = spec(75, ge=1, le=100)  # measured: q 90 keeps the pixel noise (26 kB a frame), q 75 smooths it (9 kB)

    @property
    def focal_px(self) -> float:
        """[px] focal length of a camera of ``image_px`` width and ``fov_deg`` field of view."""
        return 0.5 * self.image_px / np.tan(np.radians(self.fov_deg) / 2.0)

    def camera_model(self) -> CameraModel:
        """The intrinsics and distortion every camera of the rig shares."""
        return CameraModel.from_fov(self.fov_deg, self.image_px, dist=self.distortion)

    @property
    def max_range(self) -> float:
        """[m] the range at which a pattern spans exactly ``min_pixels``."""
        return self.focal_px * self.pattern_diameter / self.min_pixels

    @property
    def range_coeff(self) -> float:
        """[1/m] WhyCon's range noise is sigma_r = range_coeff z^2 at range z: range_coeff = 2 sigma_a / (f D).
        The one source of the coefficient: the world's noise and the agent's covariance both take it
        (mavswarm.perception.noise)."""
        return 2.0 * self.sigma_a_px / (self.focal_px * self.pattern_diameter)

    @property
    def sigma_bearing(self) -> float:
        """[rad] bearing noise."""
        return self.sigma_bearing_px / self.focal_px


@dataclass(frozen=True)
class RuleParams:
    """The paper's constants are the defaults; Lr is chosen per scenario (see docs/lr.md)."""

    a: float = spec(5.0, gt=0)  # [1/m] e_ij steepness
    b: float = 4.0  # [-] e_ij offset
    c: float = spec(0.6, gt=0)  # [-] e_ij peak limiter
    Kd: float = spec(1.5, ge=0)  # [1/s^2 per m] spring gain, eq. (3)
    Dd: float = spec(2.0, ge=0)  # [1/s] damper gain, eq. (3)
    Lr: float = spec(1.5, gt=0)  # [m] rest length of the spring
    Kg: float = spec(1.1, ge=0)  # [m/s^2] goal attraction, eq. (5)
    Dg: float = spec(2.0, ge=0)  # [1/s] goal damping, eq. (5)
    ao: float = -3.0  # [1/m] obstacle weight decay, eq. (7)
    bo: float = spec(100.0, ge=0)  # [m/s^2] obstacle weight scale, eq. (7)
    Ko: float = spec(1.5, ge=0)  # [1/s^2] obstacle spring, eq. (10)
    Do: float = spec(2.0, ge=0)  # [1/s] obstacle damper, eq. (10)
    a_max: float = spec(3.5, gt=0)  # [m/s^2] setpoint saturation
    min_speed: float = spec(0.1, ge=0)  # [m/s] below this the flight direction is the previous one
    goal_arrival_radius: float = 3.0  # [m] inside it the goal pull falls linearly to 0; 0 = eq. (5) literally
    # "prioritized" (in the order of ``priority``) or "uniform" (scale F_swarm)
    saturation: str = spec("prioritized", choices=("prioritized", "uniform"))
    # prioritized order (Reynolds 1987): close neighbours, obstacles, the other neighbours, the goal
    n_ref: float = 3.0  # [-] F_ind beyond d_close is scaled by min(1, n_ref / neighbours); 0 = eq. (2) literally
    d_close: float = 0.7  # [m] neighbours nearer than this act at full strength and first (collision avoidance)
    # the lower priorities (the other neighbours, the goal) never pull towards a neighbour nearer than d_close:
    # their component towards it is taken out (docs/rules.md: a neighbour that holds position is otherwise hit)
    keep_clear: bool = True
    # "paper": eqs. (6)-(10) with the MAV's own flight direction H_i; "relative": the same equations with the
    # MAV's motion relative to the obstacle, and away from a moving obstacle even when hovering (docs/rules.md)
    obstacle_rule: str = spec("relative", choices=("paper", "relative"))
    obstacle_radial: float = 1.0  # [-] relative rule: weight of "straight away" for an obstacle at >= 1 m/s
    # [s] the setpoint's delay to make up for: the rules act on the relative state predicted this far ahead
    # (agent.kernel.act); pipelined lockstep adds its one frame by itself (agent.node.lead_s)
    lead_s: float = spec(0.0, ge=0)


@dataclass(frozen=True)
class AutopilotParams:
    k_x: float = spec(2.0, ge=0)  # [N/m] position gain
    k_v: float = spec(2.5, ge=0)  # [N s/m] velocity gain
    k_R: float = spec(6.0, ge=0)  # [N m/rad] attitude gain
    k_W: float = spec(0.5, ge=0)  # [N m s/rad] rate gain
    v_max: float = spec(3.0, gt=0)  # [m/s] reference model speed limit
    tilt_max_deg: float = spec(35.0, gt=0)  # [deg]
    reset_distance: float = spec(1.0, gt=0)  # [m] reference reset when the vehicle is this far from it
    setpoint_timeout: float = spec(0.5, gt=0)  # [s] setpoint loss -> failsafe (hover)
    # [s] realtime: a setpoint answering a frame older than this is refused (it steers by where the others were
    # that long ago: a slow link destabilises the swarm); refused for setpoint_timeout, the vehicle holds
    setpoint_max_age: float = spec(0.25, gt=0)
    setpoint_resume_s: float = spec(1.0, ge=0)  # [s] a holding vehicle flies again after this long of setpoints without a break


@dataclass(frozen=True)
class TrackerParams:
    accel_sigma: float = spec(5.0, ge=0)  # [m/s^2] white-acceleration process noise of targets (MAVs accelerate at a_max and more)
    gate_chi2: float = spec(16.27, gt=0)  # chi-square 3 dof, 99.9 %
    confirm_hits: int = spec(3, gt=0)
    tentative_misses: int = spec(2, ge=0)
    max_misses: int = spec(8, ge=0)  # [frames] a confirmed track coasts this long through occlusions
    init_speed_sigma: float = spec(1.0, ge=0)  # [m/s] initial velocity uncertainty (about the MAV's own velocity)
    merge_distance: float = spec(0.12, ge=0)  # [m] two tracks this close are one target: the younger is dropped
    min_sigma: float = 0.01  # [m] floor on the measurement noise per axis (calibration, timing, attitude errors)
    backend: str = spec("batched", choices=("batched", "filterpy"))  # "batched" (compiled bank) or "filterpy" (one KalmanFilter per track)

