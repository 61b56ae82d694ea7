"""Multi-target tracking of anonymous point detections (neighbours, obstacles, the target).

One constant-velocity Kalman filter per target, state [p, v] (6,) in the agent's odometry frame (local
frame axes, origin wherever its integrated velocity puts it), so the MAV's own accelerations do not enter
the targets' motion model. Detections (relative positions, local frame axes) are shifted by the MAV's
odometry position, gated by Mahalanobis distance (chi-square, 3 dof) and assigned with
``scipy.optimize.linear_sum_assignment`` (where no track gates two detections and no detection two tracks the
pairs are plain, and taken as they are: the same answer without the solver). Tracks are born tentative,
confirmed after ``confirm_hits`` hits and deleted after ``max_misses`` (tentative: ``tentative_misses``)
consecutive misses.

The filters run in a bank. ``FilterpyBank`` keeps one filterpy ``KalmanFilter`` per track; ``BatchedBank``
runs the same equations (predict x = F x, P = F P F^T + Q; update with the Joseph form, as filterpy does)
for all tracks at once in compiled kernels (``agent.kernel``, as are the gating and the track lifecycle),
which is what lets 27+ agent processes fly at real time on two cores. Tests hold the two to the same
numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Protocol

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from mavswarm.agent import kernel
from mavswarm.params import TrackerParams

H = np.hstack([np.eye(3), np.zeros((3, 3))])  # measurement model: position
_BIG = 1e9
_NO_EXTRA = np.zeros(0)  # a tracker without a scalar attribute per detection


@lru_cache(maxsize=64)
def _cv_model_cached(dt_key: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    F, Q = cv_model(max(dt_key, 1e-4), accel_sigma)
    F.setflags(write=False)
    Q.setflags(write=False)
    return F, Q


def cv_model_for(dt: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """``cv_model`` for a frame period, cached (frames mostly share one dt); the arrays are read-only."""
    return _cv_model_cached(round(dt, 9), accel_sigma)


def cv_model(dt: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity transition F (6, 6) and discrete white-acceleration noise Q (6, 6), state [p, v]."""
    F = np.eye(6)
    F[:3, 3:] = dt * np.eye(3)
    Q = Q_discrete_white_noise(dim=2, dt=dt, var=accel_sigma**2, block_size=3, order_by_dim=False)
    return F, Q


class KalmanBank(Protocol):
    x: np.ndarray  # (T, 6)
    P: np.ndarray  # (T, 6, 6)

    def predict(self, F: np.ndarray, Q: np.ndarray) -> None: ...
    def update(self, rows: np.ndarray, z: np.ndarray, R: np.ndarray) -> None: ...
    def add(self, x0: np.ndarray, P0: np.ndarray) -> None: ...
    def keep(self, mask: np.ndarray) -> None: ...


class BatchedBank:
    """All tracks' filters as arrays: x (T, 6), P (T, 6, 6), run by the compiled kernels."""

    def __init__(self) -> None:
        self.x = np.zeros((0, 6))
        self.P = np.zeros((0, 6, 6))

    def predict(self, F: np.ndarray, Q: np.ndarray) -> None:
        kernel.predict(self.x, self.P, F, Q)  # x = F x;  P = F P F^T + Q

    def update(self, rows: np.ndarray, z: np.ndarray, R: np.ndarray) -> None:
        """Update tracks ``rows`` with measurements z (K, 3) of noise R (K, 3, 3)."""
        kernel.update(self.x, self.P, np.asarray(rows, np.int64), np.ascontiguousarray(z), np.ascontiguousarray(R))

    def add(self, x0: np.ndarray, P0: np.ndarray) -> None:
        """Append tracks: x0 (K, 6), P0 (K, 6, 6)."""
        self.x = np.concatenate([self.x, x0])
        self.P = np.concatenate([self.P, P0])

    def keep(self, mask: np.ndarray) -> None:
        self.x, self.P = self.x[mask], self.P[mask]


class FilterpyBank:
    """One filterpy ``KalmanFilter`` per track (the reference implementation)."""

    def __init__(self) -> None:
        self.filters: list[KalmanFilter] = []

    @property
    def x(self) -> np.ndarray:
        return np.array([kf.x[:, 0] for kf in self.filters]).reshape(-1, 6)

    @property
    def P(self) -> np.ndarray:
        return np.array([kf.P for kf in self.filters]).reshape(-1, 6, 6)

    def predict(self, F: np.ndarray, Q: np.ndarray) -> None:
        for kf in self.filters:
            kf.predict(F=F, Q=Q)

    def update(self, rows: np.ndarray, z: np.ndarray, R: np.ndarray) -> None:
        for r, zz, RR in zip(rows, z, R):
            self.filters[r].update(zz.reshape(3, 1), R=RR)

    def add(self, x0: np.ndarray, P0: np.ndarray) -> None:
        for x, P in zip(x0, P0):
            kf = KalmanFilter(dim_x=6, dim_z=3)
            kf.x = x.reshape(6, 1).copy()
            kf.P = P.copy()
            kf.H = H.copy()
            self.filters.append(kf)

    def keep(self, mask: np.ndarray) -> None:
        self.filters = [kf for kf, k in zip(self.filters, mask) if k]


