"""The detector's tests of a segmented region, compiled, each failure a code for its reason.

``perception.detector`` segments an image window (``perception.contours``) and hands its contours over here, in two
stages as it takes them:

- ``ring_candidates``: every dark region with a hole, tested on its contours (``measure.contour_stats``: box,
  polygon area, perimeter and moments): not cut by the image border, one disc and no other large hole, the disc /
  ring diameter near the expected one, the disc at the ring's centre, the outline an ellipse by its area, not seen
  edge-on, the disc round. What passes is written into a table of candidates.
- ``examine``: one candidate measured on the grey levels (``measure.measure_region``), the tests on its figures (the
  module text of ``perception.detector``), then its pose through a pinhole camera (``circle.pattern_pose``); a lens
  with distortion leaves the pose to the detector.

Each test that fails returns (or, with ``explain``, files) a code; ``reason`` turns a code and its figures into the
sentence ``mavswarm detect --explain`` writes. One compiled call a window and one a candidate instead of ~70 Python
operations each (a third of an image-mode agent's detector time, 2026-12-24).

``track_windows`` runs both stages over every tracked window of an image in one call, and chooses each window's
pattern as the detector's loop over its windows does (the loop stays for a lens, whose pose is the detector's); a
tracked pattern 0.13 -> 0.10 ms, exp4 flight. ``track_image`` makes the windows and segments them in the same call,
so that a camera's tracked patterns take one call and the Python around it no more than their detections;
``scan_image`` does the same for a whole-image scan (segmentation, candidates, their measurement).

``camera_frame`` is a pinhole camera's whole frame in one call: ``track_image``, then when it is due the threshold
search (``search_threshold``) and ``scan_image``, the tracking state passed in and out. The detector's Python around
its compiled calls had become ~40 % of an image-mode agent's detector time (2026-12-25: ~60 operations a pattern,
~50 a frame); the detector's loop over windows (``PatternDetector._detect_each``, a lens's) is the reference it is
held to, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np

from mavswarm.jit import njit
from mavswarm.perception import measure as M
from mavswarm.perception.circle import pattern_pose
from mavswarm.perception.contours import windows_contours
from mavswarm.perception.measure import contour_stats, measure_region, moment_ellipse

WINDOW_SHARE, WINDOW_PX = 8, 6  # a tracked pattern is looked for within (its box's larger side / 8 + 6) px of its box:
# at 30 Hz exp4's and sim1's patterns move by at most 1 px a frame (p99 2-4 % of their size; measured), and one that
# moved farther is lost, which makes the whole-image scan of the same frame find it
EDGE_ON_MARGIN = 0.85  # an outline whose (minor + 1 px) / (major + 1 px) lies below this x min_axis_ratio is not measured:
# in exp4 flight 81 % of the edge-on faces rejected before their measurement, no pattern lost (measured)

# the detector's parameters as the compiled tests read them: ``params_vector(DetectorParams)[i]``
PARAMS = ("diameter", "inner_ratio", "min_px", "ratio_tolerance", "roundness_tolerance", "disc_roundness_tolerance",
          "disc_shape_tolerance", "disc_turn_tolerance", "margin_dark_fraction", "margin_tolerance", "min_contrast",
          "centre_tolerance", "min_axis_ratio", "outline_tolerance", "axis_tolerance", "blur_px")
(DIAMETER, INNER_RATIO, MIN_PX, RATIO_TOL, ROUND_TOL, DISC_ROUND_TOL, DISC_SHAPE_TOL, DISC_TURN_TOL, MARGIN_DARK,
 MARGIN_TOL, MIN_CONTRAST, CENTRE_TOL, MIN_AXIS_RATIO, OUTLINE_TOL, AXIS_TOL, BLUR_PX) = range(len(PARAMS))

# codes: 0 a pattern, NEEDS_POSE measured (its pose through the lens is the caller's), the rest the reasons
OK, NEEDS_POSE = 0, 1
(BORDER, HOLES, SEGMENTED_RATIO, OFF_CENTRE, NOT_ELLIPSE, OUTLINE_EDGE_ON, DISC_NOT_ROUND) = range(2, 9)  # the regions'
(THIN, CONTRAST, NO_ELLIPSE, SMALL, FILL, EDGE_ON, OUTLINE, AXES, LONGER, TURNED, RATIO, NO_MARGIN, MARGIN, NO_POSE,
 BEHIND) = range(10, 25)  # the measurements'
_RATIO_SENTENCE = "disc / ring diameter {v1:.2f}, not {inner_ratio:.2f} +- {ratio_tolerance:.2f}"
REASONS = {  # code: the sentence, from the figures v1, v2 and the detector's parameters
    BORDER: "cut by the image border",
    HOLES: "the ring has holes beside the disc",
    SEGMENTED_RATIO: _RATIO_SENTENCE,
    OFF_CENTRE: "the disc is off the ring's centre",
    NOT_ELLIPSE: "the outline is not an ellipse (area)",
    OUTLINE_EDGE_ON: "seen edge-on (axes of the outline {v1:.2f}, below min_axis_ratio {min_axis_ratio:.2f})",
    DISC_NOT_ROUND: "the disc is not round (area)",
    THIN: "too thin to measure",
    CONTRAST: "contrast {v1:.0f} grey levels, below {min_contrast:.0f}",
    NO_ELLIPSE: "no ellipse in the grey levels",
    SMALL: "{v1:.0f} px across, below min_px {min_px:.0f}",
    FILL: "the grey levels fill {v1:.2f} of their ellipse",
    EDGE_ON: "seen edge-on (axes {v1:.2f}, below min_axis_ratio {min_axis_ratio:.2f})",
    OUTLINE: "the outline departs {v1:.0f} % from the ellipse",
    AXES: "the disc's axes shrink by {v1:.2f} and {v2:.2f}: not the ring's inner ellipse",
    LONGER: "the disc is longer than the ring's outline ({v1:.3f})",
    TURNED: "the disc is turned against the ring's outline ({v1:.3f})",
    RATIO: _RATIO_SENTENCE,
    NO_MARGIN: "no white margin around the ring ({v1:.0f} % of it dark)",
    MARGIN: "the margin ({v1:.0f}) is not the disc's white ({v2:.0f})",
    NO_POSE: "no circle pose",
    BEHIND: "no circle pose in front of the camera",
}

# what ``examine`` writes into its ``res`` (N_RES,)
V1, V2 = 0, 1  # the figures of a failed test
CX, CY, A, B, THETA, INNER, QUALITY, THRESHOLD, SHIFT_U, SHIFT_V = range(2, 12)  # INNER: disc / ring diameter
N_RES = 12


def params_vector(p) -> np.ndarray:
    """A ``DetectorParams``' numbers in the order ``PARAMS`` names them."""
    return np.array([float(getattr(p, name)) for name in PARAMS])


