"""WhyCon-style detector of circular patterns (Krajnik et al., "A practical multirobot localization system",
J. Intell. Robot. Syst. 2014): a black ring with a concentric white disc, on white.

For one mono8 image it returns each pattern's 3D position in the camera frame:

1. Segment: the image thresholded (dark = below ``threshold``) and the boundaries of the dark regions and
   of their holes traced (``cv2.findContours``, two-level hierarchy). A photograph with nothing known of it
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

The tolerances were set on real photographs (``tests/test_real_images.py``: printed patterns photographed
by others, under their light and through their lenses, and those photographs scaled, tilted and blurred)
and on rendered clutter, not on our renderer alone.

Like WhyCon the detector keeps the previous frame's patterns: it looks for each in a window around where it
was (with the threshold that segmented it) and scans the whole image only every ``full_every`` frames,
when a tracked pattern is lost, or when there is none.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import cv2
import numpy as np

from mavswarm.camera import CameraModel
from mavswarm.perception import measure as M
from mavswarm.perception.circle import circle_image_centre, circle_pose, ellipse_conic, pattern_pose
from mavswarm.perception.measure import contour_stats, grey_histogram, measure_region, moment_ellipse

WHYCON_INNER_RATIO = 50.0 / 122.0  # inner (white) / outer (black) diameter of WhyCon's printed pattern
STILL_THRESHOLDS = tuple(range(24, 240, 16))  # a photograph is segmented at each of these grey levels
_THRESHOLDS = (128, 64, 192, 96, 160, 32, 224, 80, 176, 112, 144, 48, 208)  # tried in turn while nothing is found
# ... but not one on a peak of the image's histogram: that many pixels this near it (a flat background and
# its noise) would be cut into thousands of specks (a 640 x 640 frame segmented at its background's level:
# 21 515 contours, 37 ms, against 35 and 0.19 ms a few levels away); a pattern's threshold, midway between
# its black and its white, lies where only edges are
SEARCH_BAND = 3  # [grey levels] either side of the threshold
SEARCH_PEAK = 0.25  # the part of the image within the band that makes it a peak
EDGE_ON_MARGIN = 0.85  # an outline whose (minor + 1 px) / (major + 1 px) lies below this x min_axis_ratio is not measured:
# in exp4 flight 81 % of the edge-on faces rejected before their measurement, no pattern lost (measured)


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


@dataclass(frozen=True)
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
    tracks: list[_Track] = field(default_factory=list)
    _thr_index: int = 0
    threshold: float = 128.0
    full_scans: int = 0
    _measured: np.ndarray = field(default_factory=lambda: np.empty(M.N_OUT), repr=False)

    def reset(self) -> None:
        self.tracks = []
        self.frames = 0

    def detect(self, gray: np.ndarray) -> list[Detection]:
        """Patterns in ``gray`` (H, W) uint8 (a BGR image is converted)."""
        if gray.ndim == 3:
            gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
        if gray.dtype != np.uint8:
            raise ValueError(f"image dtype {gray.dtype}: expected uint8")
        gray = np.ascontiguousarray(gray)  # the compiled measurement's layout
        p = self.params
        h, w = gray.shape
        found: list[Detection] = []
        lost = False
        for tr in self.tracks:
            x, y, bw, bh = tr.box
            m = max(bw, bh) // 2 + 6  # the pattern may have moved by half its size
            x0, y0 = max(x - m, 0), max(y - m, 0)
            x1, y1 = min(x + bw + m, w), min(y + bh + m, h)
            dets = self._scan(gray, tr.threshold, (x0, y0, x1, y1))
            dets = [d for d in dets if not _duplicate(d, found)]
            if dets:
                found.append(min(dets, key=lambda d: abs(d.box[0] - x) + abs(d.box[1] - y)))
            else:
                lost = True
        self.frames += 1
        if not self.tracks or lost or self.frames % max(p.full_every, 1) == 0:
            self.full_scans += 1
            thr = self.threshold if found or self.tracks else self._search_threshold(gray)
            new = [d for d in self._scan(gray, thr, (0, 0, w, h), found) if not _duplicate(d, found)]
            if not new and not found:
                self._thr_index += 1  # WhyCon: nothing found, try another threshold next time
            found.extend(new)
        found = found[: p.max_patterns]
        if found:
            self.threshold = _mean([d.threshold for d in found])
        self.tracks = [_Track(d.box, d.threshold) for d in found]
        return found

    def _search_threshold(self, gray: np.ndarray) -> float:
        """While nothing is found (WhyCon: another threshold each frame): the next of the ladder that is not on
        a peak of ``gray``'s histogram (if all are, the next)."""
        cum = np.concatenate([[0], np.cumsum(grey_histogram(gray, 4))]).tolist()  # every 16th pixel
        for _ in range(len(_THRESHOLDS)):
            t = _THRESHOLDS[self._thr_index % len(_THRESHOLDS)]
            if cum[min(t + SEARCH_BAND + 1, 256)] - cum[max(t - SEARCH_BAND, 0)] <= SEARCH_PEAK * cum[-1]:
                break
            self._thr_index += 1
        return float(_THRESHOLDS[self._thr_index % len(_THRESHOLDS)])

    def detect_still(self, gray: np.ndarray, why: list | None = None) -> list[Detection]:
        """Patterns in one photograph, with nothing known of earlier frames: the whole image is segmented at
        every threshold of the ladder (patterns under uneven light, or printed on different paper, are
        separated at different grey levels) and each pattern is measured from the segmentation whose
        threshold lies nearest its own black and white's midpoint. The tracking state is not touched.
        ``why`` receives the regions not taken (see ``_scan``)."""
        if gray.ndim == 3:
            gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
        if gray.dtype != np.uint8:
            raise ValueError(f"image dtype {gray.dtype}: expected uint8")
        gray = np.ascontiguousarray(gray)  # the compiled measurement's layout
        if why is not None:  # --explain: every region measured at every threshold, each failure said
            return self._still_explained(gray, why)
        # each region that looks like a ring at several thresholds is measured once or twice, not at each: first
        # at the middle of the thresholds it was segmented at (a pattern segments as a ring between its black
        # and its white, so near its midpoint), then at the one nearest the midpoint that measurement gives
        h, w = gray.shape
        places = _Places()
        # the thresholds' segmentations side by side (OpenCV lets go of the GIL), taken in the ladder's order
        for thr, cands in zip(STILL_THRESHOLDS, _pool().map(lambda t: self._candidates(gray, float(t), (0, 0, w, h)),
                                                            STILL_THRESHOLDS)):
            for cand in cands:
                places.add(float(thr), cand)
        groups = places.groups
        found: list[Detection] = []
        for g in groups:
            det = self._measure_once(gray, g)
            if det is not None and not _duplicate(det, found):
                found.append(det)
        return found[: self.params.max_patterns]

    def _measure_once(self, gray: np.ndarray, group: list[tuple[float, tuple, tuple]]) -> Detection | None:
        """One place's region, segmented at several thresholds: measured at the thresholds nearest their middle
        until a measurement succeeds, then again at the threshold nearest the pattern's midpoint if that one
        was not tried; the measurement from the threshold nearer its own midpoint is kept."""
        mid = 0.5 * (group[0][0] + group[-1][0])
        tried: set[float] = set()
        det, thr = None, 0.0
        for thr, cand, _ in sorted(group, key=lambda it: abs(it[0] - mid)):
            tried.add(thr)
            det = self._refine(gray, *cand)
            if det is not None:
                break
        if det is None:
            return None
        t_near, cand, _ = min(group, key=lambda it: abs(it[0] - det.threshold))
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

    def _candidates(self, gray: np.ndarray, thr: float, win: tuple[int, int, int, int],  # noqa: C901 - the region tests in order, each a condition and its reason (--explain)
                    known: list[Detection] = (), why: list | None = None) -> list[tuple]:
        """The regions of ``win`` segmented at ``thr`` that pass the region tests, to be measured: (outer
        contour, the disc's contour, the window's offset, box (x, y, w, h) in the image)."""
        x0, y0, x1, y1 = win
        sub = gray[y0:y1, x0:x1]
        if cv2.minMaxLoc(sub)[0] > thr:
            return []  # nothing at or below the threshold: no dark region (a camera that sees only background)
        _, dark = cv2.threshold(sub, thr, 255, cv2.THRESH_BINARY_INV)
        contours, hier = cv2.findContours(dark, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        if hier is None:
            return []
        hier = hier[0].tolist()
        top = [k for k, (_, _, child, parent) in enumerate(hier) if parent == -1 and child != -1]  # outer, with a hole
        p = self.params
        min_area = 0.25 * math.pi * p.min_px**2 * (1.0 - p.inner_ratio**2) * 0.3
        h, w = gray.shape
        out = []

        def reject(box, reason: str) -> None:
            if why is not None:
                why.append((*box, f"{reason} (threshold {thr:.0f})"))

        for k in top:
            child = hier[k][2]
            outer = contours[k]
            bx, by, bw, bh, a_out, perim_o, *mo = contour_stats(outer.reshape(-1, 2))  # one compiled pass
            gx, gy = bx + x0, by + y0
            box = (gx, gy, bw, bh)
            if max(bw, bh) < p.min_px * 0.8:
                continue
            if bx <= 0 or by <= 0 or bx + bw >= x1 - x0 or by + bh >= y1 - y0:
                if gx <= 0 or gy <= 0 or gx + bw >= w or gy + bh >= h:
                    reject(box, "cut by the image border")
                continue  # cut by the window: the whole-image scan finds it
            if known and any(abs(gx + 0.5 * bw - f.u) < max(2.0, 0.3 * f.a) and abs(gy + 0.5 * bh - f.v) < max(2.0, 0.3 * f.a)
                             for f in known):
                continue
            if a_out < min_area:
                continue
            # the biggest hole is the white disc; the others (print flaws, glare, a WhyCode ring's bits) small
            holes, c = [], child
            while c != -1:
                holes.append(c)
                c = hier[c][0]
            stats = [contour_stats(contours[c].reshape(-1, 2)) for c in holes]
            areas = [st[4] for st in stats]
            j = max(range(len(areas)), key=areas.__getitem__)
            a_in = areas[j]
            if a_in <= 0:
                continue
            if sum(areas) - a_in > 0.5 * a_in:
                reject(box, "the ring has holes beside the disc")
                continue
            # contour polygons run through boundary pixel centres: half a pixel inside the outer edge, half
            # outside the hole's edge; correct both by the perimeter / 2 before comparing areas
            perim_i, mi = stats[j][5], stats[j][6:]
            a_o = a_out + 0.5 * perim_o
            a_i = max(a_in - 0.5 * perim_i, 0.5)
            ratio = math.sqrt(a_i / a_o)  # the disc's diameter over the ring's, as segmented
            if abs(ratio - p.inner_ratio) > p.ratio_tolerance + 0.1:  # segmentation moves it: refined below
                reject(box, f"disc / ring diameter {ratio:.2f}, not {p.inner_ratio:.2f} +- {p.ratio_tolerance:.2f}")
                continue
            if mo[0] <= 0 or mi[0] <= 0:
                continue
            if math.hypot(mo[1] / mo[0] - mi[1] / mi[0], mo[2] / mo[0] - mi[2] / mi[0]) \
                    > p.centre_tolerance * max(bw, bh) + 1.0:
                reject(box, "the disc is off the ring's centre")
                continue
            el_o = _ellipse(*mo)
            if el_o is None or abs(el_o[5] - 1.0) > p.roundness_tolerance:
                reject(box, "the outline is not an ellipse (area)")
                continue
            # seen too nearly edge-on to measure, already in the segmented outline (a margin below the test on
            # the grey levels: the outline runs half a pixel inside the edge, its axes' ratio lies lower)
            if (el_o[3] + 1.0) / (el_o[2] + 1.0) < EDGE_ON_MARGIN * p.min_axis_ratio:
                reject(box, f"seen edge-on (axes of the outline {el_o[3] / el_o[2]:.2f}, below min_axis_ratio "
                            f"{p.min_axis_ratio:.2f})")
                continue
            if not _round(mi, p.disc_roundness_tolerance):
                reject(box, "the disc is not round (area)")
                continue
            out.append((outer, contours[holes[j]], (x0, y0), box))
        return out

    def _refine(self, gray: np.ndarray, outer: np.ndarray, hole: np.ndarray, off: tuple[int, int],  # noqa: C901 - the measurement's tests in order, each a condition and its reason (--explain)
                box: tuple[int, int, int, int], reject=None) -> Detection | None:
        """Sub-pixel ellipse of the outer disc from grey-level moments (``perception.measure``), the tests on
        it, then the 3D position. ``outer``, ``hole``: the region's and its disc's contours, offset by ``off``."""
        p = self.params
        gx, gy, bw, bh = box
        h, w = gray.shape

        def fail(reason: str) -> None:
            if reject is not None:
                reject(reason)

        m = max(2, int(0.08 * max(bw, bh)))  # [px] the white margin looked at around the ring
        pad = m + 2
        rx0, ry0 = max(gx - pad, 0), max(gy - pad, 0)
        rx1, ry1 = min(gx + bw + pad, w), min(gy + bh + pad, h)
        r = self._measured
        measure_region(gray, rx0, ry0, rx1, ry1, outer.reshape(-1, 2), hole.reshape(-1, 2), off[0], off[1], float(m),
                       p.blur_px, p.min_contrast, r)
        r = r.tolist()
        black, paper = r[M.BLACK], r[M.PAPER]
        if math.isnan(black) or math.isnan(paper):
            return fail("too thin to measure")
        if paper - black < p.min_contrast:
            return fail(f"contrast {paper - black:.0f} grey levels, below {p.min_contrast:.0f}")
        cx, cy, a, b, theta, roundness = r[M.OUTER:M.OUTER + 6]
        el_in = r[M.INNER:M.INNER + 6]
        if math.isnan(a) or math.isnan(el_in[2]):
            return fail("no ellipse in the grey levels")
        if 2 * a < p.min_px:
            return fail(f"{2 * a:.0f} px across, below min_px {p.min_px:.0f}")
        if abs(roundness - 1.0) > 0.5 * p.roundness_tolerance:
            return fail(f"the grey levels fill {roundness:.2f} of their ellipse")
        if b < p.min_axis_ratio * a:
            return fail(f"seen edge-on (axes {b / a:.2f}, below min_axis_ratio {p.min_axis_ratio:.2f})")
        # the region's outline must be one ellipse all round: a ring partly hidden behind something is not
        # measured (its moments would place it wrongly). Its scale follows the threshold (a blurred edge
        # segments wider or narrower), so the outline's shape is compared, not its size.
        dev = r[M.OUTLINE_DEV]
        if dev > max(p.outline_tolerance, 1.6 / b):
            return fail(f"the outline departs {100 * dev:.0f} % from the ellipse")
        # WhyCon: the disc is the ring's inner rim, concentric, so both axes shrink by one ratio
        ra, rb = el_in[2] / a, el_in[3] / b
        if abs(ra / rb - 1.0) > p.axis_tolerance + 2.0 / b:
            return fail(f"the disc's axes shrink by {ra:.2f} and {rb:.2f}: not the ring's inner ellipse")
        # a pattern's disc is its ring's outline scaled down: the anisotropic part of the disc's second moments
        # is ratio^2 times the ring's, and blur (adding the same variance along every axis) leaves it alone
        # while making the disc look rounder. So the disc may be rounder than the scaled outline along the
        # outline's own axes, never longer and never turned: a letter "o" or "0" (one stroke width, its hole
        # longer than its outline) or a hole elongated across the ring is not a pattern.
        longer, across = _disc_shape(a, b, theta, el_in[2], el_in[3], el_in[4])
        if longer > p.disc_shape_tolerance + 0.3 / b:
            return fail(f"the disc is longer than the ring's outline ({longer:.3f})")
        if across > p.disc_turn_tolerance + 0.3 / b:
            return fail(f"the disc is turned against the ring's outline ({across:.3f})")
        ratio = 0.5 * (ra + rb)
        if abs(ratio - p.inner_ratio) > p.ratio_tolerance:
            return fail(f"disc / ring diameter {ratio:.2f}, not {p.inner_ratio:.2f} +- {p.ratio_tolerance:.2f}")
        # printed on white: the paper around the ring is bright all round (a glyph or a hole in clutter is not,
        # nor a letter "o" between its neighbours); where the image ends, nothing is asked of it
        n_rim = r[M.RIM_N]
        if n_rim:
            if r[M.RIM_DARK] > p.margin_dark_fraction * n_rim:
                return fail(f"no white margin around the ring ({100 * r[M.RIM_DARK] / n_rim:.0f} % of it dark)")
            margin = r[M.RIM_MEDIAN]
            if margin < paper - p.margin_tolerance * (paper - black):
                return fail(f"the margin ({margin:.0f}) is not the disc's white ({paper:.0f})")
        cam = self.camera
        cs, ns, errs = np.empty((2, 3)), np.empty((2, 3)), np.empty(2)
        # the two-fold solution: the one whose concentric inner circle projects where the disc is comes first
        su, sv = el_in[0] - cx, el_in[1] - cy
        if not cam.distorted:
            if not pattern_pose(cx, cy, a, b, theta, cam.K, 0.5 * p.diameter, ratio, su, sv, cs, ns, errs):
                return fail("no circle pose")
        else:
            Q = fit_conic(cam.normalize(_ellipse_points(cx, cy, a, b, theta, 24)))
            if not np.isfinite(Q).all() or not circle_pose(Q, 0.5 * p.diameter, cs, ns):
                return fail("no circle pose")
            for k in range(2):
                errs[k] = np.linalg.norm(_inner_shift(cam, cs[k], ns[k], 0.5 * p.diameter, ratio) - (su, sv))
            if errs[1] < errs[0]:
                cs, ns, errs = cs[::-1].copy(), ns[::-1].copy(), errs[::-1].copy()
        centres, normals = (cs[0], cs[1]), (ns[0], ns[1])
        pos = centres[0]
        if not (math.isfinite(pos[0]) and math.isfinite(pos[1]) and math.isfinite(pos[2])) or pos[2] <= 0:
            return fail("no circle pose in front of the camera")
        quality = max(0.0, 1.0 - abs(roundness - 1.0) / p.roundness_tolerance
                      - abs(ratio - p.inner_ratio) / max(p.ratio_tolerance, 1e-9) * 0.5)
        thr = 0.5 * (black + paper)
        return Detection(cx, cy, a, b, math.degrees(theta), pos, normals, centres, quality, thr, (gx, gy, bw, bh),
                         float(errs[1] - errs[0]), ratio)


def _ellipse(m00: float, m10: float, m01: float, mu20: float, mu11: float, mu02: float) -> tuple[float, ...] | None:
    """``perception.measure.moment_ellipse`` of a segmented outline's moments (``contour_stats``), or None."""
    el = moment_ellipse(m00, m10, m01, mu20, mu11, mu02, 0.0)
    return None if math.isnan(el[0]) else el


def _disc_shape(a: float, b: float, theta: float, ai: float, bi: float, thi: float) -> tuple[float, float]:
    """How the inner ellipse (``ai``, ``bi``, ``thi``) departs from the outer one (``a``, ``b``, ``theta``) scaled
    by their area ratio r2, compared in the anisotropic part of their moments (the vector (a^2 - b^2) / 2 at
    angle 2 theta) over a^2 / 2: (how much longer along the outer's elongation than r2 times it; how much
    of the inner's elongation lies elsewhere: across it, or against it). Blur only lowers the first."""
    r2 = ai * bi / (a * b)
    do = 0.5 * (a * a - b * b)
    di = 0.5 * (ai * ai - bi * bi)
    dix, diy = di * math.cos(2 * thi), di * math.sin(2 * thi)
    s = 2.0 / (a * a)
    if do < 1e-9 * a * a:  # a round outline: any elongation of the disc is off
        return 0.0, s * di
    ux, uy = math.cos(2 * theta), math.sin(2 * theta)
    along = dix * ux + diy * uy  # the inner's elongation along the outer's
    across = abs(-dix * uy + diy * ux)
    return s * (along - r2 * do), s * math.hypot(across, min(along, 0.0))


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


def _round(m: tuple[float, ...], tol: float) -> bool:
    el = _ellipse(*m)
    return el is not None and abs(el[5] - 1.0) <= tol


PLACE_CELL = 16.0  # [px] the grid ``_Places`` files its groups in


class _Places:
    """``detect_still``'s candidates grouped by place: one joins the first group (in the order they were made)
    whose first member lies nearer than max(2, 0.3 r) px to it along both axes (r: half the candidate's larger
    side), else it starts a group. A grid of ``PLACE_CELL`` cells finds the groups near it (a photograph's
    ladder gives hundreds of candidates: a walk through every group for each took a sixth of its time)."""

    def __init__(self):
        self.groups: list[list[tuple[float, tuple, tuple[float, float]]]] = []  # (threshold, candidate, (u, v))
        self.cells: dict[tuple[int, int], list[int]] = {}

    def add(self, thr: float, cand: tuple) -> None:
        gx, gy, bw, bh = cand[3]
        u, v, r = gx + 0.5 * bw, gy + 0.5 * bh, 0.5 * max(bw, bh)
        tol = max(2.0, 0.3 * r)
        best = None
        for cx in range(math.floor((u - tol) / PLACE_CELL), math.floor((u + tol) / PLACE_CELL) + 1):
            for cy in range(math.floor((v - tol) / PLACE_CELL), math.floor((v + tol) / PLACE_CELL) + 1):
                for k in self.cells.get((cx, cy), ()):
                    gu, gv = self.groups[k][0][2]
                    if abs(gu - u) < tol and abs(gv - v) < tol and (best is None or k < best):
                        best = k
        if best is None:
            self.cells.setdefault((math.floor(u / PLACE_CELL), math.floor(v / PLACE_CELL)), []).append(len(self.groups))
            self.groups.append([(thr, cand, (u, v))])
        else:
            self.groups[best].append((thr, cand, (u, v)))


_POOL = None


def _pool():
    """Threads for a still's segmentations: two (what OpenCV gains from its GIL-free calls; more cores
    share them with the rest of the ladder's Python)."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=min(2, os.cpu_count() or 1), thread_name_prefix="still")
    return _POOL


def _mean(values: list[float]) -> float:
    """``float(np.mean(values))``, the same number: numpy adds fewer than 8 values one after another (pairwise
    beyond), so those are added here in order, without making an array of them (a few microseconds a frame)."""
    if len(values) >= 8:
        return float(np.mean(values))
    total = 0.0
    for v in values:
        total += v
    return total / len(values)


def _duplicate(d: Detection, found: list[Detection]) -> bool:
    return any(abs(d.u - f.u) < max(2.0, 0.3 * f.a) and abs(d.v - f.v) < max(2.0, 0.3 * f.a) for f in found)
