"""The detector's measurement of one candidate pattern on the grey levels, compiled: one pass over the small
window around the region instead of ~30 OpenCV and numpy calls (each a few microseconds of call overhead on
a window of a few hundred pixels: 0.4 ms a pattern, the most of an image-mode agent's frame).

The masks ``perception.detector`` describes - the region filled (its outer contour's polygon), the white disc
(the largest hole's polygon without the contour's own pixels, which are ring), both eroded by 3 x 3 and dilated
by 5 x 5, the white margin (OpenCV's ``DIST_L2`` 3 x 3 chamfer distance from the region) - are held as one run
of pixels a row: a contour polygon's row is the span between its leftmost and rightmost point on that row
(exact for a region whose rows are each one run, as a pattern's are; anything else is the rows' hull, and
the outline test rejects it). Erosion is then the rows' intersection, dilation their hull, and the chamfer
distance of a pixel the shortest 3 x 3 path to the nearest run: all per row, not per pixel; only the means
and the moments touch each pixel once. The tests on the figures, each with the code of its reason, are
``perception.checks``.
"""

from __future__ import annotations

import math

import numpy as np

from mavswarm.jit import njit

# what ``measure_region`` writes into its ``out`` (18,) array
BLACK, PAPER = 0, 1  # NaN when the ring's or the disc's core is empty
OUTER = 2  # cx, cy, a, b, theta, roundness of the outer disc (image pixels; NaN when no ellipse)
INNER = 8  # the same for the white disc
OUTLINE_DEV = 14  # the outline's largest relative departure from the outer ellipse
RIM_N, RIM_DARK, RIM_MEDIAN = 15, 16, 17  # the margin's pixels, how many of them are dark, their median grey
N_OUT = 18

HV, DIAG = 62587, 89738  # OpenCV's DIST_L2 3 x 3 steps, 0.955 and 1.3693, in its 16-bit fixed point
_NONE = 1 << 30  # an empty row's first pixel (its last: -_NONE)


@njit(cache=True)
def moment_ellipse(m00, m10, m01, mu20, mu11, mu02, blur_px):
    """(cx, cy, a, b, theta, roundness) of a weight's moments: the uniform ellipse with those moments (semi-axes
    a >= b, theta the major axis' direction [rad]) and the weight's area over that ellipse's; all NaN when
    there is none. A Gaussian blur of sigma ``blur_px`` adds sigma^2 to the covariance: it is subtracted."""
    nan = math.nan
    if not m00 > 0.0:
        return nan, nan, nan, nan, nan, nan
    sxx, syy, sxy = mu20 / m00 - blur_px * blur_px, mu02 / m00 - blur_px * blur_px, mu11 / m00
    mean, dev = 0.5 * (sxx + syy), math.hypot(0.5 * (sxx - syy), sxy)
    lo, hi = mean - dev, mean + dev
    if not lo > 0.0:
        return nan, nan, nan, nan, nan, nan
    a, b = 2.0 * math.sqrt(hi), 2.0 * math.sqrt(lo)
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    return m10 / m00, m01 / m00, a, b, theta, m00 / (math.pi * a * b)