def reason(code: int, v1: float, v2: float, p) -> str:
    """The sentence for a test's ``code`` with its figures and the detector's parameters ``p``."""
    return REASONS[code].format(v1=v1, v2=v2, **asdict(p))


@njit(cache=True)
def _reject(rej, n, gx, gy, bw, bh, code, v1):
    if rej.shape[0]:
        rej[n, 0], rej[n, 1], rej[n, 2], rej[n, 3] = gx, gy, bw, bh
        rej[n, 4], rej[n, 5], rej[n, 6] = code, v1, 0.0
        return n + 1
    return n


@njit(cache=True)
def _round(m, tol):
    el = moment_ellipse(m[0], m[1], m[2], m[3], m[4], m[5], 0.0)
    return not math.isnan(el[0]) and abs(el[5] - 1.0) <= tol


@njit(cache=True)
def _near(u, v, found, nf):
    """Whether (u, v) lies at the place of one of the first ``nf`` patterns ``found`` (u, v, a): within
    max(2, 0.3 a) px along both axes."""
    for f in range(nf):
        tol = max(2.0, 0.3 * found[f, 2])
        if abs(u - found[f, 0]) < tol and abs(v - found[f, 1]) < tol:
            return True
    return False


@njit(cache=True, nogil=True)  # a photograph's thresholds are tested side by side, in threads
def ring_candidates(pts, starts, hier, x0, y0, x1, y1, w, h, P, known, cands, rej):  # noqa: C901 - the region tests in order
    """The regions of a window (x0, y0)-(x1, y1) of a w x h image that pass the region tests. ``pts`` (N, 2) int32
    holds every contour's points, contour i at ``starts[i]:starts[i + 1]``; ``hier`` (n, 4) is findContours'
    RETR_CCOMP hierarchy; ``P`` the ``params_vector``; ``known`` (K, 3) the u, v, a [px] of patterns found already
    (their places are not measured again). Writes (outer contour, disc contour, x, y, w, h) into ``cands`` (n, 6)
    and, when ``rej`` has rows, (x, y, w, h, code, v1, v2) for each ring-like region not taken; returns how many
    of each."""
    min_px, ir = P[MIN_PX], P[INNER_RATIO]
    min_area = 0.25 * math.pi * min_px ** 2 * (1.0 - ir ** 2) * 0.3
    nc = nr = 0
    for k in range(hier.shape[0]):
        child = hier[k, 2]
        if hier[k, 3] != -1 or child == -1:
            continue  # only an outer contour with a hole
        st = contour_stats(pts[starts[k]:starts[k + 1]])
        bx, by, bw, bh, a_out, perim_o = st[0], st[1], st[2], st[3], st[4], st[5]
        gx, gy = bx + x0, by + y0
        if max(bw, bh) < min_px * 0.8:
            continue
        if bx <= 0 or by <= 0 or bx + bw >= x1 - x0 or by + bh >= y1 - y0:
            if gx <= 0 or gy <= 0 or gx + bw >= w or gy + bh >= h:
                nr = _reject(rej, nr, gx, gy, bw, bh, BORDER, 0.0)
            continue  # cut by the window: the whole-image scan finds it
        if _near(gx + 0.5 * bw, gy + 0.5 * bh, known, known.shape[0]) or a_out < min_area:
            continue
        # the biggest hole is the white disc (the first of equal ones); the others (print flaws, glare, a WhyCode
        # ring's bits) small
        disc, si = child, contour_stats(pts[starts[child]:starts[child + 1]])  # the disc so far, its stats
        total = si[4]  # every hole's area, added in the hierarchy's order
        c = hier[child, 0]
        while c != -1:
            st_c = contour_stats(pts[starts[c]:starts[c + 1]])
            total += st_c[4]
            if st_c[4] > si[4]:
                disc, si = c, st_c
            c = hier[c, 0]
        a_in = si[4]
        if a_in <= 0:
            continue
        if total - a_in > 0.5 * a_in:
            nr = _reject(rej, nr, gx, gy, bw, bh, HOLES, 0.0)
            continue
        # contour polygons run through boundary pixel centres: half a pixel inside the outer edge, half outside the
        # hole's edge; correct both by the perimeter / 2 before comparing areas
        a_o = a_out + 0.5 * perim_o
        a_i = max(a_in - 0.5 * si[5], 0.5)
        ratio = math.sqrt(a_i / a_o)  # the disc's diameter over the ring's, as segmented
        if abs(ratio - ir) > P[RATIO_TOL] + 0.1:  # segmentation moves it: refined by the measurement
            nr = _reject(rej, nr, gx, gy, bw, bh, SEGMENTED_RATIO, ratio)
            continue
        mo = st[6:]
        mi = si[6:]
        if mo[0] <= 0 or mi[0] <= 0:
            continue
        if math.hypot(mo[1] / mo[0] - mi[1] / mi[0], mo[2] / mo[0] - mi[2] / mi[0]) > P[CENTRE_TOL] * max(bw, bh) + 1.0:
            nr = _reject(rej, nr, gx, gy, bw, bh, OFF_CENTRE, 0.0)
            continue
        el_o = moment_ellipse(mo[0], mo[1], mo[2], mo[3], mo[4], mo[5], 0.0)
        if math.isnan(el_o[0]) or abs(el_o[5] - 1.0) > P[ROUND_TOL]:
            nr = _reject(rej, nr, gx, gy, bw, bh, NOT_ELLIPSE, 0.0)
            continue
        # seen too nearly edge-on to measure, already in the segmented outline (a margin below the test on the grey
        # levels: the outline runs half a pixel inside the edge, its axes' ratio lies lower)
        if (el_o[3] + 1.0) / (el_o[2] + 1.0) < EDGE_ON_MARGIN * P[MIN_AXIS_RATIO]:
            nr = _reject(rej, nr, gx, gy, bw, bh, OUTLINE_EDGE_ON, el_o[3] / el_o[2])
            continue
        if not _round(mi, P[DISC_ROUND_TOL]):
            nr = _reject(rej, nr, gx, gy, bw, bh, DISC_NOT_ROUND, 0.0)
            continue
        cands[nc, 0], cands[nc, 1], cands[nc, 2], cands[nc, 3], cands[nc, 4], cands[nc, 5] = k, disc, gx, gy, bw, bh
        nc += 1
    return nc, nr


