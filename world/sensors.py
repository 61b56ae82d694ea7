"""Per-agent sensor model, "detections" mode (DESIGN.md section 5).

An omnidirectional rig of pinhole cameras (default: six 90 x 90 deg cameras on the faces of a cube) sees a
neighbour when its pattern (outer diameter D) lies in some camera's field of view, spans at least
``min_pixels`` in the image (apparent diameter f D / range) and the line of sight is not blocked by another
MAV or an obstacle. Measurements follow the WhyCon geometry: range noise sigma_z = 2 z^2 sigma_a / (f D),
bearing noise sigma_theta = sigma_b / f; a fraction of detections drops out at random. Detections are
anonymous, shuffled and in the observer's body frame (FLU). Neighbour candidates come from a KD-tree.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mavswarm.camera import rig_bases
from mavswarm.env import Obstacles
from mavswarm.params import SensorParams
from mavswarm.perception import noise


@dataclass
class SensorModel:
    params: SensorParams
    bases: np.ndarray = field(init=False)
    tan_half: float = field(init=False)

    def __post_init__(self) -> None:
        self.bases = rig_bases(self.params.camera_axes)
        self.tan_half = float(np.tan(np.radians(self.params.fov_deg) / 2.0))

    def in_view(self, b_body: np.ndarray) -> np.ndarray:
        """(M,) bool: which body-frame bearings (M, 3) fall inside at least one camera's field of view."""
        from mavswarm.world import kernel

        return kernel.in_view(np.ascontiguousarray(b_body, dtype=float).reshape(-1, 3), self.bases, self.tan_half)

    def detect(
        self, x: np.ndarray, R: np.ndarray, obstacles: Obstacles, t: float, rng: np.random.Generator,
        active: np.ndarray | None = None,
    ) -> list[np.ndarray]:
        """Noisy, shuffled neighbour detections for every vehicle: a list of (M_i, 3) arrays in body frames.

        ``x`` (N, 3) positions, ``R`` (N, 3, 3) attitudes (body -> world). ``active`` marks the observers
        to compute (others get an empty array); all vehicles can be seen. Vectorised over observers: the
        candidates of each (from a KD-tree) are padded to (N, M) and every test runs on the whole batch.
        """
        from scipy.spatial import cKDTree  # here: whoever reads a scenario (a vehicle bridge) needs no scipy

        from mavswarm.world import kernel

        p = self.params
        n = x.shape[0]
        empty = [np.zeros((0, 3)) for _ in range(n)]
        pairs = cKDTree(x).query_pairs(r=p.max_range, output_type="ndarray")
        if pairs.size == 0:
            return empty
        I = np.concatenate([pairs[:, 0], pairs[:, 1]])  # observer
        J = np.concatenate([pairs[:, 1], pairs[:, 0]])  # candidate
        if active is not None:
            keep = active[I]
            I, J = I[keep], J[keep]
            if I.size == 0:
                return empty
        order = np.lexsort((J, I))
        I, J = I[order], J[order]
        counts = np.bincount(I, minlength=n)
        m = int(counts.max())
        slot = np.arange(I.size) - (np.cumsum(counts) - counts)[I]
        L = np.zeros((n, m, 3))  # world-frame relative positions, padded
        mask = np.zeros((n, m), bool)
        L[I, slot] = x[J] - x[I]
        mask[I, slot] = True
        r = np.linalg.norm(L, axis=2)
        r_safe = np.where(mask & (r > 1e-9), r, 1.0)
        ok = mask & (r > 1e-6) & (p.focal_px * p.pattern_diameter / r_safe >= p.min_pixels)
        u = L / r_safe[:, :, None]
        L_body = L @ R  # R^T L per observer (row vectors)
        ok[ok] = self.in_view(L_body[ok] / r_safe[ok][:, None])  # only the candidates still in question
        # occlusion by other MAVs: k blocks j when it lies between i and j within occluder_radius of the ray
        # (compiled, nearest first with early exits: the padded (N, M, M) test grew as N^3 in a crowd)
        ok &= ~kernel.occluded(L, r, mask, p.occluder_radius, ok)
        if len(obstacles):
            # occlusion by obstacles: the segment i -> j meets a sphere before j
            oc = obstacles.centres(t)[None, :, :] - x[:, None, :]  # (N, K, 3)
            rad2 = obstacles.radius[None, None, :] ** 2
            to = u @ np.swapaxes(oc, 1, 2)  # (N, M, K)
            perp2o = (oc**2).sum(axis=2)[:, None, :] - to**2
            entry = to - np.sqrt(np.maximum(rad2 - perp2o, 0.0))
            hit = (perp2o < rad2) & (to > 0) & (entry < r[:, :, None])
            ok &= ~hit.any(axis=2)
        ok &= rng.random((n, m)) >= p.dropout
        noisy = self.add_noise(L_body[ok], rng)  # every observer's detections, observer by observer
        shuffle = rng.random((n, m))
        # each observer's in a random order: one sort for all, by observer and then by its shuffle key (the
        # keys are distinct doubles, so the order within each is argsort's of that observer's keys alone)
        rows = np.nonzero(ok)[0]
        return _per_observer(rows, n, noisy[np.lexsort((shuffle[ok], rows))])[0]

    def add_noise(self, L_body: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """WhyCon-style range and bearing noise on (M, 3) relative positions."""
        p = self.params
        if L_body.size == 0:
            return L_body.reshape(0, 3)
        r = np.linalg.norm(L_body, axis=1)
        u = L_body / r[:, None]
        n = rng.standard_normal((L_body.shape[0], 3))
        n -= np.einsum("ij,ij->i", n, u)[:, None] * u  # perpendicular to the line of sight
        u_noisy = u + p.sigma_bearing * n
        u_noisy /= np.linalg.norm(u_noisy, axis=1, keepdims=True)
        r_noisy = r + noise.range_sigma(r, p.range_coeff) * rng.standard_normal(r.shape[0])
        return u_noisy * r_noisy[:, None]

    def sense_obstacles(
        self, x: np.ndarray, R: np.ndarray, obstacles: Obstacles, t: float, rng: np.random.Generator
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per vehicle, the obstacles within ``obstacle_range`` of its surface: centres in its body frame
        (K_i, 3) and radii (K_i,). ``x`` (N, 3), ``R`` (N, 3, 3)."""
        n = x.shape[0]
        if len(obstacles) == 0:
            return [(np.zeros((0, 3)), np.zeros(0))] * n
        rel = obstacles.centres(t)[None, :, :] - x[:, None, :]  # (N, K, 3) world
        near = np.linalg.norm(rel, axis=2) - obstacles.radius[None, :] <= self.params.obstacle_range
        rel_body = rel @ R + self.params.obstacle_sigma * rng.standard_normal(rel.shape)
        rows, cols = np.nonzero(near)
        return list(zip(*_per_observer(rows, n, rel_body[near], obstacles.radius[cols])))


def _per_observer(rows: np.ndarray, n: int, *flat: np.ndarray) -> list[list[np.ndarray]]:
    """Each of ``flat`` (items grouped by their observer, ``rows`` ascending) cut into one piece per observer 0..n-1
    (views, as ``np.split``'s, by slicing: np.split took 5 us a piece, 1.5 ms a tick at 100 MAVs)."""
    ends = np.cumsum(np.bincount(rows, minlength=n)).tolist()
    starts = [0, *ends[:-1]]
    return [[a[s:e] for s, e in zip(starts, ends)] for a in flat]