@dataclass(frozen=True)
class TrackView:
    """Confirmed tracks relative to the MAV."""

    ids: np.ndarray  # (M,)
    rel: np.ndarray  # (M, 3) position relative to the MAV [m], local frame axes
    vrel: np.ndarray  # (M, 3) relative velocity [m/s]
    hits: np.ndarray  # (M,)
    extra: np.ndarray  # (M,) filtered scalar attribute (an obstacle's radius)


@dataclass
class Tracker:
    params: TrackerParams
    range_coeff: float  # [1/m] range noise sigma = range_coeff r^2 (0: none beyond min_sigma)
    sigma_bearing: float  # [rad]
    bank: KalmanBank = field(init=False)
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    hits: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    misses: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    confirmed: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    extra: np.ndarray = field(default_factory=lambda: np.zeros(0))
    _next_id: int = 1

    def __post_init__(self) -> None:
        if self.params.backend == "batched":
            self.bank = BatchedBank()
        elif self.params.backend == "filterpy":
            self.bank = FilterpyBank()
        else:
            raise ValueError(f"tracker backend {self.params.backend!r}: allowed 'batched', 'filterpy'")

    def __len__(self) -> int:
        return self.ids.shape[0]

    def step(self, dt: float, own_p: np.ndarray, own_v: np.ndarray, rel: np.ndarray, extra: np.ndarray | None = None) -> None:
        """Predict all tracks by ``dt`` [s] and update them with detections ``rel`` (M, 3) relative to the
        MAV (local frame axes). ``own_p``/``own_v`` (3,) are the MAV's odometry position and velocity."""
        p = self.params
        m = rel.shape[0]
        if len(self) == 0 and m == 0:
            return
        if len(self) and isinstance(self.bank, BatchedBank):  # the frame in one compiled call (two around the solver)
            bank = self.bank
            extra_z = _NO_EXTRA if extra is None else np.ascontiguousarray(extra, float)
            limits = (p.confirm_hits, p.tentative_misses, p.max_misses, p.merge_distance**2)  # the lifecycle's
            keep, used, z, d2, R_t, k = kernel.track_frame(
                bank.x, bank.P, *cv_model_for(dt, p.accel_sigma), np.ascontiguousarray(rel), own_p, self.range_coeff,
                self.sigma_bearing, p.min_sigma, p.gate_chi2, self.extra, extra_z, extra is not None, self.ids, self.hits,
                self.misses, self.confirmed, *limits)
            if k < 0:
                rows, cols = self._solve(d2)
                keep = kernel.correct(bank.x, bank.P, rows, cols, z, R_t, self.extra, extra_z, extra is not None,
                                      self.ids, self.hits, self.misses, self.confirmed, used, *limits)
            self._keep(keep)
        else:
            used = np.zeros(m, bool)
            z = np.ascontiguousarray(rel + own_p[None, :])
            if len(self):
                self.bank.predict(*cv_model_for(dt, p.accel_sigma))
                t_hit = np.zeros(len(self), bool)
                if m:
                    # innovation covariance, with the noise of each track's predicted line of sight
                    d2, R_t, _ = kernel.gate(self.bank.x, self.bank.P, z, own_p, self.range_coeff, self.sigma_bearing, p.min_sigma)
                    rows, cols = self._assign(d2)
                    if rows.size:
                        self.bank.update(rows, z[cols], R_t[rows])
                        t_hit[rows] = True
                        used[cols] = True
                        if extra is not None:
                            self.extra[rows] += 0.2 * (extra[cols] - self.extra[rows])
                # hits, misses, confirmation; keep tracks within their miss limit and not duplicates
                self._keep(kernel.lifecycle(self.bank.x, self.ids, self.hits, self.misses, self.confirmed, t_hit,
                                            p.confirm_hits, p.tentative_misses, p.max_misses, p.merge_distance**2))
        if np.count_nonzero(used) < m:
            new = ~used
            self._birth(z[new], own_v, rel[new], None if extra is None else extra[new])

    def _assign(self, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tracks, detections) paired within the gate: ``kernel.unique_pairs`` where no track or detection
        gates two, else ``linear_sum_assignment`` on the gated squared distances."""
        n = min(d2.shape)
        rows, cols = np.empty(n, np.int64), np.empty(n, np.int64)
        k = kernel.unique_pairs(d2, self.params.gate_chi2, rows, cols)
        return (rows[:k], cols[:k]) if k >= 0 else self._solve(d2)

    def _solve(self, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tracks, detections) paired within the gate by ``linear_sum_assignment`` on the gated squared distances
        (where some track or detection gates two)."""
        rows, cols = linear_sum_assignment(np.where(d2 <= self.params.gate_chi2, d2, _BIG))
        ok = d2[rows, cols] <= self.params.gate_chi2
        return rows[ok], cols[ok]

    def _keep(self, mask: np.ndarray) -> None:
        if np.count_nonzero(mask) == mask.size:  # (not mask.all(): a few microseconds on a handful of tracks)
            return
        self.bank.keep(mask)
        self.ids, self.hits, self.misses = self.ids[mask], self.hits[mask], self.misses[mask]
        self.confirmed, self.extra = self.confirmed[mask], self.extra[mask]

    def _birth(self, z: np.ndarray, own_v: np.ndarray, rel: np.ndarray, extra: np.ndarray | None) -> None:
        """New tentative tracks at measurements z (K, 3), moving with the MAV, position noise of the detection."""
        k = z.shape[0]
        P0 = np.zeros((k, 6, 6))
        P0[:, :3, :3] = kernel.los_covariances(np.ascontiguousarray(rel), self.range_coeff, self.sigma_bearing, self.params.min_sigma)
        P0[:, 3:, 3:] = self.params.init_speed_sigma**2 * np.eye(3)
        self.bank.add(np.hstack([z, np.tile(own_v, (k, 1))]), P0)
        self.ids = np.concatenate([self.ids, np.arange(self._next_id, self._next_id + k)])
        self.hits = np.concatenate([self.hits, np.ones(k, int)])
        self.misses = np.concatenate([self.misses, np.zeros(k, int)])
        self.confirmed = np.concatenate([self.confirmed, np.full(k, self.params.confirm_hits <= 1)])
        self.extra = np.concatenate([self.extra, np.zeros(k) if extra is None else np.asarray(extra, float)])
        self._next_id += k

    def view(self, own_p: np.ndarray, own_v: np.ndarray) -> TrackView:
        """Confirmed tracks relative to the MAV at odometry position ``own_p`` and velocity ``own_v``."""
        return TrackView(*kernel.view(self.bank.x, self.confirmed, self.ids, self.hits, self.extra, own_p, own_v))


