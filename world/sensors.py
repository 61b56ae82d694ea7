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
from scipy.spatial import cKDTree

from world.env import Obstacles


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

    @property
    def focal_px(self) -> float:
        """[px] focal length of a camera of ``image_px`` width and ``fov_deg`` field of view."""
        return 0.5 * self.image_px / np.tan(np.radians(self.fov_deg) / 2.0)

    @property
    def max_range(self) -> float:
        """[m] the range at which a pattern spans exactly ``min_pixels``."""
        return self.focal_px * self.pattern_diameter / self.min_pixels

    def sigma_range(self, z: np.ndarray) -> np.ndarray:
        """[m] WhyCon range noise at range ``z`` [m]: 2 z^2 sigma_a / (f D)."""
        return 2.0 * z**2 * self.sigma_a_px / (self.focal_px * self.pattern_diameter)

    @property
    def sigma_bearing(self) -> float:
        """[rad] bearing noise."""
        return self.sigma_bearing_px / self.focal_px


def _camera_bases(axes: tuple[tuple[float, float, float], ...]) -> np.ndarray:
    """(C, 3, 3): rows = camera x, y, z (optical axis) in body frame."""
    out = []
    for a in axes:
        z = np.asarray(a, float)
        z = z / np.linalg.norm(z)
        helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        out.append(np.stack([x, y, z]))
    return np.asarray(out)


@dataclass
class SensorModel:
    params: SensorParams
    bases: np.ndarray = field(init=False)
    tan_half: float = field(init=False)

    def __post_init__(self) -> None:
        self.bases = _camera_bases(self.params.camera_axes)
        self.tan_half = float(np.tan(np.radians(self.params.fov_deg) / 2.0))

    def in_view(self, b_body: np.ndarray) -> np.ndarray:
        """(M,) bool: which body-frame bearings (M, 3) fall inside at least one camera's field of view."""
        c = np.einsum("cij,mj->cmi", self.bases, b_body)  # (C, M, 3) in camera frames
        z = c[:, :, 2]
        ok = (z > 1e-9) & (np.abs(c[:, :, 0]) <= self.tan_half * z) & (np.abs(c[:, :, 1]) <= self.tan_half * z)
        return ok.any(axis=0)

    def visible(
        self, i: int, x: np.ndarray, R_i: np.ndarray, cand: np.ndarray, obst_c: np.ndarray, obst_r: np.ndarray
    ) -> np.ndarray:
        """Indices of the candidates ``cand`` that observer ``i`` sees (noise-free geometry)."""
        p = self.params
        L = x[cand] - x[i]  # (M, 3) world
        rng_ = np.linalg.norm(L, axis=1)
        ok = (rng_ > 1e-6) & (p.focal_px * p.pattern_diameter / np.maximum(rng_, 1e-9) >= p.min_pixels)
        u = L / np.maximum(rng_, 1e-9)[:, None]
        ok &= self.in_view(u @ R_i)  # world -> body: R^T u, row-wise u @ R
        if len(cand) > 1:
            # occlusion by other MAVs: k blocks j when it lies between i and j within occluder_radius of the ray
            t = u @ L.T  # t[j, k] = projection of L_k on the ray to j
            perp2 = (rng_ ** 2)[None, :] - t ** 2
            blocks = (t > 0) & (t < rng_[:, None] - 1e-6) & (perp2 < p.occluder_radius ** 2)
            np.fill_diagonal(blocks, False)
            ok &= ~blocks.any(axis=1)
        if obst_r.size:
            # occlusion by obstacles: the segment i -> j meets the sphere before j
            oc = obst_c - x[i]  # (K, 3)
            t = u @ oc.T  # (M, K)
            perp2 = (oc ** 2).sum(axis=1)[None, :] - t ** 2
            hit = (perp2 < obst_r[None, :] ** 2) & (t > 0) & (t - np.sqrt(np.maximum(obst_r[None, :] ** 2 - perp2, 0)) < rng_[:, None])
            ok &= ~hit.any(axis=1)
        return cand[ok]

    def detect(
        self, x: np.ndarray, R: np.ndarray, obstacles: Obstacles, t: float, rng: np.random.Generator,
        active: np.ndarray | None = None,
    ) -> list[np.ndarray]:
        """Noisy, shuffled neighbour detections for every vehicle: a list of (M_i, 3) arrays in body frames.

        ``x`` (N, 3) positions, ``R`` (N, 3, 3) attitudes (body -> world). ``active`` marks the observers
        to compute (others get an empty array); all vehicles can be seen.
        """
        p = self.params
        n = x.shape[0]
        tree = cKDTree(x)
        cand_lists = tree.query_ball_point(x, r=p.max_range)
        oc, orad = obstacles.centres(t), obstacles.radius
        out: list[np.ndarray] = []
        for i in range(n):
            if active is not None and not active[i]:
                out.append(np.zeros((0, 3)))
                continue
            cand = np.asarray([j for j in cand_lists[i] if j != i], dtype=int)
            if cand.size == 0:
                out.append(np.zeros((0, 3)))
                continue
            seen = self.visible(i, x, R[i], cand, oc, orad)
            keep = rng.random(seen.size) >= p.dropout
            seen = seen[keep]
            rng.shuffle(seen)
            L_body = (x[seen] - x[i]) @ R[i]
            out.append(self.add_noise(L_body, rng))
        return out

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
        r_noisy = r + self.params.sigma_range(r) * rng.standard_normal(r.shape[0])
        return u_noisy * r_noisy[:, None]

    def sense_obstacles(
        self, x_i: np.ndarray, R_i: np.ndarray, obstacles: Obstacles, t: float, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Obstacles within ``obstacle_range`` of one MAV: centres in body frame (K', 3) and radii (K',)."""
        if len(obstacles) == 0:
            return np.zeros((0, 3)), np.zeros(0)
        c = obstacles.centres(t)
        rel = c - x_i
        near = np.linalg.norm(rel, axis=1) - obstacles.radius <= self.params.obstacle_range
        rel_body = rel[near] @ R_i
        rel_body = rel_body + self.params.obstacle_sigma * rng.standard_normal(rel_body.shape)
        return rel_body, obstacles.radius[near]
