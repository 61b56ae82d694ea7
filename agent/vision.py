"""From the rig's camera images to neighbour positions: the pattern detector on each camera, then one
position per MAV.

Each MAV carries a pattern on every face of its cube (side ``body_side``), so an observer sees one to three
patterns of a neighbour. A pattern's centre lies half a side out from the MAV's centre along the face's
normal, which the circle-pose solution gives (the one of its two normals that fits the inner disc): the
MAV's centre is the pattern's centre minus ``body_side / 2`` times that normal. Patterns whose centres
agree within ``link_m`` are one MAV, placed at the mean of their centres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent.detector import Detection, DetectorParams, PatternDetector
from mavswarm.camera import CameraModel, rig_bases


@dataclass(frozen=True)
class PatternSeen:
    camera: int
    detection: Detection
    p_body: np.ndarray  # (3,) pattern centre, body frame [m]
    centre_body: np.ndarray  # (3,) the MAV's centre it implies, body frame [m]


@dataclass
class RigDetector:
    camera: CameraModel
    bases: np.ndarray  # (C, 3, 3) camera axes (rows) in the body frame
    params: DetectorParams
    body_side: float
    link_m: float = 0.15  # [m] patterns whose MAV centres are closer than this are one MAV
    detectors: list[PatternDetector] = field(init=False)

    def __post_init__(self) -> None:
        self.detectors = [PatternDetector(self.camera, self.params) for _ in range(self.bases.shape[0])]

    @classmethod
    def for_sensors(cls, s) -> RigDetector:
        """The rig of a scenario's ``[sensors]`` (world.sensors.SensorParams)."""
        min_px = max(8.0, 0.7 * s.min_pixels)
        return cls(s.camera_model(), rig_bases(s.camera_axes),
                   DetectorParams(diameter=s.pattern_diameter, inner_ratio=s.inner_ratio, blur_px=s.blur_px, min_px=min_px),
                   s.body_side)

    def reset(self) -> None:
        for d in self.detectors:
            d.reset()

    def patterns(self, images: dict[int, np.ndarray]) -> list[PatternSeen]:
        """Every pattern in the images of cameras ``images`` (index -> mono8 image)."""
        half = 0.5 * self.body_side
        out = []
        for c, img in images.items():
            B = self.bases[c]
            for d in self.detectors[c].detect(img):
                p = B.T @ d.p_cam
                n = B.T @ d.normals[0]
                out.append(PatternSeen(c, d, p, p - half * n))
        return out

    def neighbours(self, images: dict[int, np.ndarray]) -> tuple[np.ndarray, list[PatternSeen]]:
        """((M, 3) neighbour centres in the body frame, the patterns they come from)."""
        seen = self.patterns(images)
        if not seen:
            return np.zeros((0, 3)), seen
        C = np.array([s.centre_body for s in seen])
        label = list(range(len(seen)))

        def root(k: int) -> int:
            while label[k] != k:
                label[k] = label[label[k]]
                k = label[k]
            return k

        d = np.linalg.norm(C[:, None, :] - C[None, :, :], axis=2)
        for a, b in zip(*np.nonzero(np.triu(d < self.link_m, 1))):
            label[root(a)] = root(b)
        groups: dict[int, list[int]] = {}
        for k in range(len(seen)):
            groups.setdefault(root(k), []).append(k)
        return np.array([C[g].mean(axis=0) for g in groups.values()]), seen
