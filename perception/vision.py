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

import math
from dataclasses import dataclass, field

import numpy as np

from mavswarm.camera import CameraModel, rig_bases
from mavswarm.jit import njit
from mavswarm.perception.detector import Detection, DetectorParams, PatternDetector

PREFERENCE_M2 = 4e-4  # [m^2] the cost of overruling the detector's choice of normal for one face (2 cm squared)


@dataclass(slots=True)  # not frozen: cheaper to make (0.7 against 4 us), as ``Detection``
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
        """Every pattern in the images of cameras ``images`` (index -> mono8 image), with its ``Detection``."""
        dets: list[Detection] = []
        cams: list[int] = []
        for c, img in images.items():
            found = self.detectors[c].detect(img)
            dets += found
            cams += [c] * len(found)
        if not dets:
            return []
        P, cand = self._body(np.array([(d.p_cam, *d.normals) for d in dets]), cams)
        return [PatternSeen(c, d, P[k], cand[k]) for k, (c, d) in enumerate(zip(cams, dets))]

    def neighbours(self, images: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """((M, 3) neighbour centres, (K, 3) the centres of the patterns they come from), body frame. Each camera's
        patterns come as arrays (``PatternDetector.poses``): no ``Detection`` is made through a pinhole camera."""
        poses, margins, cams = [], [], []
        for c, img in images.items():
            X, margin = self.detectors[c].poses(img)
            if len(margin):
                poses.append(X)
                margins.append(margin)
                cams += [c] * len(margin)
        if not cams:
            return np.zeros((0, 3)), np.zeros((0, 3))
        P, cand = self._body(np.concatenate(poses), cams)
        return mav_centres(cand, P, np.concatenate(margins), self.body_side, self.link_m, self.clear_margin_px), P

    def _body(self, X: np.ndarray, cams: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Patterns' (K, 3, 3) centres and two normals, each in its camera's frame (``cams``), into the body frame
        at once (the rows of V @ B are B.T @ v, each pattern's by its camera's B): their centres (K, 3) and their
        MAV's centre for each normal (K, 2, 3)."""
        X = X @ self.bases[cams]
        cand = X[:, :1] - (0.5 * self.body_side) * X[:, 1:]  # (K, 2, 3) the MAV's centre per normal
        return np.ascontiguousarray(X[:, 0]), cand  # (the layout the compiled mav_centres was made for)


@njit(cache=True)
def _root(label, a):
    while label[a] != a:
        label[a] = label[label[a]]
        a = label[a]
    return a


@njit(cache=True)
def mav_centres(cand, P, margin, side, link_m, clear_margin):  # noqa: C901 - the module's rules in one pass
    """The MAVs' centres (M, 3) from K patterns' candidate centres ``cand`` (K, 2, 3: one per normal, preferred
    first), their own centres ``P`` (K, 3) and the detector's margins [px] (the module's text: which patterns are
    one MAV, which face each is, which normal each face takes)."""
    k = cand.shape[0]
    label = np.arange(k)
    # two patterns are faces of one MAV when their centres are no farther apart than adjacent faces of a cube
    # (side / sqrt(2), plus noise) and some choice of their normals puts the MAV's centre in one place
    near = side * 0.71 + link_m / 2
    for a in range(k):
        for b in range(a + 1, k):
            if math.sqrt(((P[a] - P[b]) ** 2).sum()) >= near:
                continue
            d = math.inf
            for i in range(2):
                for j in range(2):
                    d = min(d, math.sqrt(((cand[a, i] - cand[b, j]) ** 2).sum()))
            if d < link_m:
                label[_root(label, a)] = _root(label, b)
    roots = np.array([_root(label, a) for a in range(k)])
    out = np.empty((k, 3))
    m = 0
    for a in range(k):
        if (roots[:a] == roots[a]).any():
            continue  # its MAV was placed with the group's first pattern
        group = np.flatnonzero(roots == roots[a])
        # the patterns grouped by face: where cameras overlap, one face is seen twice (centres a couple of
        # centimetres apart): such detections count as one face, the first standing for it, its margin the best
        reps = np.empty(group.size, np.int64)
        best_margin = np.empty(group.size)
        n = 0
        for g in group:
            tol = max(0.03, 0.02 * math.sqrt((P[g] ** 2).sum()))
            for f in range(n):
                if math.sqrt(((P[g] - P[reps[f]]) ** 2).sum()) < tol:
                    best_margin[f] = max(best_margin[f], margin[g])
                    break
            else:
                reps[n], best_margin[n] = g, margin[g]
                n += 1
        if n == 1:
            r = reps[0]
            out[m] = cand[r, 0] if best_margin[0] >= clear_margin else 0.5 * (cand[r, 0] + cand[r, 1])
            m += 1
            continue
        # one normal per face: the choice that puts the faces' MAV centres together, each departure from the
        # detector's preference costing a little (so that a tie never goes to the unlikely side); choices in
        # order, the first face's the most significant bit, the first of equal costs kept
        n = min(n, 6)
        best_cost = math.inf
        best = np.zeros(3)
        pts = np.empty((n, 3))
        for choice in range(1 << n):
            penalty = 0.0
            for f in range(n):
                bit = (choice >> (n - 1 - f)) & 1
                pts[f] = cand[reps[f], bit]
                if bit:
                    penalty += math.tanh(best_margin[f])
            mean = pts.sum(axis=0) / n
            cost = ((pts - mean) ** 2).sum() + PREFERENCE_M2 * penalty
            if cost < best_cost:
                best_cost, best = cost, mean
        out[m] = best
        m += 1
    return out[:m]
