"""The environment: spherical obstacles (static or moving at constant velocity) and the target."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Obstacles:
    """Spheres with centre c(t) = c0 + v t."""

    c0: np.ndarray  # (K, 3) [m] centres at t = 0
    vel: np.ndarray  # (K, 3) [m/s]
    radius: np.ndarray  # (K,) [m]

    @staticmethod
    def none() -> Obstacles:
        return Obstacles(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))

    def __len__(self) -> int:
        return self.radius.shape[0]

    def centres(self, t: float) -> np.ndarray:
        """(K, 3) centres at sim time ``t`` [s]."""
        return self.c0 + self.vel * t

    def clearance(self, x: np.ndarray, t: float) -> np.ndarray:
        """(N, K) surface clearance of points ``x`` (N, 3) to each sphere [m] (negative inside)."""
        if len(self) == 0:
            return np.zeros((x.shape[0], 0))
        d = np.linalg.norm(x[:, None, :] - self.centres(t)[None, :, :], axis=2)
        return d - self.radius[None, :]
