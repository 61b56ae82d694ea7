"""From the rig's camera images to neighbour positions: the pattern detector on each camera, then one
position per MAV.

Each MAV carries a pattern on every face of its cube (side ``body_side``), so an observer sees one to three
patterns of a neighbour. A pattern's centre lies half a side out from the MAV's centre along the face's
normal: the MAV's centre is the pattern's centre minus ``body_side / 2`` times that normal. The circle-pose
solution gives two normals; the detector ranks them by how well each explains where the inner disc lies,
which is clear for near, tilted patterns and a coin toss for small ones. So:

- patterns whose candidate centres (one per normal) come within ``link_m`` of each other are one MAV;
- within a MAV, the choice of normal per pattern is the one that brings their centres closest together
  (faces of one cube agree only with their true normals);
- a MAV seen by one pattern whose ranking is not clear (``margin_px``) is placed between its two
  candidates: the error is then at most half a side times sin(tilt) instead of up to a whole side.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from mavswarm.camera import CameraModel, rig_bases
from mavswarm.perception.detector import Detection, DetectorParams, PatternDetector

PREFERENCE_M2 = 4e-4  # [m^2] the cost of overruling the detector's choice of normal for one face (2 cm squared)


@dataclass(frozen=True)
class PatternSeen:
    camera: int
    detection: Detection
    p_body: np.ndarray  # (3,) pattern centre, body frame [m]
    candidates: np.ndarray  # (2, 3) the MAV's centre for each of the two normals, preferred first [m]


@dataclass
class RigDetector:
    camera: CameraModel
    bases: np.ndarray  # (C, 3, 3) camera axes (rows) in the body frame
    params: DetectorParams
    body_side: float
    link_m: float = 0.15  # [m] patterns whose MAV centres are closer than this are one MAV
    clear_margin_px: float = 0.3  # [px] a single pattern's normal is trusted when it wins by this much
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
                cand = np.array([p - half * (B.T @ n) for n in d.normals])  # (2, 3) the MAV's centre per normal
                out.append(PatternSeen(c, d, p, cand))
        return out

    def neighbours(self, images: dict[int, np.ndarray]) -> tuple[np.ndarray, list[PatternSeen]]:
        """((M, 3) neighbour centres in the body frame, the patterns they come from)."""
        seen = self.patterns(images)
        if not seen:
            return np.zeros((0, 3)), seen
        cand = np.stack([s.candidates for s in seen])  # (K, 2, 3)
        k = len(seen)
        label = list(range(k))

        def root(a: int) -> int:
            while label[a] != a:
                label[a] = label[label[a]]
                a = label[a]
            return a

        # two patterns are faces of one MAV when their centres are no farther apart than adjacent faces of a
        # cube (side / sqrt(2), plus noise) and some choice of their normals puts the MAV's centre in one place
        P = np.stack([s.p_body for s in seen])
        near = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=2) < self.body_side * 0.71 + self.link_m / 2
        d = np.linalg.norm(cand[:, None, :, None, :] - cand[None, :, None, :, :], axis=4).min(axis=(2, 3))
        for a, b in zip(*np.nonzero(np.triu((d < self.link_m) & near, 1))):
            label[root(a)] = root(b)
        groups: dict[int, list[int]] = {}
        for a in range(k):
            groups.setdefault(root(a), []).append(a)
        centres = []
        for g in groups.values():
            faces = self._faces(g, seen, P)
            if len(faces) == 1:
                rep = faces[0][0]
                clear = max(seen[a].detection.margin_px for a in faces[0]) >= self.clear_margin_px
                centres.append(cand[rep, 0] if clear else cand[rep].mean(axis=0))
                continue
            # one normal per face: the choice that puts the faces' MAV centres together, each departure from
            # the detector's preference costing a little (so that a tie never goes to the unlikely side)
            reps = [f[0] for f in faces][:6]
            margin = np.array([max(seen[a].detection.margin_px for a in f) for f in faces][:6])
            best, best_cost = None, np.inf
            for choice in itertools.product((0, 1), repeat=len(reps)):
                pts = cand[reps, list(choice)]
                cost = float(((pts - pts.mean(axis=0)) ** 2).sum()) + PREFERENCE_M2 * float(np.tanh(margin[np.array(choice) == 1]).sum())
                if cost < best_cost:
                    best, best_cost = pts, cost
            centres.append(best.mean(axis=0))
        return np.array(centres), seen

    @staticmethod
    def _faces(group: list[int], seen: list[PatternSeen], P: np.ndarray) -> list[list[int]]:
        """The patterns of one MAV grouped by face: where cameras overlap one face is seen twice (centres a
        couple of centimetres apart); such detections count as one face, the first standing for it."""
        faces: list[list[int]] = []
        for a in group:
            tol = max(0.03, 0.02 * float(np.linalg.norm(P[a])))
            for f in faces:
                if np.linalg.norm(P[a] - P[f[0]]) < tol:
                    f.append(a)
                    break
            else:
                faces.append([a])
        return faces