@njit(cache=True)
def disc_shape(a, b, theta, ai, bi, thi):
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


@njit(cache=True)
def _fail(res, code, v1, v2):
    res[V1], res[V2] = v1, v2
    return code


@njit(cache=True)
def examine(gray, outer, hole, ox, oy, gx, gy, bw, bh, P, K, distorted, measured, res, cs, ns, errs):  # noqa: C901 - the measurement's tests in order
    """One candidate of ``ring_candidates`` (``outer``, ``hole``: its contours, of a window at (``ox``, ``oy``); box
    ``gx``, ``gy``, ``bw``, ``bh`` in ``gray``) measured and tested. Returns ``OK`` with ``res`` (``N_RES``,) and the
    two-fold pose (centres ``cs``, normals ``ns`` (2, 3), misfits ``errs`` (2,) [px], the better first) written;
    ``NEEDS_POSE`` with ``res`` written when the lens is ``distorted``; otherwise the code of the test that failed,
    its figures in ``res[V1]``, ``res[V2]``. ``measured`` (``measure.N_OUT``,) receives the measurement."""
    h, w = gray.shape
    m = max(2, int(0.08 * max(bw, bh)))  # [px] the white margin looked at around the ring
    pad = m + 2
    rx0, ry0 = max(gx - pad, 0), max(gy - pad, 0)
    rx1, ry1 = min(gx + bw + pad, w), min(gy + bh + pad, h)
    r = measured
    measure_region(gray, rx0, ry0, rx1, ry1, outer, hole, ox, oy, float(m), P[BLUR_PX], P[MIN_CONTRAST], r)
    black, paper = r[M.BLACK], r[M.PAPER]
    if math.isnan(black) or math.isnan(paper):
        return _fail(res, THIN, 0.0, 0.0)
    if paper - black < P[MIN_CONTRAST]:
        return _fail(res, CONTRAST, paper - black, 0.0)
    cx, cy, a, b, theta, roundness = r[M.OUTER], r[M.OUTER + 1], r[M.OUTER + 2], r[M.OUTER + 3], r[M.OUTER + 4], r[M.OUTER + 5]
    icx, icy, ia, ib, ith = r[M.INNER], r[M.INNER + 1], r[M.INNER + 2], r[M.INNER + 3], r[M.INNER + 4]
    if math.isnan(a) or math.isnan(ia):
        return _fail(res, NO_ELLIPSE, 0.0, 0.0)
    if 2 * a < P[MIN_PX]:
        return _fail(res, SMALL, 2 * a, 0.0)
    if abs(roundness - 1.0) > 0.5 * P[ROUND_TOL]:
        return _fail(res, FILL, roundness, 0.0)
    if b < P[MIN_AXIS_RATIO] * a:
        return _fail(res, EDGE_ON, b / a, 0.0)
    # the region's outline must be one ellipse all round: a ring partly hidden behind something is not measured
    # (its moments would place it wrongly). Its scale follows the threshold (a blurred edge segments wider or
    # narrower), so the outline's shape is compared, not its size.
    dev = r[M.OUTLINE_DEV]
    if dev > max(P[OUTLINE_TOL], 1.6 / b):
        return _fail(res, OUTLINE, 100 * dev, 0.0)
    # WhyCon: the disc is the ring's inner rim, concentric, so both axes shrink by one ratio
    ra, rb = ia / a, ib / b
    if abs(ra / rb - 1.0) > P[AXIS_TOL] + 2.0 / b:
        return _fail(res, AXES, ra, rb)
    # a pattern's disc is its ring's outline scaled down: the anisotropic part of the disc's second moments is
    # ratio^2 times the ring's, and blur (adding the same variance along every axis) leaves it alone while making the
    # disc look rounder. So the disc may be rounder than the scaled outline along the outline's own axes, never
    # longer and never turned: a letter "o" or "0" (one stroke width, its hole longer than its outline) or a hole
    # elongated across the ring is not a pattern.
    longer, across = disc_shape(a, b, theta, ia, ib, ith)
    if longer > P[DISC_SHAPE_TOL] + 0.3 / b:
        return _fail(res, LONGER, longer, 0.0)
    if across > P[DISC_TURN_TOL] + 0.3 / b:
        return _fail(res, TURNED, across, 0.0)
    ratio = 0.5 * (ra + rb)
    if abs(ratio - P[INNER_RATIO]) > P[RATIO_TOL]:
        return _fail(res, RATIO, ratio, 0.0)
    # printed on white: the paper around the ring is bright all round (a glyph or a hole in clutter is not, nor a
    # letter "o" between its neighbours); where the image ends, nothing is asked of it
    n_rim = r[M.RIM_N]
    if n_rim:
        if r[M.RIM_DARK] > P[MARGIN_DARK] * n_rim:
            return _fail(res, NO_MARGIN, 100 * r[M.RIM_DARK] / n_rim, 0.0)
        margin = r[M.RIM_MEDIAN]
        if margin < paper - P[MARGIN_TOL] * (paper - black):
            return _fail(res, MARGIN, margin, paper)
    q = 1.0 - abs(roundness - 1.0) / P[ROUND_TOL] - abs(ratio - P[INNER_RATIO]) / max(P[RATIO_TOL], 1e-9) * 0.5
    res[CX], res[CY], res[A], res[B], res[THETA], res[INNER] = cx, cy, a, b, theta, ratio
    res[QUALITY], res[THRESHOLD] = q if q > 0.0 else 0.0, 0.5 * (black + paper)
    su, sv = icx - cx, icy - cy  # where the disc lies against the ring: which of the two poses it is
    res[SHIFT_U], res[SHIFT_V] = su, sv
    if distorted:
        return NEEDS_POSE
    # the two-fold solution: the one whose concentric inner circle projects where the disc is comes first
    if not pattern_pose(cx, cy, a, b, theta, K, 0.5 * P[DIAMETER], ratio, su, sv, cs, ns, errs):
        return _fail(res, NO_POSE, 0.0, 0.0)
    if not (math.isfinite(cs[0, 0]) and math.isfinite(cs[0, 1]) and math.isfinite(cs[0, 2])) or cs[0, 2] <= 0:
        return _fail(res, BEHIND, 0.0, 0.0)
    return OK