@njit(cache=True)
def contour_stats(pts):
    """What the region tests take of a closed contour ``pts`` (N, 2) int32 (``cv2.findContours``' points), in one
    pass: its bounding box (x, y, w, h) as ``cv2.boundingRect``, its area as ``cv2.contourArea`` (the polygon's,
    unsigned), its perimeter as ``cv2.arcLength(closed)`` (each edge's length in single precision, as OpenCV sums
    them) and the polygon's moments m00, m10, m01, mu20, mu11, mu02 as ``cv2.moments`` (Green's theorem over the
    edges, the orientation taken out)."""
    n = pts.shape[0]
    x_lo = x_hi = pts[0, 0]
    y_lo = y_hi = pts[0, 1]
    a = cx = cy = sxx = sxy = syy = 0.0
    perim = 0.0
    xp, yp = float(pts[n - 1, 0]), float(pts[n - 1, 1])
    for i in range(n):
        xi, yi = pts[i, 0], pts[i, 1]
        x_lo, x_hi, y_lo, y_hi = min(x_lo, xi), max(x_hi, xi), min(y_lo, yi), max(y_hi, yi)
        x, y = float(xi), float(yi)
        d = xp * y - x * yp
        a += d
        cx += (xp + x) * d
        cy += (yp + y) * d
        sxx += (xp * xp + xp * x + x * x) * d
        syy += (yp * yp + yp * y + y * y) * d
        sxy += (xp * y + 2.0 * xp * yp + 2.0 * x * y + x * yp) * d
        perim += float(np.sqrt(np.float32((x - xp) * (x - xp) + (y - yp) * (y - yp))))
        xp, yp = x, y
    if a < 0:
        a, cx, cy, sxx, syy, sxy = -a, -cx, -cy, -sxx, -syy, -sxy
    m00, m10, m01 = 0.5 * a, cx / 6.0, cy / 6.0
    m20, m02, m11 = sxx / 12.0, syy / 12.0, sxy / 24.0
    if m00 > 0:
        mx, my = m10 / m00, m01 / m00
        mu20, mu11, mu02 = m20 - mx * m10, m11 - mx * m01, m02 - my * m01
    else:
        m00 = m10 = m01 = mu20 = mu11 = mu02 = 0.0
    return (x_lo, y_lo, x_hi - x_lo + 1, y_hi - y_lo + 1, 0.5 * a, perim, m00, m10, m01, mu20, mu11, mu02)


@njit(cache=True)
def grey_histogram(gray, step):
    """The 256 grey levels' counts over every ``step``-th pixel of every ``step``-th row of ``gray`` (uint8)."""
    hist = np.zeros((4, 256), np.int64)  # four interleaved counts: a run of equal levels is no chain of waits
    w = gray.shape[1]
    for y in range(0, gray.shape[0], step):
        row = gray[y]
        x = 0
        while x + 3 * step < w:
            hist[0, row[x]] += 1
            hist[1, row[x + step]] += 1
            hist[2, row[x + 2 * step]] += 1
            hist[3, row[x + 3 * step]] += 1
            x += 4 * step
        while x < w:
            hist[0, row[x]] += 1
            x += step
    return hist[0] + hist[1] + hist[2] + hist[3]


@njit(cache=True)
def _runs(pts, x0, y0, lo, hi):
    """Each window row's span [lo, hi] of a contour's points ``pts`` (N, 2) (image pixels); empty rows lo > hi."""
    lo[:] = _NONE
    hi[:] = -_NONE
    for j in range(pts.shape[0]):
        x, y = pts[j, 0] - x0, pts[j, 1] - y0
        lo[y] = min(lo[y], x)
        hi[y] = max(hi[y], x)


@njit(cache=True)
def _erode(lo, hi, W, olo, ohi):
    """3 x 3 erosion of the rows' runs (beyond the window counts as set, OpenCV's default)."""
    H = lo.size
    for y in range(H):
        a, b = -_NONE, _NONE
        for yy in range(max(y - 1, 0), min(y + 2, H)):
            if lo[yy] > hi[yy]:
                a, b = _NONE, -_NONE
                break
            a = max(a, lo[yy] + 1 if lo[yy] > 0 else 0)
            b = min(b, hi[yy] - 1 if hi[yy] < W - 1 else W - 1)
        olo[y], ohi[y] = a, b


@njit(cache=True)
def _dilate(lo, hi, W, olo, ohi):
    """5 x 5 dilation of the rows' runs, within the window (the runs of neighbouring rows overlap)."""
    H = lo.size
    for y in range(H):
        a, b = _NONE, -_NONE
        for yy in range(max(y - 2, 0), min(y + 3, H)):
            if lo[yy] <= hi[yy]:
                a = min(a, lo[yy] - 2)
                b = max(b, hi[yy] + 2)
        olo[y], ohi[y] = max(a, 0), min(b, W - 1)


