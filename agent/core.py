"""The agent's pipeline, free of I/O: sensor frame -> tracks -> swarm force -> acceleration setpoint.

1. Rotate body-frame measurements into the local level frame with the MAV's own attitude.
2. Integrate the MAV's velocity into an odometry position (the trackers' frame).
3. Track neighbours, obstacles and the target.
4. Apply eqs. (2)-(11) and saturate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mavswarm.agent.rules import Forces, RuleParams, Rules, evaluate, flight_direction
from mavswarm.agent.tracker import TargetFilter, Tracker, TrackerParams, TrackView
from mavswarm.params import SensorParams
from mavswarm.wire.frames import quat_to_matrix


@dataclass(frozen=True)
class SensorInput:
    """One decoded sensor frame (see wire SensorFrame); body-frame vectors, local-frame attitude/velocity."""

    t: float  # [s] sim time
    tick: int
    q_local_body: np.ndarray  # (4,) x, y, z, w
    v_local: np.ndarray  # (3,) [m/s]
    neighbours_body: np.ndarray  # (M, 3) [m]
    obstacles_body: np.ndarray  # (K, 3) [m] centres
    obstacle_radius: np.ndarray  # (K,) [m]
    target_body: np.ndarray | None  # (3,) [m] or None


@dataclass(frozen=True)
class AgentOutput:
    accel: np.ndarray  # (3,) local frame [m/s^2]
    forces: Forces
    tracks: TrackView  # confirmed neighbour tracks relative to the MAV, local frame axes
    tentative: int


@dataclass
class SwarmAgent:
    rules: RuleParams = field(default_factory=RuleParams)
    camera: SensorParams = field(default_factory=SensorParams)  # the rig's WhyCon noise model, as the world simulates it
    tracker_params: TrackerParams = field(default_factory=TrackerParams)
    p_odom: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t_last: float | None = None
    v_last: np.ndarray | None = None
    H_prev: np.ndarray | None = None
    lead_s: float = 0.0  # [s] the rules act on the relative positions this far ahead (the setpoint's delay, see _ahead)

    def __post_init__(self) -> None:
        self.neighbours = Tracker(self.tracker_params, self.camera.range_coeff, self.camera.sigma_bearing)
        backend = self.tracker_params.backend
        cam = self.camera
        # obstacles: isotropic noise (min_sigma), slow motion; the target has a filter of its own
        obst = TrackerParams(accel_sigma=1.0, confirm_hits=2, max_misses=15, merge_distance=0.3,
                             min_sigma=max(cam.obstacle_sigma, 1e-3), backend=backend)
        self.obstacles = Tracker(obst, 0.0, 0.0)  # no range-dependent part
        self.target = TargetFilter(sigma=max(cam.target_sigma, 1e-3))
        self._rules = Rules.of(self.rules)

    def step(self, s: SensorInput) -> AgentOutput:
        dt = 0.0 if self.t_last is None else max(s.t - self.t_last, 0.0)
        self.t_last = s.t
        R_lb = quat_to_matrix(s.q_local_body)
        v = s.v_local
        # odometry: trapezoidal integration of the velocity (an end-point rule would bias every track's
        # velocity by a dt / 2 and feed the MAV's own acceleration back through the damper of eq. 3)
        v_prev = v if self.v_last is None else self.v_last
        self.p_odom = self.p_odom + 0.5 * (v_prev + v) * dt
        self.v_last = v

        # 1. body -> local level frame: rel_local = R_local_body rel_body (row-wise: rel @ R^T)
        nb = s.neighbours_body @ R_lb.T
        ob = s.obstacles_body @ R_lb.T
        tg = None if s.target_body is None else R_lb @ s.target_body

        # 2.-3. tracking in the odometry frame
        self.neighbours.step(dt, self.p_odom, v, nb)
        self.obstacles.step(dt, self.p_odom, v, ob, extra=s.obstacle_radius)
        self.target.step(dt, self.p_odom, v, tg)

        nb_view = self.neighbours.view(self.p_odom, v)
        L, dL = nb_view.rel, nb_view.vrel
        ob_view = self.obstacles.view(self.p_odom, v)
        L_oi, dL_oi = -ob_view.rel, -ob_view.vrel  # obstacle -> MAV
        L_ig, dL_ig = self.target.relative(self.p_odom, v)
        if self.lead_s > 0.0:
            L, L_oi, L_ig = self._ahead(L, dL, L_oi, dL_oi, L_ig, dL_ig)

        # 4. eqs. (2)-(11)
        H = flight_direction(v, self.H_prev, self.rules)
        self.H_prev = H
        forces = evaluate(L, dL, L_ig, dL_ig, L_oi, dL_oi, ob_view.extra, H, v, self._rules)
        tentative = len(self.neighbours) - len(nb_view.ids)
        return AgentOutput(forces.accel, forces, nb_view, tentative)

    def _ahead(self, L, dL, L_oi, dL_oi, L_ig, dL_ig):
        """The relative positions ``lead_s`` ahead, when this step's setpoint starts to act (pipelined
        lockstep: one frame), each carried on by its relative velocity; the velocities stay as measured.
        Measured over 10 seeds of sim1 and sim2 pipelined: also carrying the MAV's own velocity (and every
        relative one) on by the setpoint it flies meanwhile — the neighbours' accelerations unknown, taken
        as zero — cost sim1 a collision (seed 8, 0.328 m) for the one it saved in sim2; this form keeps both
        (worst 0.485 / 0.435 m)."""
        tau = self.lead_s
        return L + tau * dL, L_oi + tau * dL_oi, None if L_ig is None else L_ig + tau * dL_ig
