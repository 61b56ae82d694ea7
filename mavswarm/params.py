"""The parameters every process reads from a scenario: the vehicle, its sensors and autopilot, the swarm
rules, the tracker — data only, in the configuration layer, so that a scenario (and the vehicle bridge, the
recorder, the CLI) is read without importing the roles that use them (world, agent, vehicle)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mavswarm.camera import CameraModel

G = 9.80665  # [m/s^2] standard gravity


@dataclass(frozen=True)
class VehicleParams:
    """One quadrotor's physical parameters (SI units). Defaults: a ~1 kg, 0.2 m arm MAV (DESIGN.md section 5)."""

    mass: float = 1.0  # [kg]
    arm: float = 0.2  # [m] rotor distance from the centre
    inertia: tuple[float, float, float] = (0.010, 0.010, 0.018)  # [kg m^2] diag(J)
    thrust_to_weight: float = 2.4  # [-] all four rotors at full thrust over weight
    yaw_moment_coeff: float = 0.0135  # [m] rotor drag torque per newton of thrust
    drag: float = 0.05  # [N s/m] linear body drag
    motor_tau: float = 0.0  # [s] first-order motor lag; 0 = instantaneous
    collision_radius: float = 0.2  # [m]

    @property
    def rotor_max(self) -> float:
        """[N] maximum thrust of one rotor."""
        return self.thrust_to_weight * self.mass * G / 4.0

    @property
    def J(self) -> np.ndarray:
        return np.diag(self.inertia)


def _cube_rig() -> tuple[tuple[float, float, float], ...]:
    # optical axes of the six cameras, body frame (FLU): front, back, left, right, up, down
    return ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))


@dataclass(frozen=True)
class SensorParams:
    camera_axes: tuple[tuple[float, float, float], ...] = field(default_factory=_cube_rig)
    fov_deg: float = 90.0  # [deg] full field of view of each (square) camera
    image_px: int = 480  # [px] image width = height
    pattern_diameter: float = 0.2  # [m] outer diameter D of the black-ring/white-disc pattern
    min_pixels: float = 14.0  # [px] smallest apparent pattern diameter the detector finds
    sigma_a_px: float = 0.2  # [px] WhyCon pattern-size noise (drives range noise)
    sigma_bearing_px: float = 0.1  # [px] image-position noise (drives bearing noise)
    dropout: float = 0.02  # [-] probability that a visible neighbour is missed
    occluder_radius: float = 0.15  # [m] radius of a MAV's body as an occluder
    obstacle_range: float = 6.0  # [m] obstacles sensed within this surface clearance
    obstacle_sigma: float = 0.02  # [m] noise on obstacle centres
    target_sigma: float = 0.02  # [m] noise on the target vector
    # image mode (DESIGN.md section 6): the world renders each camera, the agent detects the patterns
    mode: str = "detections"  # "detections": the world hands out noisy detections; "images": camera images
    inner_ratio: float = 50.0 / 122.0  # [-] white disc diameter / outer diameter (WhyCon's printed pattern)
    body_side: float = 0.3  # [m] each MAV is a cube this wide with one pattern panel on each face
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # OpenCV k1, k2, p1, p2, k3
    blur_px: float = 0.6  # [px] Gaussian blur sigma
    noise_px: float = 2.0  # [grey levels] pixel noise sigma
    exposure: float = 1.0  # [-] gain on the scene's radiance
    image_format: str = "jpeg"  # on the wire: "jpeg" or "png" (Foxglove CompressedImage), "raw" (RawImage mono8)
    jpeg_quality: int = 75  # measured: q 90 keeps the pixel noise (26 kB a frame), q 75 smooths it (9 kB)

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

    a: float = 5.0  # [1/m] e_ij steepness
    b: float = 4.0  # [-] e_ij offset
    c: float = 0.6  # [-] e_ij peak limiter
    Kd: float = 1.5  # [1/s^2 per m] spring gain, eq. (3)
    Dd: float = 2.0  # [1/s] damper gain, eq. (3)
    Lr: float = 1.5  # [m] rest length of the spring
    Kg: float = 1.1  # [m/s^2] goal attraction, eq. (5)
    Dg: float = 2.0  # [1/s] goal damping, eq. (5)
    ao: float = -3.0  # [1/m] obstacle weight decay, eq. (7)
    bo: float = 100.0  # [m/s^2] obstacle weight scale, eq. (7)
    Ko: float = 1.5  # [1/s^2] obstacle spring, eq. (10)
    Do: float = 2.0  # [1/s] obstacle damper, eq. (10)
    a_max: float = 3.5  # [m/s^2] setpoint saturation
    min_speed: float = 0.1  # [m/s] below this the flight direction is the previous one
    goal_arrival_radius: float = 3.0  # [m] inside it the goal pull falls linearly to 0; 0 = eq. (5) literally
    saturation: str = "prioritized"  # "prioritized" (in the order of ``priority``) or "uniform" (scale F_swarm)
    # prioritized order (Reynolds 1987): close neighbours, obstacles, the other neighbours, the goal
    n_ref: float = 3.0  # [-] F_ind beyond d_close is scaled by min(1, n_ref / neighbours); 0 = eq. (2) literally
    d_close: float = 0.7  # [m] neighbours nearer than this act at full strength and first (collision avoidance)
    # the lower priorities (the other neighbours, the goal) never pull towards a neighbour nearer than d_close:
    # their component towards it is taken out (docs/rules.md: a neighbour that holds position is otherwise hit)
    keep_clear: bool = True
    # "paper": eqs. (6)-(10) with the MAV's own flight direction H_i; "relative": the same equations with the
    # MAV's motion relative to the obstacle, and away from a moving obstacle even when hovering (docs/rules.md)
    obstacle_rule: str = "relative"
    obstacle_radial: float = 1.0  # [-] relative rule: weight of "straight away" for an obstacle at >= 1 m/s
    # [s] the setpoint's delay to make up for: the rules act on the relative state predicted this far ahead
    # (agent.core.SwarmAgent._ahead); pipelined lockstep adds its one frame by itself (agent.node.lead_s)
    lead_s: float = 0.0