@njit(cache=True)
def chamfer_reach(limit, rows):
    """For each row offset dy < ``rows``: how far along a row (dx) a pixel may lie from a run's end and still be
    at most ``limit`` (fixed point) from it along OpenCV's ``DIST_L2`` 3 x 3 chamfer - the cheapest path of row
    or column steps (``HV``) and diagonal ones (``DIAG``), min(dx, dy) of them diagonal; -1 when none is."""
    r = np.full(rows, -1, np.int64)
    for dy in range(rows):
        dx = 0
        while min(dx, dy) * DIAG + abs(dx - dy) * HV <= limit:
            r[dy] = dx
            dx += 1
    return r


@njit(cache=True)
def _within(lo, hi, y, reach):
    """The span of row ``y``'s pixels within a chamfer distance of the rows' runs (``reach`` from
    ``chamfer_reach``): the hull of every run widened by its row's reach (the runs of neighbouring rows overlap)."""
    a, b = _NONE, -_NONE
    for yy in range(max(y - reach.size + 1, 0), min(y + reach.size, lo.size)):
        r = reach[abs(yy - y)]
        if r >= 0 and lo[yy] <= hi[yy]:
            a, b = min(a, lo[yy] - r), max(b, hi[yy] + r)
    return a, b


@njit(cache=True)
def _tally(row, a, b, mid, hist):
    """Count ``row[a:b + 1]``'s grey levels into ``hist`` (4, 256): four interleaved counts, so that a run of equal
    levels (white paper) is no chain of waits on one counter; returns how many lie below ``mid``."""
    dark = 0
    x = a
    while x + 3 <= b:
        v0, v1, v2, v3 = row[x], row[x + 1], row[x + 2], row[x + 3]
        hist[0, v0] += 1
        hist[1, v1] += 1
        hist[2, v2] += 1
        hist[3, v3] += 1
        dark += (v0 < mid) + (v1 < mid) + (v2 < mid) + (v3 < mid)
        x += 4
    while x <= b:
        v = row[x]
        hist[0, v] += 1
        dark += v < mid
        x += 1
    return dark


@njit(cache=True)
def _grey(row, a, b):
    """The sum of ``row[a:b + 1]``'s grey levels (an integer: exact, whatever the order)."""
    s = 0
    seg = row[max(a, 0):b + 1]  # indexed from 0: no negative-index test a pixel, and the loop vectorizes
    for i in range(seg.size):
        s += np.int64(seg[i])
    return s


@njit(cache=True)
def _add_row(m, s0, s1, s2, y):
    """Add one window row's weight sums (of w, w x, w x^2 along row ``y``) to raw moments ``m`` (m00, m10, m01,
    m20, m11, m02)."""
    m[0] += s0
    m[1] += s1
    m[2] += s0 * y
    m[3] += s2
    m[4] += s1 * y
    m[5] += s0 * y * y


@njit(cache=True)
def _put_ellipse(out, base, m, x0, y0, blur_px):
    """``moment_ellipse`` of raw moments ``m`` (m00, m10, m01, m20, m11, m02; window pixels) into
    ``out[base:base + 6]``, its centre in the image's."""
    m00, m10, m01, m20, m11, m02 = m[0], m[1], m[2], m[3], m[4], m[5]
    if m00 > 0.0:
        cx, cy = m10 / m00, m01 / m00
        el = moment_ellipse(m00, m10, m01, m20 - cx * m10, m11 - cx * m01, m02 - cy * m01, blur_px)
        out[base], out[base + 1] = el[0] + x0, el[1] + y0
        for j in range(2, 6):
            out[base + j] = el[j]