@dataclass
class TargetFilter:
    """The target (goal) is unique and never anonymous: one constant-velocity Kalman filter, no association.
    It gives L_ig and dL_ig/dt of eq. (5); it coasts up to ``max_misses`` frames without a measurement."""

    sigma: float  # [m] isotropic measurement noise
    accel_sigma: float = 0.5  # [m/s^2]
    max_misses: int = 30
    bank: BatchedBank = field(default_factory=BatchedBank)
    misses: int = 0

    def __post_init__(self) -> None:
        self._R = self.sigma**2 * np.eye(3)  # (3, 3) the measurement's noise, the same every frame

    def step(self, dt: float, own_p: np.ndarray, own_v: np.ndarray, rel: np.ndarray | None) -> None:
        """Predict by ``dt`` and update with ``rel`` (3,), the goal relative to the MAV, or None."""
        has = self.bank.x.shape[0] == 1
        if rel is None:
            if has:
                self.bank.predict(*cv_model_for(dt, self.accel_sigma))
            self.misses += 1
            if has and self.misses > self.max_misses:
                self.bank.keep(np.zeros(1, bool))
            return
        if has:
            kernel.predict_update_one(self.bank.x, self.bank.P, *cv_model_for(dt, self.accel_sigma), rel, own_p, self._R)
        else:
            z = (rel + own_p)[None, :]
            P0 = np.zeros((1, 6, 6))
            P0[0, :3, :3] = self._R
            P0[0, 3:, 3:] = np.eye(3)
            self.bank.add(np.hstack([z, np.zeros((1, 3))]), P0)  # a goal is assumed still until seen moving
        self.misses = 0

    def relative(self, own_p: np.ndarray, own_v: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(L_ig, dL_ig/dt) relative to the MAV, or (None, None) without a target."""
        if self.bank.x.shape[0] == 0:
            return None, None
        x = self.bank.x[0]
        return x[:3] - own_p, x[3:] - own_v