@dataclass(frozen=True)
class AutopilotParams:
    k_x: float = 2.0  # [N/m] position gain
    k_v: float = 2.5  # [N s/m] velocity gain
    k_R: float = 6.0  # [N m/rad] attitude gain
    k_W: float = 0.5  # [N m s/rad] rate gain
    v_max: float = 3.0  # [m/s] reference model speed limit
    tilt_max_deg: float = 35.0  # [deg]
    reset_distance: float = 1.0  # [m] reference reset when the vehicle is this far from it
    setpoint_timeout: float = 0.5  # [s] setpoint loss -> failsafe (hover)
    # [s] realtime: a setpoint answering a frame older than this is refused (it steers by where the others were
    # that long ago: a slow link destabilises the swarm); refused for setpoint_timeout, the vehicle holds
    setpoint_max_age: float = 0.25
    setpoint_resume_s: float = 1.0  # [s] a holding vehicle flies again after this long of setpoints without a break


@dataclass(frozen=True)
class TrackerParams:
    accel_sigma: float = 5.0  # [m/s^2] white-acceleration process noise of targets (MAVs accelerate at a_max and more)
    gate_chi2: float = 16.27  # chi-square 3 dof, 99.9 %
    confirm_hits: int = 3
    tentative_misses: int = 2
    max_misses: int = 8  # [frames] a confirmed track coasts this long through occlusions
    init_speed_sigma: float = 1.0  # [m/s] initial velocity uncertainty (about the MAV's own velocity)
    merge_distance: float = 0.12  # [m] two tracks this close are one target: the younger is dropped
    min_sigma: float = 0.01  # [m] floor on the measurement noise per axis (calibration, timing, attitude errors)
    backend: str = "batched"  # "batched" (compiled bank) or "filterpy" (one KalmanFilter per track)