@njit(cache=True)
def measure_region(gray, x0, y0, x1, y1, outline, hole, ox, oy, margin, blur_px, min_contrast, out):  # noqa: C901 - one pass, in the detector's order
    """Measure a segmented region of ``gray`` (H, W) uint8 within the window x0 <= x < x1, y0 <= y < y1 (image
    pixels: the region and a few pixels around it): ``outline`` (N, 2) its outer contour, ``hole`` (M, 2) its
    white disc's contour (pixels of an image window at (``ox``, ``oy``) of ``gray``); ``margin`` [px] the width
    of white paper looked at around the ring.
    Writes the figures into ``out`` (``N_OUT``,), NaN where there is none (see the indices above).

    The means add integers (exact in any order); the moments add floats, in the order that gives the figures
    their last bits."""
    out[:] = math.nan
    H, W = y1 - y0, x1 - x0  # each window row is taken as a contiguous slice of one image row (its loops vectorize)
    runs = np.empty((12, H), np.int64)
    flo, fhi, hlo, hhi, dlo, dhi, ilo, ihi, nlo, nhi, clo, chi = (runs[0], runs[1], runs[2], runs[3], runs[4],
                                                                  runs[5], runs[6], runs[7], runs[8], runs[9],
                                                                  runs[10], runs[11])
    _runs(outline, x0 - ox, y0 - oy, flo, fhi)  # the region filled
    _runs(hole, x0 - ox, y0 - oy, hlo, hhi)
    on = np.zeros((H, W), np.uint8)  # the disc: inside its contour, short of the contour's own (ring) pixels
    for j in range(hole.shape[0]):
        on[hole[j, 1] + oy - y0, hole[j, 0] + ox - x0] = 1
    for y in range(H):
        a, b = hlo[y], hhi[y]
        while a <= b and on[y, a]:
            a += 1
        while b >= a and on[y, b]:
            b -= 1
        dlo[y], dhi[y] = a, b
    _erode(flo, fhi, W, ilo, ihi)  # inside: the region short of its rim
    _dilate(flo, fhi, W, nlo, nhi)  # near: the pattern and 2 px around it
    _erode(dlo, dhi, W, clo, chi)  # the disc's core
    dn = np.empty((2, H), np.int64)  # the disc and up to 2 px of ring around it, short of the rim
    _dilate(dlo, dhi, W, dn[0], dn[1])
    s_black = n_black = s_paper = n_paper = 0
    for y in range(H):
        a, b = max(dn[0, y], ilo[y]), min(dn[1, y], ihi[y])
        row = gray[y0 + y, x0:x1]
        if a <= b:  # the ring's core: inside, off the disc's neighbourhood
            dn[0, y], dn[1, y] = a, b
            s_black += _grey(row, ilo[y], a - 1) + _grey(row, b + 1, ihi[y])
            n_black += max(a - ilo[y], 0) + max(ihi[y] - b, 0)
        else:
            dn[0, y], dn[1, y] = _NONE, -_NONE
            s_black += _grey(row, ilo[y], ihi[y])
            n_black += max(ihi[y] - ilo[y] + 1, 0)
        s_paper += _grey(row, clo[y], chi[y])
        n_paper += max(chi[y] - clo[y] + 1, 0)
    if n_black == 0 or n_paper == 0:
        return
    black, paper = s_black / n_black, s_paper / n_paper
    out[BLACK], out[PAPER] = black, paper
    if not paper - black >= min_contrast:
        return
    # each pixel's darkness, linear and unclipped: the outer disc is the ring's darkness (near) plus the disc's
    # brightness (its neighbourhood, where the two add up to 1)
    k = 1.0 / (paper - black)
    mo, mi = np.zeros(6), np.zeros(6)  # the outer disc's raw moments, the disc's
    for y in range(H):
        a, b = dn[0, y], dn[1, y]
        row = gray[y0 + y, x0:x1]
        s0 = s1 = s2 = t0 = t1 = t2 = 0.0
        for x in range(nlo[y], nhi[y] + 1):
            d = (paper - row[x]) * k
            if a <= x <= b:
                e = 1.0 - d
                t0 += e
                t1 += e * x
                t2 += e * x * x
                d = 1.0
            s0 += d
            s1 += d * x
            s2 += d * x * x
        _add_row(mo, s0, s1, s2, y)
        _add_row(mi, t0, t1, t2, y)
    _put_ellipse(out, OUTER, mo, x0, y0, blur_px)
    _put_ellipse(out, INNER, mi, x0, y0, blur_px)
    ea, eb = out[OUTER + 2], out[OUTER + 3]
    if ea == ea:  # the outline's shape against the ellipse's (every second point)
        ct, st = math.cos(out[OUTER + 4]), math.sin(out[OUTER + 4])
        n = (outline.shape[0] + 1) // 2
        rr = np.empty(n)
        for j in range(n):
            qx, qy = outline[2 * j, 0] + ox - out[OUTER], outline[2 * j, 1] + oy - out[OUTER + 1]
            rr[j] = math.hypot((qx * ct + qy * st) / ea, (-qx * st + qy * ct) / eb)
        s = np.sort(rr)
        med = s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])
        dev = 0.0
        for j in range(n):
            dev = max(dev, abs(rr[j] / med - 1.0))
        out[OUTLINE_DEV] = dev
    # the paper around the ring: more than 1.5 px and at most ``margin`` from it
    hist4 = np.zeros((4, 256), np.int64)  # the margin's grey levels
    mid = 0.5 * (black + paper)
    rows = int(margin / 0.955) + 2
    far, near15 = chamfer_reach(int(margin * 65536), rows), chamfer_reach(98304, rows)  # m px, 1.5 px
    far, near15 = far[:(far >= 0).sum()], near15[:(near15 >= 0).sum()]  # the rows within reach (the rest none)
    n_dark = 0
    for y in range(H):
        a, b = _within(flo, fhi, y, far)
        c, d = _within(flo, fhi, y, near15)
        a, b = max(a, 0), min(b, W - 1)
        row = gray[y0 + y, x0:x1]
        if c > d:
            n_dark += _tally(row, a, b, mid, hist4)
        else:
            n_dark += _tally(row, a, min(c - 1, b), mid, hist4) + _tally(row, max(d + 1, a), b, mid, hist4)
    hist = hist4[0] + hist4[1] + hist4[2] + hist4[3]
    n_rim = hist.sum()
    out[RIM_N], out[RIM_DARK] = n_rim, n_dark
    if n_rim:
        lo_rank, hi_rank = (n_rim - 1) // 2, n_rim // 2  # the middle one or two of the sorted values
        c, lo_v, hi_v = 0, -1, -1
        for v in range(256):
            c += hist[v]
            if lo_v < 0 and c > lo_rank:
                lo_v = v
            if c > hi_rank:
                hi_v = v
                break
        out[RIM_MEDIAN] = 0.5 * (lo_v + hi_v)


def warm_up() -> None:
    """Compile ``measure_region`` and ``grey_histogram`` for the detector's argument types (a ring drawn on a
    small image, read-only as the detector hands over every image: loaded in the process that warms up, a forked
    agent shares them instead of loading its own copy at its first image)."""
    g = np.full((24, 24), 200, np.uint8)
    yy, xx = np.mgrid[:24, :24]
    r2 = (xx - 12) ** 2 + (yy - 12) ** 2
    g[(r2 <= 64) & (r2 > 9)] = 20
    ring = np.ascontiguousarray(np.argwhere((r2 <= 64) & (r2 > 49))[:, ::-1], np.int32)
    disc = np.ascontiguousarray(np.argwhere((r2 <= 16) & (r2 > 9))[:, ::-1], np.int32)
    g.setflags(write=False)  # the detector hands every image over read-only (contours.read_only)
    measure_region(g, 0, 0, 24, 24, ring, disc, 0, 0, 2.0, 0.0, 30.0, np.empty(N_OUT))
    grey_histogram(g, 4)
    contour_stats(ring)
