"""The tracker's parameters, apart from the tracker: a scenario (and every process that reads one, the
vehicle bridge too) needs them without importing filterpy, scipy.optimize and the compiled kernels."""

from __future__ import annotations

from dataclasses import dataclass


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