@njit(cache=True)
def track_windows(gray, pts, starts, hier, first, wins, near, P, K, res_out, cs_out, ns_out, errs_out, box_out):
    """The tracked patterns' windows of one image (a pinhole camera's: no pose is left to the caller), in one call:
    window ``i`` (``wins[i]``: x0, y0, x1, y1) has its contours at ``first[i]:first[i + 1]`` of the image's
    (``pts``, ``starts`` as ``ring_candidates`` takes them, ``hier`` the windows' RETR_CCOMP hierarchies one after
    another, each indexing its own window's contours). As ``PatternDetector.detect`` does, window by window: its
    candidates (``ring_candidates``, nothing known) examined; of those that pass, not at the place of a pattern
    found in an earlier window, the one whose box corner lies nearest ``near[i]`` (x, y; the first of equal ones)
    is the window's pattern: its ``res``, pose, misfits and box written into row ``i`` of the outputs. Returns
    (n,) bools: which windows found their pattern."""
    h, w = gray.shape
    n = wins.shape[0]
    got = np.zeros(n, np.bool_)
    most = 0
    for i in range(n):
        most = max(most, first[i + 1] - first[i])
    cands = np.empty((most, 6), np.int64)
    none, no_rej = np.zeros((0, 3)), np.empty((0, 7))
    measured, res = np.empty(M.N_OUT), np.empty(N_RES)
    cs, ns, errs = np.empty((2, 3)), np.empty((2, 3)), np.empty(2)
    found = np.empty((n, 3))  # u, v, a of each pattern found so far
    nf = 0
    for i in range(n):
        c0, c1 = first[i], first[i + 1]
        if c1 == c0:
            continue
        x0, y0, x1, y1 = wins[i, 0], wins[i, 1], wins[i, 2], wins[i, 3]
        nc, _ = ring_candidates(pts, starts[c0:c1 + 1], hier[c0:c1], x0, y0, x1, y1, w, h, P, none, cands, no_rej)
        best_d = -1  # the nearest candidate's distance so far (-1: none yet)
        for j in range(nc):
            k, q, gx, gy, bw, bh = cands[j, 0], cands[j, 1], cands[j, 2], cands[j, 3], cands[j, 4], cands[j, 5]
            code = examine(gray, pts[starts[c0 + k]:starts[c0 + k + 1]], pts[starts[c0 + q]:starts[c0 + q + 1]], x0, y0,
                           gx, gy, bw, bh, P, K, False, measured, res, cs, ns, errs)
            if code != OK:
                continue
            u, v = res[CX], res[CY]
            if _near(u, v, found, nf):
                continue
            d = abs(gx - near[i, 0]) + abs(gy - near[i, 1])
            if best_d < 0 or d < best_d:
                best_d = d
                res_out[i] = res
                cs_out[i] = cs
                ns_out[i] = ns
                errs_out[i] = errs
                box_out[i, 0], box_out[i, 1], box_out[i, 2], box_out[i, 3] = gx, gy, bw, bh
        if best_d >= 0:
            found[nf, 0], found[nf, 1], found[nf, 2] = res_out[i, CX], res_out[i, CY], res_out[i, A]
            nf += 1
            got[i] = True
    return got


