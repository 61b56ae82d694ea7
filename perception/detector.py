"""WhyCon-style detector of circular patterns (Krajnik et al., "A practical multirobot localization system",
J. Intell. Robot. Syst. 2014): a black ring with a concentric white disc, on white.

For one mono8 image it returns each pattern's 3D position in the camera frame:

1. Segment: the image thresholded (dark = at or below ``threshold``) and the boundaries of the dark regions and
   of their holes traced (``perception.contours``: what ``cv2.findContours`` gives, two-level hierarchy, compiled:
   every window of a frame in one call). A photograph with nothing known of it
   (``detect_still``) is segmented at a ladder of thresholds, each pattern measured from the segmentation
   nearest its own black and white.
2. Accept a dark region only with one concentric hole (the white disc; other holes small), round (area
   against its moment ellipse), not cut by the image border, and with a disc / ring diameter within
   ``ratio_tolerance`` of ``inner_ratio`` (prints differ: WhyCon 50/122, CosPhi 5/14, whycon-ros 33/70).
3. Ellipse: from the second moments of the pattern's outer disc measured on the grey levels (edge pixels
   count by their darkness, so the fit is sub-pixel), with the ring's own black and white levels (one compiled
   pass over the region's window, ``perception.measure``). Then the
   tests that real prints, lenses and light pass and clutter does not: the outline is one ellipse all round
   (its shape, not its size, which follows the threshold on a blurred edge); the disc is the ring's outline
   scaled down (never longer than it along its axis: blur only makes the disc rounder; a letter "o" is
   longer); the paper around the ring is as white as the disc.
4. Position: the ellipse's conic, in normalized coordinates with the lens distortion removed, defines the
   cone through the pattern's rim; its circular sections of diameter D give the centre and the normal of
   the pattern (the circle-pose solution, two-fold: both normals are returned).

Steps 1 to 4 are compiled (``perception.checks``: one call a window for the region tests, one a candidate for
the measurement, its tests and the pose; through a pinhole camera a whole frame in one call, ``camera_frame``: the
tracked patterns' windows made, segmented, tested and measured, the whole-image scan when it is due, the tracking
state); each failed test returns a code, said in words by ``--explain``.

The tolerances were set on real photographs (``tests/test_real_images.py``: printed patterns photographed
by others, under their light and through their lenses, and those photographs scaled, tilted and blurred)
and on rendered clutter, not on our renderer alone.

Like WhyCon the detector keeps the previous frame's patterns: it looks for each in a window around where it
was (with the threshold that segmented it) and scans the whole image only every ``full_every`` frames,
when a tracked pattern is lost, or when there is none. With none, each frame tries the next threshold of a
ladder that cuts the image's grey levels; an image whose levels span less than ``min_contrast`` (sky, a wall,
a camera that sees nothing but background) is not segmented at all.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import cv2
import numpy as np

from mavswarm.camera import CameraModel
from mavswarm.perception import checks as C
from mavswarm.perception import contours as CT
from mavswarm.perception import measure as M
from mavswarm.perception.circle import circle_image_centre, circle_pose, ellipse_conic

WHYCON_INNER_RATIO = 50.0 / 122.0  # inner (white) / outer (black) diameter of WhyCon's printed pattern
STILL_THRESHOLDS = tuple(range(24, 240, 16))  # a photograph is segmented at each of these grey levels


@dataclass(frozen=True)
class DetectorParams:
    diameter: float = 0.2  # [m] outer diameter D of the black ring
    inner_ratio: float = WHYCON_INNER_RATIO  # inner white disc diameter / D
    min_px: float = 10.0  # [px] smallest outer diameter looked for
    ratio_tolerance: float = 0.12  # the measured inner / outer diameter may differ from inner_ratio by this
    roundness_tolerance: float = 0.2  # relative tolerance on area against the moment ellipse's
    disc_roundness_tolerance: float = 0.4  # the same for the white disc (a WhyCode disc is notched)
    disc_shape_tolerance: float = 0.035  # how much longer than the ring's outline the disc may look (+ 0.3 px / b)
    disc_turn_tolerance: float = 0.12  # how much of the disc's elongation may lie off the ring's (a blurred WhyCode)
    margin_dark_fraction: float = 0.1  # the part of the white margin around the ring that may be dark
    margin_tolerance: float = 0.35  # the margin's median may be this part of the contrast below the disc's white
    min_contrast: float = 30.0  # [grey levels] the disc's white above the ring's black
    centre_tolerance: float = 0.15  # concentricity, as a fraction of the outer diameter (+ 1 px)
    min_axis_ratio: float = 0.4  # minor / major axis: patterns tilted beyond ~66 deg are not measured
    outline_tolerance: float = 0.08  # the outline's largest relative departure from the fitted ellipse
    axis_tolerance: float = 0.12  # relative tolerance on each inner / outer axis ratio (+ 2 px / axis for the minor)
    full_every: int = 3  # frames between whole-image scans while every pattern is tracked
    max_patterns: int = 64
    blur_px: float = 0.0  # [px] sigma of the camera's blur: it adds sigma^2 to the moments, taken off again


@dataclass(slots=True)  # not frozen: a frozen one costs 4 us to make against 0.7, and an agent makes ~19 a frame
class Detection:
    """One pattern. Pixel quantities in the (distorted) image, 3D ones in the camera frame."""

    u: float  # [px] ellipse centre
    v: float
    a: float  # [px] semi-major axis
    b: float  # [px] semi-minor axis
    angle_deg: float  # major axis direction from the image x axis
    p_cam: np.ndarray  # (3,) [m] pattern centre
    normals: tuple[np.ndarray, np.ndarray]  # the two circle-pose normals (unit, towards the camera side)
    centres: tuple[np.ndarray, np.ndarray]  # the centre belonging to each normal
    quality: float  # [0, 1]: 1 = the ellipse and the area ratio exactly as a pattern's
    threshold: float  # grey level that separates this pattern's black from its white
    box: tuple[int, int, int, int]  # x, y, w, h of the outer region [px]
    margin_px: float = 0.0  # how much better the first normal explains the disc's offset than the second [px]
    inner_ratio: float = WHYCON_INNER_RATIO  # the disc's diameter over the ring's, as measured

    @property
    def range(self) -> float:
        return float(np.linalg.norm(self.p_cam))


conic_from_ellipse = ellipse_conic  # (3, 3) conic of an ellipse in pixels: compiled in perception.circle


def fit_conic(xy: np.ndarray) -> np.ndarray:
    """(3, 3) conic through points (M, 2), M >= 5, by least squares (smallest singular vector)."""
    x, y = xy[:, 0], xy[:, 1]
    s = max(np.abs(xy).max(), 1e-12)  # scale for conditioning
    xs, ys = x / s, y / s
    D = np.column_stack([xs * xs, xs * ys, ys * ys, xs, ys, np.ones_like(xs)])
    A, B, C, Dd, E, F = np.linalg.svd(D)[2][-1]
    Q = np.array([[A, B / 2, Dd / 2], [B / 2, C, E / 2], [Dd / 2, E / 2, F]])
    S = np.diag([1.0 / s, 1.0 / s, 1.0])
    return S @ Q @ S


@dataclass
class _Track:
    box: tuple[int, int, int, int]
    threshold: float


@dataclass
class PatternDetector:
    """The detector of one camera (it keeps that camera's previous patterns)."""

    camera: CameraModel
    params: DetectorParams = field(default_factory=DetectorParams)
    frames: int = 0
    _thr_index: int = 0
    threshold: float = 128.0
    full_scans: int = 0
    scan_threshold: float | None = None  # the threshold of the last frame's whole-image scan (None: no scan)
    # the tracked patterns: their last boxes (n, 4) and thresholds (n,), as the compiled frame takes them
    _boxes: np.ndarray = field(default_factory=lambda: np.empty((0, 4), np.int64), repr=False)
    _thrs: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    _measured: np.ndarray = field(default_factory=lambda: np.empty(M.N_OUT), repr=False)
    _res: np.ndarray = field(default_factory=lambda: np.empty(C.N_RES), repr=False)
    _vector: np.ndarray | None = field(default=None, init=False, repr=False)
    _vector_of: DetectorParams | None = field(default=None, init=False, repr=False)

    @property
    def _P(self) -> np.ndarray:
        """The params as the compiled tests read them, made again whenever the params are replaced (they are frozen:
        never stale). Not made in ``__setattr__``: a Python ``__setattr__`` runs at every assignment, a few each frame."""
        if self._vector_of is not self.params:
            self._vector, self._vector_of = C.params_vector(self.params), self.params
        return self._vector

    @property
    def tracks(self) -> list[_Track]:
        """The patterns of the last frame, looked for in the next: their boxes and thresholds."""
        return [_Track(tuple(b), t) for b, t in zip(self._boxes.tolist(), self._thrs.tolist())]

    @tracks.setter
    def tracks(self, tracks: list[_Track]) -> None:
        self._boxes = np.array([tr.box for tr in tracks], np.int64).reshape(-1, 4)
        self._thrs = np.array([tr.threshold for tr in tracks], float)

    def reset(self) -> None:
        self.tracks = []
        self.frames = 0

    def detect(self, gray: np.ndarray) -> list[Detection]:
        """Patterns in ``gray`` (H, W) uint8 (a BGR image is converted)."""
        gray = _gray(gray)
        if self.camera.distorted:  # through a lens each pose is the detector's own (``_refine``)
            return self._detect_each(gray)
        return _detections(*self._frame(gray))

    def poses(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``detect``'s patterns as arrays: (K, 3, 3) each one's centre and its two normals (the better first, camera
        frame), and (K,) its ``margin_px``. Through a pinhole camera no ``Detection`` is made."""
        gray = _gray(gray)
        if self.camera.distorted:
            dets = self._detect_each(gray)
            return (np.array([(d.p_cam, *d.normals) for d in dets]).reshape(-1, 3, 3),
                    np.array([d.margin_px for d in dets], float))
        _, cs, ns, errs = self._frame(gray)[:4]
        return np.concatenate((cs[:, :1], ns), axis=1), errs[:, 1] - errs[:, 0]

    def _frame(self, gray: np.ndarray) -> tuple[np.ndarray, ...]:
        """One frame through a pinhole camera in one compiled call (``checks.camera_frame``: what ``_detect_each``
        does, the same patterns, without its ~60 Python operations a pattern and ~50 a frame); the tracking state
        kept. Returns ``camera_frame``'s res, cs, ns, errs and boxes."""
        p = self.params
        res, cs, ns, errs, boxes, self._thrs, self.frames, self._thr_index, self.threshold, thr = C.camera_frame(
            gray, self._boxes, self._thrs, self.frames, self._thr_index, self.threshold, p.full_every, p.max_patterns,
            self._P, self.camera.K, *CT.scratch(*gray.shape))
        self._boxes = boxes
        self.scan_threshold = thr if thr >= 0.0 else None
        self.full_scans += thr >= 0.0
        return res, cs, ns, errs, boxes

    def _detect_each(self, gray: np.ndarray) -> list[Detection]:
        """One frame, the tracked patterns and the whole-image scan each window and candidate by a Python loop: a
        lens's (whose poses are the detector's own), and the reference ``_frame`` is held to. Each tracked pattern
        looked for in its window; the whole image scanned when nothing is tracked, a tracked pattern was lost, or
        every ``full_every`` frames: at the last frame's threshold, or with nothing tracked at the next of the
        ladder (``checks.search_threshold``), which moves on when nothing is found."""
        p = self.params
        h, w = gray.shape
        found = self._track_each(gray)
        tracked = len(self._thrs)
        self.frames += 1
        self.scan_threshold = None
        if not tracked or len(found) < tracked or self.frames % max(p.full_every, 1) == 0:
            if tracked:
                thr = self.threshold
            else:
                thr, self._thr_index = C.search_threshold(gray, self._thr_index, p.min_contrast)
            if thr >= 0.0:  # -1: nothing in the image can be a pattern
                self.full_scans += 1
                self.scan_threshold = thr
                new = [d for d in self._scan(gray, thr, (0, 0, w, h), found) if not _duplicate(d, found)]
                if not new and not found:
                    self._thr_index += 1  # WhyCon: nothing found, try another threshold next time
                found.extend(new)
        found = found[: p.max_patterns]
        if found:
            self.threshold = C.mean(np.array([d.threshold for d in found]))
        self.tracks = [_Track(d.box, d.threshold) for d in found]
        return found

    def _track_each(self, gray: np.ndarray) -> list[Detection]:
        """The tracked patterns looked for, each in its window (``checks.window``) at its own threshold, window by window:
        of the patterns a window holds that are not at the place of one found in an earlier window, the one whose
        box corner lies nearest the track's. The patterns found, in the tracks' order."""
        h, w = gray.shape
        found: list[Detection] = []
        for tr in self.tracks:
            x, y = tr.box[:2]
            dets = [d for d in self._scan(gray, tr.threshold, C.window(*tr.box, w, h)) if not _duplicate(d, found)]
            if dets:
                found.append(min(dets, key=lambda d: abs(d.box[0] - x) + abs(d.box[1] - y)))
        return found

    def detect_still(self, gray: np.ndarray, why: list | None = None) -> list[Detection]:
        """Patterns in one photograph, with nothing known of earlier frames: the whole image is segmented at
        every threshold of the ladder (patterns under uneven light, or printed on different paper, are
        separated at different grey levels) and each pattern is measured from the segmentation whose
        threshold lies nearest its own black and white's midpoint. The tracking state is not touched.
        ``why`` receives the regions not taken (see ``_scan``)."""
        gray = _gray(gray)
        if why is not None:  # --explain: every region measured at every threshold, each failure said
            return self._still_explained(gray, why)
        # each region that looks like a ring at several thresholds is measured once or twice, not at each: first
        # at the middle of the thresholds it was segmented at (a pattern segments as a ring between its black
        # and its white, so near its midpoint), then at the one nearest the midpoint that measurement gives
        pts, table, members, first = self._still_places(gray)
        if self.camera.distorted:  # through a lens each pose is the detector's own
            return self._still_each(gray, pts, table, members, first)
        ng = len(first) - 1
        res, cs, ns = np.empty((ng, C.N_RES)), np.empty((ng, 2, 3)), np.empty((ng, 2, 3))
        errs, pick = np.zeros((ng, 2)), np.empty(ng, np.int64)
        P, K = self._P, self.camera.K
        # the places measured side by side (compiled, without the GIL), then kept in their order
        list(_pool().map(lambda part: C.still_measure(gray, pts, table, members, first, part, STILL_THREADS, P, K,
                                                      res, cs, ns, errs, pick), range(STILL_THREADS)))
        rows = C.distinct(res, pick)[: self.params.max_patterns]
        boxes = table[np.maximum(pick, 0)][:, C.S_GX:]
        return _detections(res, cs, ns, errs, boxes, rows)

    def _still_places(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A photograph segmented at every threshold of the ladder, its candidates grouped by place: (the points of
        every contour, the candidates (``checks.still_candidates``' rows, threshold after threshold), the
        candidates' rows place by place, each in the order made, and where each place's start: place ``g``'s are
        ``members[first[g]:first[g + 1]]``)."""
        h, w = gray.shape
        P = self._P
        # the thresholds' segmentations side by side (compiled, without the GIL), taken in the ladder's order
        segs = list(_pool().map(lambda t: C.still_candidates(gray, float(t), P, *CT.scratch(h, w)), STILL_THRESHOLDS))
        sizes = np.cumsum([0] + [len(pts) for pts, _ in segs])
        for (_, table), off in zip(segs, sizes.tolist()):
            table[:, C.S_O0:C.S_D1 + 1] += off  # rows of the points of every threshold, one after another
        pts, table = np.concatenate([pts for pts, _ in segs]), np.concatenate([table for _, table in segs])
        group, ng = C.places(np.ascontiguousarray(table[:, C.S_GX:]))
        members = np.argsort(group, kind="stable")  # each place's candidates together, in the order made
        return pts, table, members, np.searchsorted(group[members], np.arange(ng + 1))

    def _still_each(self, gray: np.ndarray, pts: np.ndarray, table: np.ndarray, members: np.ndarray,
                    first: np.ndarray) -> list[Detection]:
        """``detect_still``'s places measured one candidate at a time by Python (``_measure_once``): a lens's, and
        the reference the compiled ``checks.still_measure`` is held to."""
        found: list[Detection] = []
        for g in range(len(first) - 1):
            group = []
            for r in members[first[g]:first[g + 1]].tolist():
                thr, o0, o1, d0, d1, gx, gy, bw, bh = table[r].tolist()
                group.append((float(thr), (pts[o0:o1], pts[d0:d1], (0, 0), (gx, gy, bw, bh))))
            det = self._measure_once(gray, group)
            if det is not None and not _duplicate(det, found):
                found.append(det)
        return found[: self.params.max_patterns]

    def _measure_once(self, gray: np.ndarray, group: list[tuple[float, tuple]]) -> Detection | None:
        """One place's region, segmented at several thresholds: measured at the thresholds nearest their middle
        until a measurement succeeds, then again at the threshold nearest the pattern's midpoint if that one
        was not tried; the measurement from the threshold nearer its own midpoint is kept."""
        mid = 0.5 * (group[0][0] + group[-1][0])
        tried: set[float] = set()
        det, thr = None, 0.0
        for thr, cand in sorted(group, key=lambda it: abs(it[0] - mid)):
            tried.add(thr)
            det = self._refine(gray, *cand)
            if det is not None:
                break
        if det is None:
            return None
        t_near, cand = min(group, key=lambda it: abs(it[0] - det.threshold))
        if t_near not in tried:
            again = self._refine(gray, *cand)
            if again is not None and abs(t_near - again.threshold) < abs(thr - det.threshold):
                return again
        return det

    def _still_explained(self, gray: np.ndarray, why: list) -> list[Detection]:
        """``detect_still`` measuring every region at every threshold (each failure goes into ``why``), keeping
        each pattern's measurement from the threshold nearest its own midpoint."""
        h, w = gray.shape
        best: list[tuple[Detection, float]] = []  # (detection, |segmentation threshold - its midpoint|)
        for thr in STILL_THRESHOLDS:
            for d in self._scan(gray, float(thr), (0, 0, w, h), (), why):
                off = abs(thr - d.threshold)
                k = next((i for i, (f, _) in enumerate(best) if _duplicate(d, [f])), None)
                if k is None:
                    best.append((d, off))
                elif off < best[k][1]:
                    best[k] = (d, off)
        return [d for d, _ in best][: self.params.max_patterns]

    # ---- one segmentation of a window ----------------------------------------------------------------

    def _scan(self, gray: np.ndarray, thr: float, win: tuple[int, int, int, int],
              known: list[Detection] = (), why: list | None = None) -> list[Detection]:
        """Patterns in the window ``win`` (x0, y0, x1, y1) segmented at ``thr``; regions at the places of
        ``known`` patterns are not measured again. ``why``, when given, receives ``(x, y, w, h, reason)`` for
        every ring-like region (a dark region with a hole) that was not taken for a pattern."""
        out = []
        for outer, hole, off, box in self._candidates(gray, thr, win, known, why):
            det = self._refine(gray, outer, hole, off, box,
                               (lambda reason, box=box: why.append((*box, f"{reason} (threshold {thr:.0f})")))
                               if why is not None else None)
            if det is not None:
                out.append(det)
        return out

    def _candidates(self, gray: np.ndarray, thr: float, win: tuple[int, int, int, int],
                    known: list[Detection] = (), why: list | None = None) -> list[tuple]:
        """The regions of ``win`` segmented at ``thr`` that pass the region tests, to be measured: (outer
        contour, the disc's contour, the window's offset, box (x, y, w, h) in the image)."""
        x0, y0, x1, y1 = win
        pts, starts, hier = CT.find_contours(gray, thr, win)
        n = len(hier)
        if not n:
            return []
        kn = np.array([(f.u, f.v, f.a) for f in known]) if known else _NO_KNOWN
        cands = np.empty((n, 6), np.int64)
        rej = np.empty((n if why is not None else 0, 7))
        h, w = gray.shape
        nc, nr = C.ring_candidates(pts, starts, hier, x0, y0, x1, y1, w, h, self._P, kn, cands, rej)
        for gx, gy, bw, bh, code, v1, v2 in rej[:nr].tolist():
            why.append((int(gx), int(gy), int(bw), int(bh), f"{C.reason(int(code), v1, v2, self.params)} (threshold {thr:.0f})"))
        return [(pts[starts[k]:starts[k + 1]], pts[starts[j]:starts[j + 1]], (x0, y0), (gx, gy, bw, bh))
                for k, j, gx, gy, bw, bh in cands[:nc].tolist()]

    def _refine(self, gray: np.ndarray, outer: np.ndarray, hole: np.ndarray, off: tuple[int, int],
                box: tuple[int, int, int, int], reject=None) -> Detection | None:
        """Sub-pixel ellipse of the outer disc from grey-level moments, the tests on it, then the 3D position
        (``perception.checks.examine``: one compiled call). ``outer``, ``hole``: the region's and its disc's
        contours, offset by ``off``; ``reject`` receives the reason of a failed test."""
        p, cam, res = self.params, self.camera, self._res
        cs, ns, errs = np.empty((2, 3)), np.empty((2, 3)), np.empty(2)
        code = C.examine(gray, outer.reshape(-1, 2), hole.reshape(-1, 2), off[0], off[1], *box, self._P, cam.K,
                         cam.distorted, self._measured, res, cs, ns, errs)
        if code > C.NEEDS_POSE:
            if reject is not None:
                reject(C.reason(code, res[C.V1], res[C.V2], p))
            return None
        cx, cy, a, b, theta, ratio, quality, thr, su, sv = res[C.CX:C.SHIFT_V + 1].tolist()
        if code == C.NEEDS_POSE:  # through the lens: the conic of the undistorted rim's points
            Q = fit_conic(cam.normalize(_ellipse_points(cx, cy, a, b, theta, 24)))
            if not np.isfinite(Q).all() or not circle_pose(Q, 0.5 * p.diameter, cs, ns):
                return _failed(reject, C.NO_POSE, p)
            for k in range(2):
                errs[k] = np.linalg.norm(_inner_shift(cam, cs[k], ns[k], 0.5 * p.diameter, ratio) - (su, sv))
            if errs[1] < errs[0]:
                cs, ns, errs = cs[::-1].copy(), ns[::-1].copy(), errs[::-1].copy()
            pos = cs[0]
            if not (math.isfinite(pos[0]) and math.isfinite(pos[1]) and math.isfinite(pos[2])) or pos[2] <= 0:
                return _failed(reject, C.BEHIND, p)
        return _detection(res[C.CX:C.THRESHOLD + 1].tolist(), cs, ns, float(errs[1] - errs[0]), box)


def _detection(figures: list[float], cs: np.ndarray, ns: np.ndarray, margin: float, box: tuple[int, int, int, int]) -> Detection:
    """A pattern from ``examine``'s figures ``res[CX:THRESHOLD + 1]`` (as floats) and its two-fold pose: centres ``cs``
    and normals ``ns`` (2, 3), the better first; ``margin`` [px] how much better the first explains the disc's offset
    (the misfits' difference); ``box`` its region's."""
    cx, cy, a, b, theta, ratio, quality, thr = figures
    p = cs[0]
    return Detection(cx, cy, a, b, math.degrees(theta), p, (ns[0], ns[1]), (p, cs[1]), quality, thr, box, margin, ratio)


def _detections(res: np.ndarray, cs: np.ndarray, ns: np.ndarray, errs: np.ndarray, boxes: np.ndarray,
                rows: np.ndarray | None = None) -> list[Detection]:
    """``_detection`` of each row ``rows`` (None: every row) of the outputs of ``checks.camera_frame``, ``track_image``
    or ``scan_image``, the figures of all rows taken out of the arrays at once (three patterns 6.8 µs, against 7.2
    row by row)."""
    figures = res[:, C.CX:C.THRESHOLD + 1].tolist()
    margins = (errs[:, 1] - errs[:, 0]).tolist()
    bx = boxes.tolist()
    return [_detection(figures[i], cs[i], ns[i], margins[i], tuple(bx[i]))
            for i in (range(len(figures)) if rows is None else rows.tolist())]


def _failed(reject, code: int, p: DetectorParams) -> None:
    if reject is not None:
        reject(C.reason(code, 0.0, 0.0, p))


def _ellipse_points(cx: float, cy: float, a: float, b: float, theta: float, n: int) -> np.ndarray:
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    ct, st = math.cos(theta), math.sin(theta)
    return np.column_stack([cx + a * np.cos(t) * ct - b * np.sin(t) * st, cy + a * np.cos(t) * st + b * np.sin(t) * ct])


def _centre_px(cam: CameraModel, c: np.ndarray, n: np.ndarray, r: float) -> tuple[float, float]:
    """Pixel position of the centre of the ellipse that a circle (centre ``c``, unit normal ``n``, radius
    ``r``, camera frame) projects to (``circle_image_centre``, through the camera's lens)."""
    x, y = circle_image_centre(np.ascontiguousarray(c, np.float64), np.ascontiguousarray(n, np.float64), float(r))
    if cam.distorted:
        u, v = cam.project(np.array([[x, y, 1.0]]))[0]
        return float(u), float(v)
    K = cam.K
    return K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]


def _inner_shift(cam: CameraModel, c: np.ndarray, n: np.ndarray, radius: float, ratio: float) -> np.ndarray:
    """Image offset [px] of the inner circle's ellipse centre from the outer's, for a pattern at ``c`` with
    normal ``n`` (perspective moves the two apart in the direction of the tilt)."""
    ui, vi = _centre_px(cam, c, n, radius * ratio)
    uo, vo = _centre_px(cam, c, n, radius)
    return np.array([ui - uo, vi - vo])


_POOL = None
STILL_THREADS = min(2, os.cpu_count() or 1)  # a still's segmentations and measurements side by side: two (more cores
# share them with the rest of the ladder's Python)


def _pool():
    """The threads of a still's compiled, GIL-free segmentations and measurements."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=STILL_THREADS, thread_name_prefix="still")
    return _POOL


_NO_KNOWN = np.zeros((0, 3))


def _gray(img: np.ndarray) -> np.ndarray:
    """A mono8 image as the compiled segmentation and measurement take it (a BGR image converted, C-contiguous,
    read-only: ``contours.read_only``)."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        raise ValueError(f"image dtype {img.dtype}: expected uint8")
    return CT.read_only(np.ascontiguousarray(img))


def _duplicate(d: Detection, found: list[Detection]) -> bool:
    return any(abs(d.u - f.u) < max(2.0, 0.3 * f.a) and abs(d.v - f.v) < max(2.0, 0.3 * f.a) for f in found)
