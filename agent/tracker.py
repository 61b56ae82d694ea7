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

from mavswarm.agent import kernel
from mavswarm.params import TrackerParams

H = np.hstack([np.eye(3), np.zeros((3, 3))])  # measurement model: position
_NO_EXTRA = np.zeros(0)  # a tracker without a scalar attribute per detection
_NO_INT = np.zeros(0, np.int64)
_NO_TARGET = np.zeros(3)  # never written


@lru_cache(maxsize=64)
def _cv_model_cached(dt_key: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    F, Q = cv_model(max(dt_key, 1e-4), accel_sigma)
    F.setflags(write=False)
    Q.setflags(write=False)
    return F, Q


def cv_model_for(dt: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """``cv_model`` for a frame period, cached (frames mostly share one dt); the arrays are read-only."""
    return _cv_model_cached(round(dt, 9), accel_sigma)


@lru_cache(maxsize=64)
def _models_cached(dt_key: float, accel_sigmas: tuple[float, ...]) -> np.ndarray:
    out = np.array([cv_model_for(dt_key, s) for s in accel_sigmas])
    out.setflags(write=False)
    return out


def models_for(dt: float, accel_sigmas: tuple[float, ...]) -> np.ndarray:
    """``cv_model_for`` of each process noise, stacked: (len(accel_sigmas), 2, 6, 6), read-only (an agent's three
    trackers' models for the frame's dt, one argument of ``kernel.agent_frame``)."""
    return _models_cached(round(dt, 9), accel_sigmas)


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
        p = self.params
        self.record = np.zeros(1, kernel.TRACKER)  # the constants as the compiled frame reads them
        for name, value in (("range_coeff", self.range_coeff), ("sigma_bearing", self.sigma_bearing),
                            ("min_sigma", p.min_sigma), ("gate_chi2", p.gate_chi2), ("merge_d2", p.merge_distance**2),
                            ("init_speed_var", p.init_speed_sigma**2), ("confirm_hits", p.confirm_hits),
                            ("tentative_misses", p.tentative_misses), ("max_misses", p.max_misses)):
            self.record[name] = value

    def __len__(self) -> int:
        return self.ids.shape[0]

    def step(self, dt: float, own_p: np.ndarray, own_v: np.ndarray, rel: np.ndarray, extra: np.ndarray | None = None) -> None:
        """Predict all tracks by ``dt`` [s] and update them with detections ``rel`` (M, 3) relative to the
        MAV (local frame axes). ``own_p``/``own_v`` (3,) are the MAV's odometry position and velocity."""
        p = self.params
        rel = np.ascontiguousarray(rel, dtype=np.float64)
        has_extra = extra is not None
        extra_z = np.ascontiguousarray(extra, dtype=np.float64) if has_extra else _NO_EXTRA
        if isinstance(self.bank, BatchedBank):  # the frame in one compiled call
            self.set_state(kernel.track(self.bank.x, self.bank.P, *cv_model_for(dt, p.accel_sigma), rel, own_p, own_v,
                                        self.extra, extra_z, has_extra, self.ids, self.hits, self.misses, self.confirmed,
                                        self._next_id, self.record))
            return
        m = rel.shape[0]
        used = np.zeros(m, bool)
        if len(self):
            self.bank.predict(*cv_model_for(dt, p.accel_sigma))
            t_hit = np.zeros(len(self), bool)
            if m:
                # innovation covariance, with the noise of each track's predicted line of sight
                z = np.ascontiguousarray(rel + own_p[None, :])
                d2, R_t, _ = kernel.gate(self.bank.x, self.bank.P, z, own_p, self.range_coeff, self.sigma_bearing, p.min_sigma)
                rows, cols = self._assign(d2)
                if rows.size:
                    self.bank.update(rows, z[cols], R_t[rows])
                    t_hit[rows] = True
                    used[cols] = True
                    if has_extra:
                        self.extra[rows] += 0.2 * (extra_z[cols] - self.extra[rows])
            # hits, misses, confirmation; keep tracks within their miss limit and not duplicates
            self._keep(kernel.lifecycle(self.bank.x, self.ids, self.hits, self.misses, self.confirmed, t_hit,
                                        p.confirm_hits, p.tentative_misses, p.max_misses, p.merge_distance**2))
        if np.count_nonzero(used) < m:  # born as the compiled tracker bears them: its frame without tracks
            new = ~used
            x0, P0, ids, hits, misses, confirmed, extra0, self._next_id = kernel.track(
                np.zeros((0, 6)), np.zeros((0, 6, 6)), *cv_model_for(dt, p.accel_sigma), np.ascontiguousarray(rel[new]),
                own_p, own_v, np.zeros(0), np.ascontiguousarray(extra_z[new]) if has_extra else _NO_EXTRA, has_extra,
                _NO_INT, _NO_INT, _NO_INT, np.zeros(0, bool), self._next_id, self.record)
            self.bank.add(x0, P0)
            self.ids, self.hits = np.concatenate([self.ids, ids]), np.concatenate([self.hits, hits])
            self.misses, self.confirmed = np.concatenate([self.misses, misses]), np.concatenate([self.confirmed, confirmed])
            self.extra = np.concatenate([self.extra, extra0])

    def state(self) -> tuple:
        """What ``kernel.track`` takes of the tracks and gives back: (x, P, ids, hits, misses, confirmed, extra,
        the next track's id)."""
        return (self.bank.x, self.bank.P, self.ids, self.hits, self.misses, self.confirmed, self.extra, self._next_id)

    def set_state(self, state: tuple) -> None:
        self.bank.x, self.bank.P, self.ids, self.hits, self.misses, self.confirmed, self.extra, self._next_id = state

    def _assign(self, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tracks, detections) paired within the gate: ``kernel.unique_pairs`` where no track or detection
        gates two, else ``kernel.assignment`` (``linear_sum_assignment``) on the gated squared distances."""
        n = min(d2.shape)
        rows, cols = np.empty(n, np.int64), np.empty(n, np.int64)
        k = kernel.unique_pairs(d2, self.params.gate_chi2, rows, cols)
        return (rows[:k], cols[:k]) if k >= 0 else kernel.assignment(d2, self.params.gate_chi2)

    def _keep(self, mask: np.ndarray) -> None:
        if np.count_nonzero(mask) == mask.size:
            return
        self.bank.keep(mask)
        self.ids, self.hits, self.misses = self.ids[mask], self.hits[mask], self.misses[mask]
        self.confirmed, self.extra = self.confirmed[mask], self.extra[mask]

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
        self.R = self.sigma**2 * np.eye(3)  # (3, 3) the measurement's noise, the same every frame

    def step(self, dt: float, own_p: np.ndarray, own_v: np.ndarray, rel: np.ndarray | None) -> None:
        """Predict by ``dt`` and update with ``rel`` (3,), the goal relative to the MAV, or None."""
        has = rel is not None
        self.bank.x, self.bank.P, self.misses = kernel.target_step(
            self.bank.x, self.bank.P, *cv_model_for(dt, self.accel_sigma), has,
            np.ascontiguousarray(rel, dtype=np.float64) if has else _NO_TARGET, own_p, self.R, self.misses, self.max_misses)

    def relative(self, own_p: np.ndarray, own_v: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(L_ig, dL_ig/dt) relative to the MAV, or (None, None) without a target."""
        if self.bank.x.shape[0] == 0:
            return None, None
        x = self.bank.x[0]
        return x[:3] - own_p, x[3:] - own_v