@njit(cache=True)
def window(x, y, bw, bh, w, h):
    """Where a tracked pattern (its last box x, y, w, h) is looked for in a w x h image: x0, y0, x1, y1."""
    m = max(bw, bh) // WINDOW_SHARE + WINDOW_PX  # how far the pattern may have moved
    return max(x - m, 0), max(y - m, 0), min(x + bw + m, w), min(y + bh + m, h)


@njit(cache=True)
def track_image(gray, tracked, thrs, P, K, words, owner, res_out, cs_out, ns_out, errs_out, box_out):
    """The tracked patterns of one image (a pinhole camera's) in one call: pattern ``i``, whose last box was
    ``tracked[i]`` (x, y, w, h), looked for in its ``window``, segmented at ``thrs[i]`` (``windows_contours``, with the
    scratch ``words`` and ``owner``), then ``track_windows``, whose outputs it writes. Returns (n,) bools: which
    windows found their pattern."""
    h, w = gray.shape
    n = tracked.shape[0]
    wins, near = np.empty((n, 4), np.int64), np.empty((n, 2), np.int64)
    for i in range(n):
        x, y = tracked[i, 0], tracked[i, 1]
        wins[i, 0], wins[i, 1], wins[i, 2], wins[i, 3] = window(x, y, tracked[i, 2], tracked[i, 3], w, h)
        near[i, 0], near[i, 1] = x, y
    pts, starts, hier, first = windows_contours(gray, wins, thrs, words, owner)
    if hier.shape[0] == 0:
        return np.zeros(n, np.bool_)
    return track_windows(gray, pts, starts, hier, first, wins, near, P, K, res_out, cs_out, ns_out, errs_out, box_out)


@njit(cache=True)
def scan_image(gray, thr, x0, y0, x1, y1, known, P, K, words, owner):
    """The patterns of window (x0, y0)-(x1, y1) of ``gray`` (a pinhole camera's) segmented at ``thr``, in one call, as
    the detector's ``_scan`` finds them: the window segmented (``windows_contours``, with the scratch ``words`` and
    ``owner``), its candidates (``ring_candidates``; none at the places of the ``known`` patterns' (u, v, a))
    examined. Returns (count, res (count, N_RES), cs, ns (count, 2, 3), errs (count, 2), boxes (count, 4)): the
    patterns in the order of their candidates."""
    h, w = gray.shape
    wins = np.empty((1, 4), np.int64)
    wins[0, 0], wins[0, 1], wins[0, 2], wins[0, 3] = x0, y0, x1, y1
    thrs = np.full(1, thr)
    pts, starts, hier, _ = windows_contours(gray, wins, thrs, words, owner)
    n = hier.shape[0]
    cands = np.empty((n, 6), np.int64)
    nc, _ = ring_candidates(pts, starts, hier, x0, y0, x1, y1, w, h, P, known, cands, np.empty((0, 7)))
    res_out, cs_out, ns_out = np.empty((nc, N_RES)), np.empty((nc, 2, 3)), np.empty((nc, 2, 3))
    errs_out, box_out = np.zeros((nc, 2)), np.empty((nc, 4), np.int64)
    measured, res = np.empty(M.N_OUT), np.empty(N_RES)
    cs, ns, errs = np.empty((2, 3)), np.empty((2, 3)), np.empty(2)
    m = 0
    for j in range(nc):
        k, q, gx, gy, bw, bh = cands[j, 0], cands[j, 1], cands[j, 2], cands[j, 3], cands[j, 4], cands[j, 5]
        code = examine(gray, pts[starts[k]:starts[k + 1]], pts[starts[q]:starts[q + 1]], x0, y0, gx, gy, bw, bh, P, K,
                       False, measured, res, cs, ns, errs)
        if code != OK:
            continue
        res_out[m], cs_out[m], ns_out[m], errs_out[m] = res, cs, ns, errs
        box_out[m, 0], box_out[m, 1], box_out[m, 2], box_out[m, 3] = gx, gy, bw, bh
        m += 1
    return m, res_out, cs_out, ns_out, errs_out, box_out


# the thresholds a camera that tracks nothing tries in turn, one a frame (WhyCon) ...
LADDER = np.array((128, 64, 192, 96, 160, 32, 224, 80, 176, 112, 144, 48, 208), np.int64)
# ... but not one on a peak of the image's histogram: that many pixels this near it (a flat background and
# its noise) would be cut into thousands of specks (a 640 x 640 frame segmented at its background's level:
# 21 515 contours, 37 ms, against 35 and 0.19 ms a few levels away); a pattern's threshold, midway between
# its black and its white, lies where only edges are
SEARCH_BAND = 3  # [grey levels] either side of the threshold
SEARCH_PEAK = 0.25  # the part of the image within the band that makes it a peak


