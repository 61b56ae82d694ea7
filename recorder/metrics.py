"""Run metrics (DESIGN.md section 7), computed from truth alone, fed live by ``mavswarm run`` or from a
recording by ``mavswarm analyze`` — the same code, so both give the same numbers.

Definitions:
- ``collisions``: MAV pairs closer than twice the collision radius, counted once per contact (a pair must
  separate to count again), on the truth samples; ``obstacle_collisions`` likewise for MAV-obstacle contacts.
- ``min_obstacle_clearance_m``: smallest surface clearance minus the collision radius.
- ``equilibrium_time_s``: first time after which the mean closest-neighbour distance stays within
  +-``band`` of its settled value for ``hold`` seconds; the settled value is its mean over the scenario's
  settled window (reported with it).
- ``goal_reached_time_s``: first time the swarm's centroid is within ``goal_radius_m`` of the goal.
- ``final_components``: connected components of the sensing graph (MAVs within camera range) at the end.
- ``polarization``: Vasarhelyi's phi_corr, the mean cosine between the velocities of neighbours (pairs within
  camera range, both faster than 0.05 m/s), averaged over the truth samples where there are such pairs.
- ``localization_rmse_m``: every confirmed track an agent published against the nearest true neighbour
  (truth rotated into the agent's local frame), root mean square; ``localization_rmse_2m_m`` the same for
  neighbours within 2 m (where the camera sees them with patterns of >= 24 px).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from mavswarm.env import Obstacles


@dataclass
class MetricsAccumulator:
    agents: int
    collision_radius: float
    sensing_range: float
    obstacles: Obstacles
    goal: np.ndarray | None
    settled_window_s: tuple[float, float] = (4.0, 8.0)
    band: float = 0.10
    hold_s: float = 2.0
    goal_radius_m: float = 1.5
    body_side: float = 0.0  # image mode: the MAVs' cube, whose face centres are where the patterns are
    _attitude: dict[int, np.ndarray] = field(default_factory=dict)
    pattern_samples: list[np.ndarray] = field(default_factory=list)  # (M, 2) per status: true range, range error [m]
    t: list[float] = field(default_factory=list)
    mean_nn: list[float] = field(default_factory=list)
    local_yaw: dict[int, float] = field(default_factory=dict)
    _truth: dict[int, np.ndarray] = field(default_factory=dict)
    _truth_stamps: list[int] = field(default_factory=list)
    _pending_status: list[tuple[int, int, np.ndarray]] = field(default_factory=list)
    _contacts: set[tuple[int, int]] = field(default_factory=set)
    _obst_contacts: set[tuple[int, int]] = field(default_factory=set)
    collisions: int = 0
    obstacle_collisions: int = 0
    min_pair: float = math.inf
    min_clear: float = math.inf
    goal_time: float | None = None
    _pol_sum: float = 0.0
    _pol_n: int = 0
    _last_x: np.ndarray | None = None
    _last_t: float | None = None
    _x_final: np.ndarray | None = None
    _err2_sum: float = 0.0
    _err_n: int = 0
    loc_samples: list[np.ndarray] = field(default_factory=list)  # (M, 2) per status: true range, error [m]
    nn_hist: list[np.ndarray] = field(default_factory=list)  # (N,) per truth sample: closest-neighbour distance
    obstacle_hist: list[np.ndarray] = field(default_factory=list)  # (N,) per truth sample: to the closest obstacle surface

    def add_local_frame(self, i: int, yaw: float) -> None:
        self.local_yaw[i] = yaw
        if self._pending_status:
            pending, self._pending_status = self._pending_status, []
            for item in pending:
                self.add_status(*item)

    def add_truth(self, stamp_ns: int, x: np.ndarray) -> None:
        """Truth positions (N, 3) of every vehicle at sim time ``stamp_ns``."""
        if stamp_ns in self._truth:
            return  # a repeated final sample
        t = stamp_ns * 1e-9
        self._truth[stamp_ns] = x
        self._truth_stamps.append(stamp_ns)  # truth comes in time order
        tree = cKDTree(x)
        d, _ = tree.query(x, k=2)
        nn = d[:, 1]
        self.nn_hist.append(nn)
        self.t.append(t)
        self.mean_nn.append(float(nn.mean()))
        self.min_pair = min(self.min_pair, float(nn.min()))
        pairs = {(int(a), int(b)) for a, b in tree.query_pairs(2.0 * self.collision_radius)}
        self.collisions += len(pairs - self._contacts)
        self._contacts = pairs
        if len(self.obstacles):
            surface = self.obstacles.clearance(x, t)
            self.obstacle_hist.append(surface.min(axis=1))
            clear = surface - self.collision_radius
            self.min_clear = min(self.min_clear, float(clear.min()))
            touching = {(int(a), int(k)) for a, k in zip(*np.nonzero(clear < 0.0))}
            self.obstacle_collisions += len(touching - self._obst_contacts)
            self._obst_contacts = touching
        if self.goal is not None and self.goal_time is None and np.linalg.norm(x.mean(axis=0) - self.goal) <= self.goal_radius_m:
            self.goal_time = t
        if self._last_x is not None and t > self._last_t:
            v = (x - self._last_x) / (t - self._last_t)
            speed = np.linalg.norm(v, axis=1)
            nb = np.array(sorted(tree.query_pairs(self.sensing_range)), int).reshape(-1, 2)
            if nb.size:
                ok = (speed[nb[:, 0]] > 0.05) & (speed[nb[:, 1]] > 0.05)
                nb = nb[ok]
                if nb.size:
                    u = v / np.maximum(speed, 1e-12)[:, None]
                    self._pol_sum += float(np.einsum("ij,ij->i", u[nb[:, 0]], u[nb[:, 1]]).mean())
                    self._pol_n += 1
        self._last_x, self._last_t, self._x_final = x, t, x
        pending, self._pending_status = self._pending_status, []
        for item in pending:
            self.add_status(*item)

    def add_status(self, agent: int, stamp_ns: int, rel_local: np.ndarray) -> None:
        """Agent ``agent``'s confirmed tracks (M, 3), relative positions in its local frame axes, at ``stamp_ns``."""
        x = self._truth.get(stamp_ns)
        if x is None and self._truth:
            # a stamp from an autopilot's clock (MAVLink mode: whole milliseconds) names the truth sample
            # within a millisecond of it
            near = self._truth_near(stamp_ns)
            x = None if near is None else self._truth[near]
        yaw = self.local_yaw.get(agent)
        if x is None or yaw is None:
            if len(self._pending_status) < 100000:
                self._pending_status.append((agent, stamp_ns, rel_local))
            return
        if rel_local.shape[0] == 0 or not 0 <= agent < x.shape[0]:
            return
        c, s = math.cos(yaw), math.sin(yaw)
        R_world_local = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        true_rel = np.delete(x - x[agent], agent, axis=0) @ R_world_local  # world -> local axes
        dist = np.linalg.norm(rel_local[:, None, :] - true_rel[None, :, :], axis=2)
        nearest = dist.argmin(axis=1)
        d = dist[np.arange(len(nearest)), nearest]
        self.loc_samples.append(np.column_stack([np.linalg.norm(true_rel[nearest], axis=1), d]))
        self._err2_sum += float((d**2).sum())
        self._err_n += d.size

    def _truth_near(self, stamp_ns: int, tol_ns: int = 1_000_000) -> int | None:
        import bisect

        stamps = self._truth_stamps
        k = bisect.bisect_left(stamps, stamp_ns)
        best = min((stamps[j] for j in (k - 1, k) if 0 <= j < len(stamps)), key=lambda s: abs(s - stamp_ns), default=None)
        return best if best is not None and abs(best - stamp_ns) <= tol_ns else None

    def truth_history(self) -> tuple[np.ndarray, np.ndarray]:
        """(T,) sim times [s] and (T, N, 3) positions of every truth sample, in the order they came."""
        if not self.t:
            return np.zeros(0), np.zeros((0, self.agents, 3))
        return np.asarray(self.t), np.stack(list(self._truth.values()))

    def add_attitudes(self, stamp_ns: int, q_xyzw: np.ndarray) -> None:
        """Image mode: truth attitudes (N, 4) at ``stamp_ns`` (to place every MAV's patterns)."""
        from scipy.spatial.transform import Rotation

        self._attitude[stamp_ns] = Rotation.from_quat(q_xyzw).as_matrix()

    def add_patterns(self, agent: int, stamp_ns: int, p_body: np.ndarray) -> None:
        """Image mode: the pattern centres (M, 3) agent ``agent``'s detector found, in its body frame, against
        the nearest true face centre of another MAV: (true range, measured range - true range)."""
        x, R = self._truth.get(stamp_ns), self._attitude.get(stamp_ns)
        if x is None or R is None or not 0 <= agent < x.shape[0] or p_body.shape[0] == 0:
            return
        half = 0.5 * self.body_side
        normals = np.concatenate([R, -R], axis=2)  # (N, 3, 6): columns are the faces' outward normals
        faces = (x[:, :, None] + half * normals).transpose(0, 2, 1)  # (N, 6, 3)
        faces = np.delete(faces, agent, axis=0).reshape(-1, 3)
        rel = (faces - x[agent]) @ R[agent]  # body frame of the observer
        d = np.linalg.norm(p_body[:, None, :] - rel[None, :, :], axis=2)
        true = rel[d.argmin(axis=1)]
        r_true = np.linalg.norm(true, axis=1)
        self.pattern_samples.append(np.column_stack([r_true, np.linalg.norm(p_body, axis=1) - r_true]))

    def detector_errors(self) -> np.ndarray:
        """(K, 2): for every pattern the agents' detectors reported, its true range and range error [m]."""
        return np.concatenate(self.pattern_samples) if self.pattern_samples else np.zeros((0, 2))

    def detector_result(self) -> dict:
        e = self.detector_errors()
        rel = np.abs(e[:, 1]) / np.maximum(e[:, 0], 1e-9)
        return {"detector_patterns": int(e.shape[0]),
                "detector_range_error_p50_pct": None if not e.size else round(100 * float(np.median(rel)), 3),
                "detector_range_error_p95_pct": None if not e.size else round(100 * float(np.percentile(rel, 95)), 3)}

    def _rmse_within(self, r: float) -> float | None:
        e = self.localization_errors()
        e = e[e[:, 0] <= r]
        return None if e.size == 0 else round(float(np.sqrt((e[:, 1] ** 2).mean())), 4)

    def localization_errors(self) -> np.ndarray:
        """(K, 2): for every confirmed track published, the true range to its neighbour and its error [m]."""
        return np.concatenate(self.loc_samples) if self.loc_samples else np.zeros((0, 2))

    def equilibrium(self) -> tuple[float | None, float | None]:
        """(equilibrium time [s], settled mean closest-neighbour distance [m])."""
        t = np.asarray(self.t)
        m = np.asarray(self.mean_nn)
        lo, hi = self.settled_window_s
        win = (t >= lo) & (t <= hi)
        if not win.any():
            return None, None
        settled = float(m[win].mean())
        ok = np.abs(m - settled) <= self.band * settled
        # first sample index k with ok over [t_k, t_k + hold]
        bad_after = np.full(len(t) + 1, np.inf)
        for k in range(len(t) - 1, -1, -1):
            bad_after[k] = bad_after[k + 1] if ok[k] else t[k]
        for k in range(len(t)):
            if ok[k] and bad_after[k] > t[k] + self.hold_s and t[-1] >= t[k] + self.hold_s - 1e-9:
                return float(t[k]), settled
        return None, settled

    def result(self, wall_s: float | None = None) -> dict:
        x = self._x_final
        comps = None
        if x is not None:
            pairs = np.array(sorted(cKDTree(x).query_pairs(self.sensing_range)), int).reshape(-1, 2)
            g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(x), len(x)))
            comps = int(connected_components(g, directed=False)[0])
        eq_t, settled = self.equilibrium()
        duration = self.t[-1] - self.t[0] if self.t else 0.0
        return {
            "agents": self.agents,
            "sim_duration_s": round(duration, 6),
            "wall_s": None if wall_s is None else round(wall_s, 3),
            "rtf": None if not wall_s else round(duration / wall_s, 3),
            "collisions": self.collisions,
            "obstacle_collisions": self.obstacle_collisions,
            "min_pair_distance_m": None if math.isinf(self.min_pair) else round(self.min_pair, 4),
            "min_obstacle_clearance_m": None if math.isinf(self.min_clear) else round(self.min_clear, 4),
            "equilibrium_time_s": None if eq_t is None else round(eq_t, 4),
            "equilibrium_settled_m": None if settled is None else round(settled, 4),
            "equilibrium_window_s": list(self.settled_window_s),
            "goal_reached_time_s": None if self.goal_time is None else round(self.goal_time, 4),
            "final_components": comps,
            "polarization": None if not self._pol_n else round(self._pol_sum / self._pol_n, 4),
            "localization_rmse_m": None if not self._err_n else round(math.sqrt(self._err2_sum / self._err_n), 4),
            "localization_rmse_2m_m": self._rmse_within(2.0),
            "localization_samples": self._err_n,
            "truth_samples": len(self.t),
        }
