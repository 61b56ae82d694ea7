"""The agent's pipeline, free of I/O: sensor frame -> tracks -> swarm force -> acceleration setpoint.

1. Rotate body-frame measurements into the local level frame with the MAV's own attitude.
2. Integrate the MAV's velocity into an odometry position (the trackers' frame).
3. Track neighbours, obstacles and the target.
4. Apply eqs. (2)-(11) and saturate.

With the compiled tracker (the default) the frame is one call, ``kernel.agent_frame``; filterpy's filters are
Python's, so that backend runs the same compiled stages one by one around them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mavswarm.agent import kernel
from mavswarm.agent.rules import Forces, RuleParams, Rules
from mavswarm.agent.tracker import TargetFilter, Tracker, TrackerParams, TrackView, models_for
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


class AgentOutput:
    """A frame's answer: ``accel`` (3,), the setpoint in the local frame [m/s^2]; ``forces``, the rules' terms;
    ``tracks``, the confirmed neighbour tracks relative to the MAV (local frame axes); ``tentative``, how many
    tracks are not confirmed yet. ``forces`` and ``tracks`` are made when asked for (the node asks on the frames
    that carry a status, one in three): in a crowd every Python object made runs cold."""

    __slots__ = ("accel", "rows", "view", "tentative")

    def __init__(self, rows: np.ndarray, view: tuple, tentative: int):
        self.accel, self.rows, self.view, self.tentative = rows[4], rows, view, tentative

    @property
    def forces(self) -> Forces:
        return Forces.of(self.rows)

    @property
    def tracks(self) -> TrackView:
        return TrackView(*self.view)


@dataclass
class SwarmAgent:
    rules: RuleParams = field(default_factory=RuleParams)
    camera: SensorParams = field(default_factory=SensorParams)  # the rig's WhyCon noise model, as the world simulates it
    tracker_params: TrackerParams = field(default_factory=TrackerParams)
    p_odom: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t_last: float | None = None
    v_last: np.ndarray | None = None
    has_H: bool = False  # whether there is a flight direction H_prev yet
    H_prev: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lead_s: float = 0.0  # [s] the rules act on the relative positions this far ahead (the setpoint's delay, see kernel.act)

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
        self._sigmas = (self.tracker_params.accel_sigma, obst.accel_sigma, self.target.accel_sigma)
        self._one_call = backend == "batched"  # the whole frame compiled; filterpy's filters are Python's

    def step(self, s: SensorInput) -> AgentOutput:
        """One frame: ``kernel.agent_frame`` (odometry, rotation, the three trackers, the rules) in one compiled
        call; with the filterpy backend its stages one by one around filterpy's filters."""
        dt = 0.0 if self.t_last is None else max(s.t - self.t_last, 0.0)
        self.t_last = s.t
        R_lb = quat_to_matrix(s.q_local_body)
        v = s.v_local
        v_prev = v if self.v_last is None else self.v_last
        self.v_last = v
        has_tg = s.target_body is not None
        tg = s.target_body if has_tg else _ZERO3
        nb, ob, target = self.neighbours, self.obstacles, self.target
        if self._one_call:
            out = kernel.agent_frame(R_lb, v, v_prev, self.p_odom, dt, s.neighbours_body, s.obstacles_body,
                                     s.obstacle_radius, has_tg, tg, models_for(dt, self._sigmas), *nb.state(), nb.record,
                                     *ob.state(), ob.record, target.bank.x, target.bank.P, target.misses, target.R,
                                     target.max_misses, self.lead_s, self.has_H, self.H_prev, self._rules)
            self.p_odom = out[0]
            nb.set_state(out[1:9])
            ob.set_state(out[9:17])
            target.bank.x, target.bank.P, target.misses, self.has_H, self.H_prev, rows = out[17:23]
            view = out[23:]
        else:
            self.p_odom, nb_local, ob_local, tg_local = kernel.odometry(R_lb, v, v_prev, self.p_odom, dt, s.neighbours_body,
                                                                        s.obstacles_body, tg)
            nb.step(dt, self.p_odom, v, nb_local)
            ob.step(dt, self.p_odom, v, ob_local, extra=s.obstacle_radius)
            target.step(dt, self.p_odom, v, tg_local if has_tg else None)
            rows, self.has_H, self.H_prev, *view = kernel.act(
                nb.bank.x, nb.confirmed, nb.ids, nb.hits, nb.extra, ob.bank.x, ob.confirmed, ob.ids, ob.hits, ob.extra,
                target.bank.x, self.p_odom, v, self.lead_s, self.has_H, self.H_prev, self._rules)
        return AgentOutput(rows, tuple(view), len(nb) - len(view[0]))


_ZERO3 = np.zeros(3)  # no target in this frame (never written)