@njit(cache=True)
def grey_range(gray):
    """The darkest and the brightest grey level of ``gray`` (uint8), as ints (``cv2.minMaxLoc``'s first two)."""
    lo, hi = np.uint8(255), np.uint8(0)
    for y in range(gray.shape[0]):
        row = gray[y]
        for x in range(row.shape[0]):
            v = row[x]
            lo = min(lo, v)
            hi = max(hi, v)
    return int(lo), int(hi)


@njit(cache=True)
def search_threshold(gray, thr_index, min_contrast):
    """While a camera tracks nothing: the next threshold of the ``LADDER`` from ``thr_index`` on that cuts the
    image's grey levels (some pixel at or below it, some above) and is not on a peak of its histogram (if all
    that cut it are, the next of those). Returns (the threshold, the ladder's index moved past the ones skipped),
    the threshold -1 when the grey levels span less than ``min_contrast`` (a pattern's black to white: a camera
    that sees only sky, a wall or a flat floor) or none cuts them: no pattern can be segmented."""
    lo, hi = grey_range(gray)
    if hi - lo < min_contrast:
        return -1.0, thr_index
    n = LADDER.shape[0]
    cuts = np.empty(n, np.bool_)
    for i in range(n):
        cuts[i] = lo <= LADDER[i] < hi
    if not cuts.any():
        return -1.0, thr_index
    cum = np.zeros(257, np.int64)
    cum[1:] = np.cumsum(M.grey_histogram(gray, 4))  # every 16th pixel
    for k in range(2 * n):  # a first round skips the histogram's peaks, a second takes the next that cuts
        i = thr_index % n
        t = LADDER[i]
        if cuts[i] and (k >= n or cum[min(t + SEARCH_BAND + 1, 256)] - cum[max(t - SEARCH_BAND, 0)]
                        <= SEARCH_PEAK * cum[256]):
            break
        thr_index += 1
    return float(LADDER[thr_index % n]), thr_index


@njit(cache=True)
def _block_sum(x, a, n):
    """numpy's pairwise sum of x[a:a + n], n <= 128: in order below 8, else eight interleaved sums added in a tree,
    then the rest in order."""
    if n < 8:
        s = 0.0
        for i in range(a, a + n):
            s += x[i]
        return s
    r = x[a:a + 8].copy()
    i = 8
    while i < n - n % 8:
        for j in range(8):
            r[j] += x[a + i + j]
        i += 8
    s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        s += x[a + i]
        i += 1
    return s


@njit(cache=True)
def mean(x):
    """``np.mean`` of a 1-D float64 array to the last bit (Numba's own adds in order). numpy sums pairwise: a run
    longer than 128 is halved (the first half a multiple of 8), each half summed, the halves added; blocks of at
    most 128 by ``_block_sum``. The halving is walked here with a stack: Numba's cached code must not recurse (a
    cached recursive function crashed when loaded again)."""
    n = x.shape[0]
    sa, sn, phase, left = np.empty(64, np.int64), np.empty(64, np.int64), np.zeros(64, np.int64), np.empty(64)
    top, ret = 0, 0.0
    sa[0], sn[0] = 0, n
    while top >= 0:
        if sn[top] <= 128:
            ret = _block_sum(x, sa[top], sn[top])
            top -= 1
            continue
        n2 = sn[top] // 2
        n2 -= n2 % 8
        if phase[top] == 0:  # the first half next
            phase[top] = 1
            sa[top + 1], sn[top + 1], phase[top + 1] = sa[top], n2, 0
            top += 1
        elif phase[top] == 1:  # the first half's sum in: the second half next
            left[top], phase[top] = ret, 2
            sa[top + 1], sn[top + 1], phase[top + 1] = sa[top] + n2, sn[top] - n2, 0
            top += 1
        else:
            ret = left[top] + ret
            top -= 1
    return ret / n


@njit(cache=True)
def camera_frame(gray, boxes, thrs, frames, thr_index, threshold, full_every, max_patterns, P, K, words, owner):
    """One frame of a pinhole camera's ``PatternDetector`` in one call, as its loop (``_detect_each``) takes it.
    The tracked patterns (last boxes ``boxes`` (n, 4), thresholds ``thrs``) looked for in their windows
    (``track_image``); the whole image scanned (``scan_image``, not measuring the places of those found) when
    nothing is tracked, when a tracked pattern is lost, or every ``full_every``-th frame: at the last frame's
    mean ``threshold`` when something was tracked, else at the next of the ladder (``search_threshold``: the
    ladder moves on when the scan finds nothing); the patterns found by the scan at the place of a tracked
    one dropped. Returns (res (k, N_RES), cs, ns (k, 2, 3), errs (k, 2), boxes (k, 4): the k patterns, the tracked
    first, at most ``max_patterns``; their thresholds (k,) (the next frame's ``thrs``); frames + 1; the ladder's
    index; the mean threshold (``threshold`` when none); the scan's threshold, -1 when there was none)."""
    h, w = gray.shape
    n = boxes.shape[0]
    res, cs, ns = np.empty((n, N_RES)), np.empty((n, 2, 3)), np.empty((n, 2, 3))
    errs, bx = np.zeros((n, 2)), np.empty((n, 4), np.int64)  # (zeros: every row's difference is taken)
    got = track_image(gray, boxes, thrs, P, K, words, owner, res, cs, ns, errs, bx) if n else np.zeros(0, np.bool_)
    rows = np.flatnonzero(got)
    nf = rows.shape[0]
    found = np.empty((nf, 3))  # u, v, a of the tracked patterns found
    for j in range(nf):
        found[j, 0], found[j, 1], found[j, 2] = res[rows[j], CX], res[rows[j], CY], res[rows[j], A]
    frames += 1
    scan_thr = -1.0
    m = 0
    keep = np.zeros(0, np.int64)
    sres, scs, sns = np.empty((0, N_RES)), np.empty((0, 2, 3)), np.empty((0, 2, 3))
    serrs, sbx = np.zeros((0, 2)), np.empty((0, 4), np.int64)
    if n == 0 or nf < n or frames % max(full_every, 1) == 0:
        if n:
            thr = threshold
        else:
            thr, thr_index = search_threshold(gray, thr_index, P[MIN_CONTRAST])
        if thr >= 0.0:
            scan_thr = thr
            ms, sres, scs, sns, serrs, sbx = scan_image(gray, thr, 0, 0, w, h, found, P, K, words, owner)
            keep = np.empty(ms, np.int64)
            for j in range(ms):
                if not _near(sres[j, CX], sres[j, CY], found, nf):
                    keep[m] = j
                    m += 1
            if m == 0 and nf == 0:
                thr_index += 1  # WhyCon: nothing found, try another threshold next time
    k = min(nf + m, max_patterns)
    o_res, o_cs, o_ns = np.empty((k, N_RES)), np.empty((k, 2, 3)), np.empty((k, 2, 3))
    o_errs, o_bx, o_thrs = np.empty((k, 2)), np.empty((k, 4), np.int64), np.empty(k)
    for j in range(k):
        if j < nf:
            r, src_res, src_cs, src_ns, src_errs, src_bx = rows[j], res, cs, ns, errs, bx
        else:
            r, src_res, src_cs, src_ns, src_errs, src_bx = keep[j - nf], sres, scs, sns, serrs, sbx
        o_res[j], o_cs[j], o_ns[j], o_errs[j], o_bx[j] = src_res[r], src_cs[r], src_ns[r], src_errs[r], src_bx[r]
        o_thrs[j] = src_res[r, THRESHOLD]
    if k:
        threshold = mean(o_thrs)
    return o_res, o_cs, o_ns, o_errs, o_bx, o_thrs, frames, thr_index, threshold, scan_thr


# a photograph's candidates (``still_candidates``), one row each: threshold, outer contour [o0, o1), disc [d0, d1)
# (rows of the points), box
(S_THR, S_O0, S_O1, S_D0, S_D1, S_GX, S_GY, S_BW, S_BH) = range(9)


@njit(cache=True, nogil=True)  # a photograph's thresholds are segmented side by side, in threads
def still_candidates(gray, thr, P, words, owner):
    """The whole of ``gray`` segmented at ``thr`` and its regions tested (``ring_candidates``, nothing known): (pts
    (N, 2) of every contour, the candidates (k, 9): ``thr``, their outer contour's and disc's rows of ``pts`` and
    their box, by the ``S_*`` columns)."""
    h, w = gray.shape
    wins = np.empty((1, 4), np.int64)
    wins[0, 0], wins[0, 1], wins[0, 2], wins[0, 3] = 0, 0, w, h
    pts, starts, hier, _ = windows_contours(gray, wins, np.full(1, thr), words, owner)
    n = hier.shape[0]
    cands = np.empty((n, 6), np.int64)
    nc, _ = ring_candidates(pts, starts, hier, 0, 0, w, h, w, h, P, np.zeros((0, 3)), cands, np.empty((0, 7)))
    out = np.empty((nc, 9), np.int64)
    for j in range(nc):
        k, q = cands[j, 0], cands[j, 1]
        out[j, S_THR], out[j, S_O0], out[j, S_O1], out[j, S_D0], out[j, S_D1] = int(thr), starts[k], starts[k + 1], starts[q], starts[q + 1]
        out[j, S_GX], out[j, S_GY], out[j, S_BW], out[j, S_BH] = cands[j, 2], cands[j, 3], cands[j, 4], cands[j, 5]
    return pts, out


@njit(cache=True)
def places(boxes):
    """A photograph's candidates (boxes (n, 4): x, y, w, h, in the order made) grouped by place: each joins the first
    group (in the order they were made) whose first member's box centre lies nearer than max(2, 0.3 r) px to its own
    along both axes (r: half its box's larger side), else it starts one. Returns (each candidate's group, the
    number of groups)."""
    n = boxes.shape[0]
    group = np.empty(n, np.int64)
    fu, fv = np.empty(n), np.empty(n)  # each group's first member's centre
    ng = 0
    for i in range(n):
        bw, bh = boxes[i, 2], boxes[i, 3]
        u, v = boxes[i, 0] + 0.5 * bw, boxes[i, 1] + 0.5 * bh
        tol = max(2.0, 0.3 * (0.5 * max(bw, bh)))
        g = -1
        for k in range(ng):
            if abs(fu[k] - u) < tol and abs(fv[k] - v) < tol:
                g = k
                break
        if g < 0:
            g = ng
            fu[g], fv[g] = u, v
            ng += 1
        group[i] = g
    return group, ng


@njit(cache=True, nogil=True)
def _examine_row(gray, pts, table, r, P, K, measured, res, cs, ns, errs):
    """``examine`` of the photograph's candidate ``table[r]`` (``still_candidates``' row, its contours in ``pts``)."""
    return examine(gray, pts[table[r, S_O0]:table[r, S_O1]], pts[table[r, S_D0]:table[r, S_D1]], 0, 0, table[r, S_GX],
                   table[r, S_GY], table[r, S_BW], table[r, S_BH], P, K, False, measured, res, cs, ns, errs)


@njit(cache=True, nogil=True)  # a photograph's places are measured side by side, in threads
def still_measure(gray, pts, table, members, first, part, parts, P, K, res_out, cs_out, ns_out, errs_out, pick):
    """The places ``part``, ``part + parts``, ... of a photograph measured through a pinhole camera, as the detector's
    loop (``PatternDetector._measure_once``) measures one: place ``g``'s candidates are the rows ``members[first[g]:
    first[g + 1]]`` of ``table`` (``still_candidates``' rows of every threshold, their contours in ``pts``), in the
    order made. Each is measured (``examine``) in the order of its threshold's distance from the middle of the
    place's first and last one (the first of equal ones first) until one passes; then the candidate whose threshold
    lies nearest that pattern's own (its black and white's midpoint: the first of equal ones), unless its threshold
    was tried, is measured too, and kept if its threshold lies nearer its own midpoint. Writes place ``g``'s
    pattern into row ``g`` of the outputs and the table row it came from into ``pick[g]`` (-1: none)."""
    measured, res = np.empty(M.N_OUT), np.empty(N_RES)
    cs, ns, errs = np.empty((2, 3)), np.empty((2, 3)), np.empty(2)
    ng = first.shape[0] - 1
    for g in range(part, ng, parts):
        rows = members[first[g]:first[g + 1]]
        m = rows.shape[0]
        thr = np.empty(m)
        for j in range(m):
            thr[j] = float(table[rows[j], S_THR])
        mid = 0.5 * (thr[0] + thr[m - 1])
        order = np.argsort(np.abs(thr - mid), kind="mergesort")
        tried = np.empty(m)
        nt = 0
        pick[g] = -1
        got_thr = 0.0
        for j in order:
            r = rows[j]
            tried[nt] = thr[j]
            nt += 1
            code = _examine_row(gray, pts, table, r, P, K, measured, res, cs, ns, errs)
            if code == OK:
                res_out[g], cs_out[g], ns_out[g], errs_out[g] = res, cs, ns, errs
                pick[g], got_thr = r, thr[j]
                break
        if pick[g] < 0:
            continue
        own = res_out[g, THRESHOLD]
        near = 0
        for j in range(1, m):
            if abs(thr[j] - own) < abs(thr[near] - own):
                near = j
        if (tried[:nt] == thr[near]).any():
            continue
        r = rows[near]
        code = _examine_row(gray, pts, table, r, P, K, measured, res, cs, ns, errs)
        if code == OK and abs(thr[near] - res[THRESHOLD]) < abs(got_thr - own):
            res_out[g], cs_out[g], ns_out[g], errs_out[g] = res, cs, ns, errs
            pick[g] = r


@njit(cache=True)
def distinct(res, pick):
    """The places (rows of ``still_measure``'s outputs, in order) whose pattern is not at the place of an earlier
    one kept: within max(2, 0.3 a) px of its centre along both axes."""
    n = pick.shape[0]
    kept = np.empty(n, np.int64)
    found = np.empty((n, 3))
    m = 0
    for g in range(n):
        if pick[g] < 0 or _near(res[g, CX], res[g, CY], found, m):
            continue
        found[m, 0], found[m, 1], found[m, 2] = res[g, CX], res[g, CY], res[g, A]
        kept[m] = g
        m += 1
    return kept[:m]

def warm_up() -> None:
    """Compile the segmentation, the tests (and the measurement they call) for the detector's argument types: a ring
    drawn on a small image, segmented as the detector segments, read-only as the detector hands over every image
    (``contours.read_only``)."""
    from mavswarm.perception import contours

    g = np.full((64, 64), 220, np.uint8)
    yy, xx = np.mgrid[:64, :64]
    r2 = (xx - 32) ** 2 + (yy - 32) ** 2
    g[(r2 <= 400) & (r2 > 64)] = 20
    g.setflags(write=False)
    P = np.array([0.2, 0.41, 10.0, 0.12, 0.2, 0.4, 0.035, 0.12, 0.1, 0.35, 30.0, 0.15, 0.4, 0.08, 0.12, 0.0])
    K = np.array([[32.0, 0.0, 32.0], [0.0, 32.0, 32.0], [0.0, 0.0, 1.0]])
    pts, starts, hier = contours.find_contours(g, 120.0)
    n = len(hier)
    cands, rej = np.empty((n, 6), np.int64), np.empty((n, 7))
    nc, _ = ring_candidates(pts, starts, hier, 0, 0, 64, 64, 64, 64, P, np.zeros((0, 3)), cands, rej)
    M.warm_up()  # (after the segmentation: a cold start compiles the measurement beside it, in another process)
    for k, j, gx, gy, bw, bh in cands[:nc].tolist():
        examine(g, pts[starts[k]:starts[k + 1]], pts[starts[j]:starts[j + 1]], 0, 0, gx, gy, bw, bh, P, K, False,
                np.empty(M.N_OUT), np.empty(N_RES), np.empty((2, 3)), np.empty((2, 3)), np.empty(2))
    # a frame through a pinhole camera: the windows' tracking and the scan are compiled as what this one call calls
    for boxes, thrs in ((np.empty((0, 4), np.int64), np.empty(0)), (np.array([[12, 12, 41, 41]]), np.array([120.0]))):
        camera_frame(g, boxes, thrs, 0, 0, 128.0, 3, 64, P, K, *contours.scratch(64, 64))
