"""The simulated cameras of image mode: what one camera of the rig sees, as a mono8 image.

A MAV is a cube of side ``body_side`` with one pattern panel on each face: a white square with the black
ring and white disc (outer diameter D, inner ratio) at its centre, oriented as the MAV is. An obstacle is a
grey sphere. Everything is projected with the camera model (pinhole, OpenCV's distortion), drawn far to
near (painter's algorithm: nearer bodies and obstacles occlude farther ones), each object anti-aliased by
sampling it at S x S points a pixel (S = 1-4 by its size in pixels) and taking their mean (``draw_object``),
so edges land with sub-pixel accuracy. Then the image's look: Gaussian blur, exposure, and pixel noise drawn from a bank
made once from the seed (so lockstep runs stay deterministic and noise costs an addition, not a draw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from mavswarm.camera import CameraModel
from mavswarm.jit import njit

NEAR = 0.05  # [m] nothing nearer to the camera than this is drawn
EMPTY_BANK = 8  # background-and-noise images an empty camera shows one of
_SUB = 8  # fillPoly's fractional bits


@dataclass(frozen=True)
class Look:
    """Image formation: radiances in [0, 1] times ``exposure``, then 8 bits."""

    background: float = 0.62
    white: float = 0.92
    black: float = 0.06
    obstacle: float = 0.35
    exposure: float = 1.0
    blur_px: float = 0.6  # [px] sigma of the Gaussian blur (optics, motion); 0: none
    noise_px: float = 2.0  # [grey levels] sigma of the pixel noise; 0: none


@dataclass(frozen=True)
class Panels:
    """Square white panels with a pattern at each centre (one object: a MAV, or one printed sheet), world
    frame. Panel k's printed side faces ``normal[k]`` = e1[k] x e2[k]."""

    centre: np.ndarray  # (P, 3) [m]
    e1: np.ndarray  # (P, 3) unit, in the panel's plane
    e2: np.ndarray  # (P, 3) unit, in the plane
    normal: np.ndarray  # (P, 3) unit
    half: float  # [m] half the panel's side
    radius: float  # [m] outer radius of the ring
    inner_ratio: float  # white disc diameter / ring diameter

    @classmethod
    def sheet(cls, centre, e1, e2, half: float, radius: float, inner_ratio: float) -> Panels:
        e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
        return cls(np.asarray(centre, float)[None], e1[None], e2[None], np.cross(e1, e2)[None], half, radius, inner_ratio)


_FACE = np.array([0, 0, 1, 1, 2, 2])  # the body axis each face's normal lies along, and its sign
_FACE_SIGN = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])[:, None]


def body_panels(x: np.ndarray, R: np.ndarray, side: float, diameter: float, inner_ratio: float) -> Panels:
    """The six panels of a MAV at ``x`` with attitude ``R`` (body -> world): one on each face of its cube.
    Face (k, s) has normal s R[:, k], e1 = R[:, k+1], e2 = normal x e1 = s R[:, k+2] (indices mod 3)."""
    s = bodies_scene(x[None], R[None], side, diameter, inner_ratio)
    return Panels(s.centre, s.e1, s.e2, s.normal, 0.5 * side, 0.5 * diameter, inner_ratio)


@dataclass(frozen=True)
class Scene:
    """Objects' panels in flat arrays (world frame), as the compiled projection takes them: object k's panels
    are rows ``first[k]:first[k + 1]``, their square's half side, ring radius and disc radius ``base[k]``."""

    centre: np.ndarray  # (T, 3) [m]
    e1: np.ndarray  # (T, 3)
    e2: np.ndarray  # (T, 3)
    normal: np.ndarray  # (T, 3)
    first: np.ndarray  # (O + 1,) int64
    base: np.ndarray  # (O, 3) [m]

    @classmethod
    def of(cls, objects: list[Panels]) -> Scene:
        counts = [o.centre.shape[0] for o in objects]
        cat = (lambda name: np.ascontiguousarray(np.concatenate([getattr(o, name) for o in objects]), float)) if objects \
            else (lambda name: np.zeros((0, 3)))
        return cls(cat("centre"), cat("e1"), cat("e2"), cat("normal"), np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                   np.array([[o.half, o.radius, o.radius * o.inner_ratio] for o in objects], float).reshape(-1, 3))


def bodies_scene(x: np.ndarray, R: np.ndarray, side: float, diameter: float, inner_ratio: float) -> Scene:
    """The panels of MAVs at ``x`` (M, 3) with attitudes ``R`` (M, 3, 3) (``body_panels``), one object each."""
    m = x.shape[0]
    n = _FACE_SIGN * R[:, :, _FACE].transpose(0, 2, 1)  # (M, 6, 3)
    c = x[:, None, :] + 0.5 * side * n
    e1 = R[:, :, (_FACE + 1) % 3].transpose(0, 2, 1)
    e2 = _FACE_SIGN * R[:, :, (_FACE + 2) % 3].transpose(0, 2, 1)
    flat = lambda a: np.ascontiguousarray(a.reshape(-1, 3))  # noqa: E731
    return Scene(flat(c), flat(e1), flat(e2), flat(n), np.arange(0, 6 * m + 1, 6, dtype=np.int64),
                 np.tile([0.5 * side, 0.5 * diameter, 0.5 * diameter * inner_ratio], (m, 1)))


def _circle(n: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.cos(t), np.sin(t)


_C96 = _circle(96)
_C64 = _circle(64)
_SQ = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float)
_SQ_EDGES = np.concatenate([_SQ[k] + np.linspace(0, 1, 8, endpoint=False)[:, None] * (_SQ[(k + 1) % 4] - _SQ[k])
                            for k in range(4)])  # 32 points on the square's outline (edges curve with distortion)
# a panel's outlines in its plane, unit size: the square (half side 1), the ring's rim, the disc's rim
_UNIT = np.concatenate([_SQ_EDGES, np.column_stack(_C96), np.column_stack(_C64)])
_SIZES = (_SQ_EDGES.shape[0], _C96[0].size, _C64[0].size)
_SEG = np.repeat(np.arange(3), _SIZES)  # which outline each of _UNIT's points belongs to


@njit(cache=True)
def scene_outlines(centre, e1, e2, normal, first, base, sel, R, x_cam, K, dist, distorted, uv, info):
    """The image outlines of the objects ``sel`` of a ``Scene`` (its arrays) seen by a camera at ``x_cam`` whose
    frame is ``R`` (rows: its axes in the world): of each object the panels whose printed side faces the camera,
    when nothing of it is nearer than the near plane; into ``uv`` (rows: panels; each the square's, rim's and
    disc's points of ``_UNIT`` [px], through ``CameraModel.project``'s model and arithmetic) and ``info`` (one row
    an object drawn, in the order of ``sel``: its first row in ``uv``, its number of rows, the supersampling S
    its size in pixels picks, the distance from the camera to the middle of its panels [m]). Returns the number
    of objects drawn."""
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    f = K[0, 0]
    C = np.empty(3)
    A1 = np.empty(3)
    A2 = np.empty(3)
    n_obj = row = 0
    for s in range(sel.size):
        k = sel[s]
        a, b = first[k], first[k + 1]
        half = base[k, 0]
        zmin = math.inf
        for t in range(a, b):  # the nearest panel that faces the camera
            cz = dot = 0.0
            for r in range(3):
                cr = R[r, 0] * (centre[t, 0] - x_cam[0]) + R[r, 1] * (centre[t, 1] - x_cam[1]) + R[r, 2] * (centre[t, 2] - x_cam[2])
                dot += (R[r, 0] * normal[t, 0] + R[r, 1] * normal[t, 1] + R[r, 2] * normal[t, 2]) * cr
                cz = cr
            if dot < 0 and cz < zmin:
                zmin = cz
        if zmin == math.inf or not zmin >= NEAR + half:
            continue
        side = 2.0 * half * f / zmin
        S = 4 if side <= 48 else (2 if side <= 144 else 1)  # sub-pixel edges where a pixel is a large part of the pattern
        start = row
        for t in range(a, b):
            dot = 0.0
            for r in range(3):
                C[r] = R[r, 0] * (centre[t, 0] - x_cam[0]) + R[r, 1] * (centre[t, 1] - x_cam[1]) + R[r, 2] * (centre[t, 2] - x_cam[2])
                dot += (R[r, 0] * normal[t, 0] + R[r, 1] * normal[t, 1] + R[r, 2] * normal[t, 2]) * C[r]
                A1[r] = R[r, 0] * e1[t, 0] + R[r, 1] * e1[t, 1] + R[r, 2] * e1[t, 2]
                A2[r] = R[r, 0] * e2[t, 0] + R[r, 1] * e2[t, 1] + R[r, 2] * e2[t, 2]
            if not dot < 0:
                continue
            for m in range(_UNIT.shape[0]):
                sz = base[k, _SEG[m]]
                su, sv = sz * _UNIT[m, 0], sz * _UNIT[m, 1]
                x = (C[0] + su * A1[0] + sv * A2[0]) / (C[2] + su * A1[2] + sv * A2[2])
                y = (C[1] + su * A1[1] + sv * A2[1]) / (C[2] + su * A1[2] + sv * A2[2])
                if distorted:
                    r2 = x * x + y * y
                    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                    x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
                uv[row, m, 0] = K[0, 0] * x + K[0, 1] * y + K[0, 2]
                uv[row, m, 1] = K[1, 1] * y + K[1, 2]
            row += 1
        mx = my = mz = 0.0
        for t in range(a, b):
            mx += centre[t, 0]
            my += centre[t, 1]
            mz += centre[t, 2]
        mx, my, mz = mx / (b - a) - x_cam[0], my / (b - a) - x_cam[1], mz / (b - a) - x_cam[2]
        info[n_obj, 0], info[n_obj, 1], info[n_obj, 2] = start, row - start, S
        info[n_obj, 3] = math.sqrt(mx * mx + my * my + mz * mz)
        n_obj += 1
    return n_obj


@njit(cache=True)
def _spans(pts, ox, oy, S, W, first, last):
    """The sample points inside the convex polygon ``pts`` (M, 2) [image px], row by row: sample points are the
    pixel centres of the image S times larger, its corner at image pixel (``ox``, ``oy``), W * S of them a row.
    Into ``first``, ``last`` (rows,): each sample row's first and last column inside (first > last: none)."""
    rows = first.size
    lo, hi = np.full(rows, math.inf), np.full(rows, -math.inf)
    M = pts.shape[0]
    for e in range(M):  # each edge's crossing of every sample row it spans, half-open: ay <= j < by
        ax, ay = (pts[e, 0] - ox) * S - 0.5, (pts[e, 1] - oy) * S - 0.5  # sample coordinates: points at integers
        f = (e + 1) % M
        bx, by = (pts[f, 0] - ox) * S - 0.5, (pts[f, 1] - oy) * S - 0.5
        if ay == by:
            continue
        if ay > by:
            ax, ay, bx, by = bx, by, ax, ay
        slope = (bx - ax) / (by - ay)
        for j in range(max(int(math.ceil(ay)), 0), min(int(math.ceil(by)), rows)):
            x = ax + (j - ay) * slope
            lo[j] = min(lo[j], x)
            hi[j] = max(hi[j], x)
    for j in range(rows):
        if lo[j] <= hi[j]:
            first[j], last[j] = max(int(math.ceil(lo[j])), 0), min(int(math.floor(hi[j])), W * S - 1)
        else:
            first[j], last[j] = 1, 0


@njit(cache=True)
def draw_object(img, uv, S, shift, white, black, n_sq, n_out, box):
    """One object's panels (``uv`` (V, M, 2): each panel's square, ring and disc outlines [px]) drawn into ``img``
    (uint8) as S x S sample points a pixel (S = 2^``shift``): a point inside a disc is white, else inside a ring
    black, else inside a square white, else what the pixel was; each pixel the mean of its points (rounded).
    ``box`` (4,) receives the x0, y0, x1, y1 drawn in; returns False when nothing of it is in the image."""
    h, w = img.shape
    xmin, ymin, xmax, ymax = math.inf, math.inf, -math.inf, -math.inf
    for k in range(uv.shape[0]):
        for m in range(n_sq):
            xmin, xmax = min(xmin, uv[k, m, 0]), max(xmax, uv[k, m, 0])
            ymin, ymax = min(ymin, uv[k, m, 1]), max(ymax, uv[k, m, 1])
    x0, y0 = max(int(math.floor(max(xmin, -1e5))) - 1, 0), max(int(math.floor(max(ymin, -1e5))) - 1, 0)
    x1, y1 = min(int(math.ceil(min(xmax, 1e5))) + 2, w), min(int(math.ceil(min(ymax, 1e5))) + 2, h)
    if x1 <= x0 or y1 <= y0:
        return False
    box[0], box[1], box[2], box[3] = x0, y0, x1, y1
    H, W = y1 - y0, x1 - x0
    V = uv.shape[0]
    first, last = np.empty((3 * V, H * S), np.int64), np.empty((3 * V, H * S), np.int64)
    for k in range(V):  # polygon 3 k + 0: panel k's square, + 1 its ring, + 2 its disc
        _spans(uv[k, :n_sq], x0, y0, S, W, first[3 * k], last[3 * k])
        _spans(uv[k, n_sq:n_out], x0, y0, S, W, first[3 * k + 1], last[3 * k + 1])
        _spans(uv[k, n_out:], x0, y0, S, W, first[3 * k + 2], last[3 * k + 2])
    A = S * S
    cnt = np.zeros((3, W + 1), np.int64)  # a pixel row's sample counts (a difference array along the row)
    words = (W + 64) >> 6
    bits = np.zeros(words, np.uint64)  # the columns where they change, a bit each
    for y in range(H):
        touched = False
        for p in range(3 * V):
            kind = p % 3
            for j in range(y * S, y * S + S):
                i0, i1 = first[p, j], last[p, j]
                if i0 > i1:
                    continue
                touched = True
                p0, p1 = i0 >> shift, i1 >> shift
                if p0 == p1:
                    cnt[kind, p0] += i1 - i0 + 1
                    cnt[kind, p0 + 1] -= i1 - i0 + 1
                else:
                    a, b = S - (i0 & (S - 1)), (i1 & (S - 1)) + 1
                    cnt[kind, p0] += a
                    cnt[kind, p0 + 1] += S - a
                    cnt[kind, p1] += b - S
                    cnt[kind, p1 + 1] -= b
                for c in (p0, p0 + 1, p1, p1 + 1):
                    bits[c >> 6] |= _ONE << np.uint64(c & 63)
        if not touched:
            continue
        row = img[y0 + y, x0:x1]
        n_sq_ = n_ring = n_disc = 0
        x = -1
        for wi in range(words):  # runs of columns between changes, in order: nothing of the object, all of it, or a mix
            word = bits[wi]
            bits[wi] = 0
            while word:
                low = word & (~word + _ONE)  # the lowest column left
                word ^= low
                c = (wi << 6) + _BIT_INDEX[(low * _DE_BRUIJN) >> np.uint64(58)]
                x = _run(row, x, c, n_sq_, n_ring, n_disc, A, shift, white, black)
                n_sq_ += cnt[0, c]
                n_ring += cnt[1, c]
                n_disc += cnt[2, c]
                cnt[0, c] = cnt[1, c] = cnt[2, c] = 0
    return True


@njit(cache=True, inline="always")
def _run(row, x, c, n_sq_, n_ring, n_disc, A, shift, white, black):
    """``draw_object``'s pixels x..c-1 of a row, where its counts are as given (none: left as they were); returns
    c, where the next run begins."""
    if x >= 0 and n_sq_ > 0:
        sq = min(n_sq_, A)  # two faces' squares meet on an edge
        t = (sq - n_ring + n_disc) * white + (n_ring - n_disc) * black
        if sq == A:
            row[x:c] = (t + (A >> 1)) >> (2 * shift)
        else:
            for k in range(x, c):
                row[k] = ((A - sq) * row[k] + t + (A >> 1)) >> (2 * shift)
    return c


_ONE = np.uint64(1)
_DE_BRUIJN = np.uint64(0x03F79D71B4CB0A89)  # (1 << i) times it has top 6 bits of their own for each i < 64
_BIT_INDEX = np.zeros(64, np.int64)  # those top 6 bits -> i
for _i in range(64):
    _BIT_INDEX[((1 << _i) * 0x03F79D71B4CB0A89 % (1 << 64)) >> 58] = _i


@njit(cache=True)
def draw_objects(img, uv, info, order, white, black, n_sq, n_out, boxes):
    """``draw_object`` for the objects ``order`` (rows of ``scene_outlines``' ``info``: first row in ``uv``, rows,
    S), one after another; ``boxes`` (order.size, 4) receives the box (x0, y0, x1, y1) of each that was drawn, one
    row after another. Returns how many were."""
    n = 0
    for q in range(order.size):
        k = order[q]
        r0, nr, S = int(info[k, 0]), int(info[k, 1]), int(info[k, 2])
        if draw_object(img, uv[r0:r0 + nr], S, 0 if S == 1 else (1 if S == 2 else 2), white, black, n_sq, n_out, boxes[n]):
            n += 1
    return n


@njit(cache=True)
def merge_regions(boxes, margin, w, h, out):
    """Where a blur of radius below ``margin`` px changes an image that is flat but for what was drawn in ``boxes``
    (n, 4: x0, y0, x1, y1): each box grown by ``margin`` (within the w x h image), those that meet merged, until none
    do; into ``out`` (>= n, 4), returns how many regions. Blurred each on its own, the regions give the image a blur of
    the whole gives: a pixel outside them has only the flat level within its kernel, and one inside only what its
    region holds and that level."""
    n = boxes.shape[0]
    for i in range(n):
        out[i, 0], out[i, 1] = max(boxes[i, 0] - margin, 0), max(boxes[i, 1] - margin, 0)
        out[i, 2], out[i, 3] = min(boxes[i, 2] + margin, w), min(boxes[i, 3] + margin, h)
    merged = True
    while merged:
        merged = False
        for i in range(n):
            for j in range(i + 1, n):
                if out[i, 0] < out[j, 2] and out[j, 0] < out[i, 2] and out[i, 1] < out[j, 3] and out[j, 1] < out[i, 3]:
                    out[i, 0], out[i, 1] = min(out[i, 0], out[j, 0]), min(out[i, 1], out[j, 1])
                    out[i, 2], out[i, 3] = max(out[i, 2], out[j, 2]), max(out[i, 3], out[j, 3])
                    for q in range(j, n - 1):  # as ``del`` of row j
                        out[q] = out[q + 1]
                    n -= 1
                    merged = True
                    break
            if merged:
                break
    m = 0
    for i in range(n):
        if out[i, 2] > out[i, 0] and out[i, 3] > out[i, 1]:
            out[m] = out[i]
            m += 1
    return m


@njit(cache=True)
def blur_boxes(img, regions, taps, pad, ring):
    """Each region (x0, y0, x1, y1) of ``regions`` (n, 4) of ``img`` (uint8) blurred in place, as OpenCV's 8-bit
    ``GaussianBlur`` of that region alone (``BORDER_REPLICATE``) does it, to the last bit: the separable kernel
    ``taps`` (k,) in 8 fractional bits each way, a row's sums exact in int32, rounded once at the end. ``pad``
    (>= width + k,) and ``ring`` (k + 1, >= width + k) int32 are scratch. The regions must not overlap. (Unsigned
    indices: Numba tests a signed one for a negative value at every pixel, and the loops do not vectorize.)"""
    k = taps.size
    if k == 5 and taps[0] == taps[4] and taps[1] == taps[3]:  # the default blur's (sigma 0.6): each row's taps in one pass
        return _blur5(img, regions, taps[0], taps[1], taps[2], pad, ring)
    r = k // 2
    ru = np.uint64(r)
    acc = ring[k]  # the output row's sums
    for q in range(regions.shape[0]):
        x0, y0, x1, y1 = regions[q, 0], regions[q, 1], regions[q, 2], regions[q, 3]
        W, x0u = np.uint64(x1 - x0), np.uint64(x0)
        for tt in range(y0 - r, y1 + r):
            row = img[min(max(tt, y0), y1 - 1)]
            for i in range(r):  # the row, its ends repeated
                pad[i] = row[x0]
                pad[W + ru + np.uint64(i)] = row[x1 - 1]
            for i in range(W):
                pad[ru + i] = row[x0u + i]
            hs = ring[(tt - y0 + r) % k]  # the row's horizontal sums
            c = taps[0]
            for i in range(W):
                hs[i] = c * pad[i]
            for j in range(1, k):
                c, ju = taps[j], np.uint64(j)
                for i in range(W):
                    hs[i] += c * pad[i + ju]
            y = tt - r  # the output row whose rows are all in now
            if y < y0:
                continue
            for i in range(W):
                acc[i] = 32768
            for j in range(k):
                c, rs = taps[j], ring[(y - y0 + j) % k]
                for i in range(W):
                    acc[i] += c * rs[i]
            out = img[y]
            for i in range(W):
                out[x0u + i] = acc[i] >> 16
    return 0


@njit(cache=True)
def _blur5(img, regions, t0, t1, t2, pad, ring):
    """``blur_boxes`` for a symmetric 5-tap kernel (t0, t1, t2, t1, t0): the same integer sums (exact in any
    order), each output row's in one pass instead of one a tap (a pass loads and stores every sum again)."""
    for q in range(regions.shape[0]):
        x0, y0, x1, y1 = regions[q, 0], regions[q, 1], regions[q, 2], regions[q, 3]
        W, x0u = np.uint64(x1 - x0), np.uint64(x0)
        for tt in range(y0 - 2, y1 + 2):
            row = img[min(max(tt, y0), y1 - 1)]
            pad[0], pad[1] = row[x0], row[x0]
            pad[W + np.uint64(2)], pad[W + np.uint64(3)] = row[x1 - 1], row[x1 - 1]
            for i in range(W):
                pad[np.uint64(2) + i] = row[x0u + i]
            hs = ring[(tt - y0 + 2) % 5]  # the row's horizontal sums
            for i in range(W):
                hs[i] = t2 * pad[i + np.uint64(2)] + t1 * (pad[i + np.uint64(1)] + pad[i + np.uint64(3)]) \
                    + t0 * (pad[i] + pad[i + np.uint64(4)])
            y = tt - 2  # the output row whose rows are all in now
            if y < y0:
                continue
            j = y - y0
            r0, r1, r2, r3, r4 = ring[j % 5], ring[(j + 1) % 5], ring[(j + 2) % 5], ring[(j + 3) % 5], ring[(j + 4) % 5]
            out = img[y]
            for i in range(W):
                out[x0u + i] = (32768 + t2 * r2[i] + t1 * (r1[i] + r3[i]) + t0 * (r0[i] + r4[i])) >> 16
    return 0


@njit(cache=True)
def add_noise(img, regions, pos, neg, noisy, dx, dy):
    """The camera's noise on an image that is flat but for ``regions`` (n, 4: x0, y0, x1, y1, none overlapping), as
    OpenCV's saturating ``add`` of ``pos`` then ``subtract`` of ``neg`` (windows at dx, dy of the noise banks) gives
    it: the regions' pixels computed, every other pixel the noisy flat background's (``noisy``: the flat level with
    that noise added), copied."""
    h, w = img.shape
    n = regions.shape[0]
    order = np.argsort(regions[:, 0])
    dxu = np.uint64(dx)
    for q in range(n):
        x0, y0, x1, y1 = regions[q, 0], regions[q, 1], regions[q, 2], regions[q, 3]
        for y in range(y0, y1):
            row, p, m = img[y], pos[dy + y], neg[dy + y]
            for x in range(np.uint64(x0), np.uint64(x1)):  # in 8 bits, saturating (as the loop vectorizes)
                a = row[x]
                v = np.uint8(a + p[dxu + x])
                v = v if v >= a else np.uint8(255)
                b = m[dxu + x]
                row[x] = v - b if v >= b else np.uint8(0)
    for y in range(h):
        row, src = img[y], noisy[dy + y]
        x = 0
        for o in range(n):  # the row's stretches between the regions that cross it, left to right
            q = order[o]
            if regions[q, 1] <= y < regions[q, 3]:
                for c in range(np.uint64(x), np.uint64(regions[q, 0])):
                    row[c] = src[dxu + c]
                x = regions[q, 2]
        for c in range(np.uint64(x), np.uint64(w)):
            row[c] = src[dxu + c]
    return 0


@njit(cache=True)
def render_flat(img, uv, info, n, white, black, n_sq, n_out, boxes, regions, margin, taps, pad, ring,
                pos, neg, noisy, dx, dy):
    """A camera's image of objects on the flat background (``img``, filled with its level), in one call: the ``n``
    objects of ``scene_outlines``' ``uv`` and ``info`` drawn farthest first (equally far to 1e-9 m in the order
    given: ``draw_key``), then the clusters of what was drawn (``merge_regions``, into ``regions``) blurred
    (``blur_boxes``) and the noise at (dx, dy) of the banks added (``add_noise``) - what ``CameraRenderer.render``'s
    steps give one by one, to the bit. ``boxes`` (>= n, 4) and ``regions`` (>= n, 4) are scratch."""
    keys = np.empty(n)
    for k in range(n):
        keys[k] = draw_key(info[k, 3])
    order = np.argsort(keys, kind="mergesort")  # stable
    drawn = draw_objects(img, uv, info, order, white, black, n_sq, n_out, boxes)
    h, w = img.shape
    m = merge_regions(boxes[:drawn], margin, w, h, regions)
    if m:
        blur_boxes(img, regions[:m], taps, pad, ring)
    add_noise(img, regions[:m], pos, neg, noisy, dx, dy)


@njit(cache=True)
def render_rig(imgs, draw, seen, dxy, centre, e1, e2, normal, first, base, Rc, x_cam, K, dist, distorted, uv, info, boxes,
               regions, level, white, black, n_sq, n_out, margin, taps, pad, ring, pos, neg, noisy):
    """One MAV's cameras ``k`` with ``draw[k]`` in one call: camera k's image ``imgs[k]`` filled with ``level``, the
    objects ``seen[k]`` of a ``Scene`` (its arrays) projected (``scene_outlines``, ``Rc[k]`` its frame, at ``x_cam``)
    and ``render_flat`` with the noise at ``dxy[k]``. The others are left as they are."""
    for k in range(len(imgs)):
        if not draw[k]:
            continue
        img = imgs[k]
        img[:] = level
        sel = np.flatnonzero(seen[k])
        n = scene_outlines(centre, e1, e2, normal, first, base, sel, Rc[k], x_cam, K, dist, distorted, uv, info) if sel.size else 0
        render_flat(img, uv, info, n, white, black, n_sq, n_out, boxes, regions, margin, taps, pad, ring, pos, neg, noisy,
                    dxy[k, 0], dxy[k, 1])
    return 0


@njit(cache=True)
def draw_key(d):
    """The order things are drawn in, farthest first: the distance [m] to 1e-9 m (things equally far, as in a
    lattice, keep the order they come in)."""
    return -np.round(d, 9)


def gaussian_taps(sigma: float) -> np.ndarray | None:
    """The 8-bit fixed-point taps of OpenCV's ``GaussianBlur`` for ``sigma`` (its own kernel size), read off its
    blur of a line, or None when ``blur_boxes`` with them does not give OpenCV's result on a random image."""
    k = int(round(sigma * 6 + 1)) | 1  # OpenCV's kernel size for 8-bit images
    r = k // 2
    line = np.zeros((2 * k + 1, 4 * k + 1), np.uint8)
    line[:, 2 * k] = 255  # a vertical line: each output is round(255 / 256 * tap) in a row
    got = cv2.GaussianBlur(line, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)[k, 2 * k - r:2 * k + r + 1].astype(np.int64)
    taps = got.copy()
    big = taps > 128
    taps[big] += 1  # a tap above 128 loses one in round(255 / 256 tap)
    taps = taps.astype(np.int32)
    rng = np.random.default_rng(0)
    probe = rng.integers(0, 256, (37, 53)).astype(np.uint8)
    want = probe.copy()
    want[3:30, 5:41] = cv2.GaussianBlur(probe[3:30, 5:41], (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    blur_boxes(probe, np.array([[5, 3, 41, 30]], np.int64), taps, np.empty(53 + k, np.int32), np.empty((k + 1, 53 + k), np.int32))
    return taps if int(taps.sum()) == 256 and np.array_equal(probe, want) else None


def _shrink(pts: np.ndarray, d: float) -> np.ndarray:
    """Move a convex polygon's vertices ``d`` px inwards: cv2.fillPoly fills every pixel whose centre is on
    or within half a pixel of the outline, i.e. the polygon grown by half a pixel."""
    t = np.roll(pts, -1, 0) - np.roll(pts, 1, 0)
    nrm = np.column_stack([t[:, 1], -t[:, 0]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    inward = np.sign(((pts.mean(axis=0) - pts) * nrm).sum(axis=1, keepdims=True))
    return pts + d * inward * nrm


def _fill(img: np.ndarray, pts: np.ndarray, value: float) -> None:
    p = np.clip(_shrink(pts, 0.5), -1e5, 1e5)
    cv2.fillPoly(img, [np.round(p * (1 << _SUB)).astype(np.int32)], value, cv2.LINE_8, _SUB)


class CameraRenderer:
    """Renders one camera model's images (one per camera of a rig shares it: same intrinsics)."""

    def __init__(self, camera: CameraModel, look: Look = Look(), seed: int = 0):
        self.camera = camera
        self.look = look
        h, w = camera.height, camera.width
        self.bank_pad = 64
        rng = np.random.default_rng([seed, 77])
        if look.noise_px > 0:
            noise = rng.normal(0.0, look.noise_px, (h + self.bank_pad, w + self.bank_pad))
            q = np.round(noise)
            self.noise_pos = np.clip(q, 0, 255).astype(np.uint8)
            self.noise_neg = np.clip(-q, 0, 255).astype(np.uint8)
        else:
            self.noise_pos = self.noise_neg = None
        self.level = lambda r: float(np.clip(255.0 * r * look.exposure, 0.0, 255.0))
        self._white_u8, self._black_u8 = int(round(self.level(look.white))), int(round(self.level(look.black)))
        self._level_bg = int(round(self.level(look.background)))
        if self.noise_pos is not None:  # the flat background with the noise added, as the images get it
            self._noisy_bg = cv2.subtract(cv2.add(np.full(self.noise_pos.shape, self._level_bg, np.uint8), self.noise_pos),
                                          self.noise_neg)
        self._boxes = np.zeros((1, 4), np.int64)  # draw_objects' boxes, grown to the largest scene
        self._region_rows = np.zeros((1, 4), np.int64)  # render_flat's regions, as large
        self._spare = np.zeros((1, 1), np.uint8)  # render_rig's image of a camera it does not draw
        self.one_call = True  # False: every image drawn step by step (the same images: tests/test_render.py)
        self._margin = int(math.ceil(3 * look.blur_px)) + 1 if look.blur_px > 0 else 0  # the blur's reach [px]
        self._taps = gaussian_taps(look.blur_px) if look.blur_px > 0 else None  # None: OpenCV blurs
        if self._taps is not None:
            k = self._taps.size
            self._pad, self._ring = np.empty(w + k, np.int32), np.empty((k + 1, w + k), np.int32)
        self._uv = np.empty((6, _UNIT.shape[0], 2))  # scene_outlines' outputs, grown to the largest scene
        self._info = np.empty((1, 4))
        self._dist = np.zeros(5)
        self._dist[: min(5, camera.dist.size)] = np.asarray(camera.dist, float).reshape(-1)[:5]

    def render(self, R_cam_world: np.ndarray, x_cam: np.ndarray, objects: list[Panels] | Scene,
               spheres: tuple[np.ndarray, np.ndarray] | None = None, rng: np.random.Generator | None = None,
               background: np.ndarray | None = None, out: np.ndarray | None = None,
               select: np.ndarray | None = None) -> np.ndarray:
        """A mono8 image (H, W) of ``objects`` (each a set of panels: a MAV, or a single sheet) and
        ``spheres`` ((K, 3) centres, (K,) radii) seen by a camera at ``x_cam`` whose frame is ``R_cam_world``
        (rows: camera axes in the world). ``background``: an (H, W) radiance image instead of the flat one;
        ``rng`` picks the noise (None: no noise); ``out``: an (H, W) uint8 image to draw it in (memory already
        touched: a fresh image's pages cost more to fault in than the drawing). ``objects`` may be a ``Scene``,
        of which ``select`` (object indices, int64) are drawn (default all)."""
        cam, look = self.camera, self.look
        h, w = cam.height, cam.width
        if background is None and out is not None:
            img = out
            img[:] = self._level_bg
        elif background is None:
            img = np.full((h, w), self._level_bg, np.uint8)
        else:
            img = np.clip(background.astype(np.float32) * 255.0 * look.exposure + 0.5, 0, 255).astype(np.uint8)
        scene = objects if isinstance(objects, Scene) else Scene.of(objects)
        if select is None:
            select = np.arange(scene.first.size - 1, dtype=np.int64)
        self._room(int(scene.first[-1]), select.size)
        uv, info = self._uv, self._info
        n = scene_outlines(scene.centre, scene.e1, scene.e2, scene.normal, scene.first, scene.base, select, R_cam_world, x_cam,
                           cam.K, self._dist, cam.distorted, uv, info) if select.size else 0
        if (spheres is None or not len(spheres[1])) and background is None and rng is not None and self.flat_ready():
            dx, dy = (int(v) for v in rng.integers(0, self.bank_pad, 2))  # the common image, all in one compiled call
            render_flat(img, uv, info, n, self._white_u8, self._black_u8, _SIZES[0], _SIZES[0] + _SIZES[1],
                        self._boxes, self._region_rows, self._margin, self._taps, self._pad, self._ring, self.noise_pos,
                        self.noise_neg, self._noisy_bg, dx, dy)
            return img
        items = [(d, 0, k) for k, d in enumerate(info[:n, 3].tolist())]  # (distance, kind, payload)
        if spheres is not None:
            for c, r in zip(*spheres):
                cc = R_cam_world @ (c - x_cam)
                items.append((float(np.linalg.norm(cc)) - float(r), 1, (cc, float(r))))
        items.sort(key=lambda it: draw_key(it[0]))  # drawn farthest first; equally far (a lattice) in the order given, then spheres
        drawn: list[tuple[int, int, int, int]] = []  # the box of each thing drawn
        k = 0
        while k < len(items):
            if items[k][1]:
                box = self._sphere(img, *items[k][2])
                if box is not None:
                    drawn.append(box)
                k += 1
            else:  # the objects up to the next sphere, in one compiled call
                j = k
                while j < len(items) and not items[j][1]:
                    j += 1
                order = np.array([it[2] for it in items[k:j]], np.int64)
                drawn.extend(self._objects(img, uv, info, order))
                k = j
        flat = background is None
        regions = self._regions(drawn, flat, w, h)
        if look.blur_px > 0 and regions.size:
            self._blur(img, regions)
        if self.noise_pos is not None and rng is not None:
            dx, dy = (int(v) for v in rng.integers(0, self.bank_pad, 2))
            if flat:  # the clusters' pixels noisy, the rest the noisy background's: one compiled call
                add_noise(img, regions, self.noise_pos, self.noise_neg, self._noisy_bg, dx, dy)
            else:
                cv2.add(img, self.noise_pos[dy:dy + h, dx:dx + w], dst=img)
                cv2.subtract(img, self.noise_neg[dy:dy + h, dx:dx + w], dst=img)
        return img

    def _room(self, panels: int, objects: int) -> None:
        """The scratch arrays grown to a scene's ``panels`` and ``objects`` (outlines, their info, boxes, regions)."""
        if self._uv.shape[0] < panels:
            self._uv = np.empty((panels, _UNIT.shape[0], 2))
        if self._info.shape[0] < objects:
            self._info = np.empty((objects, 4))
        if self._boxes.shape[0] < objects:
            self._boxes = np.empty((objects, 4), np.int64)
        if self._region_rows.shape[0] < objects:
            self._region_rows = np.empty((objects, 4), np.int64)

    def flat_ready(self) -> bool:
        """Whether ``render_rig`` can draw this camera model's images (the default look: a blur of ``gaussian_taps``
        and noise); otherwise ``render`` does, step by step."""
        return self.one_call and self._taps is not None and self.noise_pos is not None

    def render_rig(self, shots: list, draw: np.ndarray, seen: np.ndarray, dxy: np.ndarray, scene: Scene, Rc: np.ndarray,
                   x_cam: np.ndarray) -> None:
        """The images ``shots[k]`` of the cameras ``k`` with ``draw[k]`` (a rig's, frames ``Rc`` (C, 3, 3), at ``x_cam``),
        as ``render`` of the objects ``seen[k]`` of ``scene`` on the flat background with the noise at ``dxy[k]``
        would draw them, all in one compiled call (``render_rig``)."""
        self._room(int(scene.first[-1]), seen.shape[1])
        cam = self.camera
        imgs = tuple(s if isinstance(s, np.ndarray) else self._spare for s in shots)  # one type: the cameras not drawn too
        render_rig(imgs, draw, seen, dxy, scene.centre, scene.e1, scene.e2, scene.normal, scene.first, scene.base, Rc, x_cam,
                   cam.K, self._dist, cam.distorted, self._uv, self._info, self._boxes, self._region_rows, self._level_bg,
                   self._white_u8, self._black_u8, _SIZES[0], _SIZES[0] + _SIZES[1], self._margin, self._taps, self._pad,
                   self._ring, self.noise_pos, self.noise_neg, self._noisy_bg)

    def _regions(self, drawn: list[tuple[int, int, int, int]], flat: bool, w: int, h: int) -> np.ndarray:
        """Where the blur and the noise are computed ((n, 4) x0, y0, x1, y1; none overlapping). The blur's kernel
        reaches 3 sigma: beyond that margin around what was drawn (the boxes ``drawn``) the image is unchanged. On the
        ``flat`` background each cluster of things drawn is a region of its own (in exp4's flight a third of their
        common box), and outside them the flat background's noisy image is known; on a background image the region
        is their common box."""
        m = self._margin
        if not flat and drawn:
            drawn = [(min(b[0] for b in drawn), min(b[1] for b in drawn), max(b[2] for b in drawn), max(b[3] for b in drawn))]
        b = np.array(drawn, np.int64).reshape(-1, 4)
        out = np.empty_like(b)
        return out[:merge_regions(b, m, w, h, out)]

    def _blur(self, img: np.ndarray, regions: np.ndarray) -> None:
        """The camera's blur of the ``regions`` ((n, 4) x0, y0, x1, y1; none overlapping), each on its own."""
        sigma = self.look.blur_px
        if self._taps is not None:  # compiled, all in one call (OpenCV's costs ~10-25 us a call on a small region)
            blur_boxes(img, regions, self._taps, self._pad, self._ring)
        else:
            for x0, y0, x1, y1 in regions.tolist():
                img[y0:y1, x0:x1] = cv2.GaussianBlur(img[y0:y1, x0:x1], (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)

    # ---- objects -------------------------------------------------------------------------------------

    def _objects(self, img: np.ndarray, uv: np.ndarray, info: np.ndarray, order: np.ndarray) -> list[tuple[int, int, int, int]]:
        """Objects from their outlines (``scene_outlines``' ``uv`` and ``info``), the rows ``order`` of ``info`` one
        after another (``draw_objects``); the box each was drawn in (those in the image)."""
        if self._boxes.shape[0] < order.size:  # (compiled code writes without a bounds check)
            self._boxes = np.empty((order.size, 4), np.int64)
        n = draw_objects(img, uv, info, order, self._white_u8, self._black_u8, _SIZES[0], _SIZES[0] + _SIZES[1], self._boxes)
        return [tuple(b) for b in self._boxes[:n].tolist()]

    def _sphere(self, img: np.ndarray, c: np.ndarray, r: float):
        """A sphere's silhouette (the cone of its tangents), clipped to the near plane."""
        h, w = img.shape
        d = float(np.linalg.norm(c))
        level = self.level(self.look.obstacle)
        if d <= r + NEAR:
            img[:] = int(round(level))  # inside or touching: all the camera sees
            return (0, 0, w, h)
        u = c / d
        e1 = np.cross(u, [0.0, 0.0, 1.0] if abs(u[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        k = r / d
        ctr, rad = c * (1.0 - k * k), r * math.sqrt(1.0 - k * k)
        co, so = _C96
        ring = ctr + rad * (co[:, None] * e1 + so[:, None] * e2)
        ring = _clip_near(ring)
        if ring.shape[0] < 3:
            return None
        pts = self.camera.project(ring)
        if pts[:, 0].max() < 0 or pts[:, 1].max() < 0 or pts[:, 0].min() > w or pts[:, 1].min() > h:
            return None
        _fill(img, pts, int(round(level)))
        x0, y0 = (max(int(math.floor(v)), 0) for v in pts.min(axis=0))
        x1, y1 = min(int(math.ceil(pts[:, 0].max())) + 1, w), min(int(math.ceil(pts[:, 1].max())) + 1, h)
        return (x0, y0, x1, y1)


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the part of a closed 3D polygon with z >= NEAR."""
    inside = poly[:, 2] >= NEAR
    if inside.all():
        return poly
    out = []
    n = poly.shape[0]
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ia, ib = a[2] >= NEAR, b[2] >= NEAR
        if ia:
            out.append(a)
        if ia != ib:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out).reshape(-1, 3)


class RigRenderer:
    """Every camera of every MAV's rig (``[sensors]`` of the scenario): MAV i's images for one tick."""

    def __init__(self, params, seed: int = 0):
        from mavswarm.camera import rig_bases

        self.params = params
        self.camera = params.camera_model()
        self.look = Look(blur_px=params.blur_px, noise_px=params.noise_px, exposure=params.exposure)
        self.renderer = CameraRenderer(self.camera, self.look, seed)
        self.bases = rig_bases(params.camera_axes)  # (C, 3, 3) rows: camera axes in the body frame
        self.tan_half = math.tan(math.radians(params.fov_deg) / 2.0)
        # a pattern smaller than a few pixels is not worth drawing (nor is what it hides)
        self.draw_range = params.focal_px * params.pattern_diameter / 4.0
        self.body_radius = 0.5 * math.sqrt(3.0) * params.body_side
        # a camera that sees nothing shows the background and noise: one of a few such images made once
        # (an empty camera then costs no drawing, and its encoding can be cached by whoever sends it)
        # one MAV drawn now: the compiled projection and drawing are compiled (or loaded from the cache) before the run
        self.renderer.render(np.eye(3), np.zeros(3), [body_panels(np.array([0.0, 0.0, 2.0]), np.eye(3), 0.3, 0.2, 0.4)])
        self._buffers: list[np.ndarray] = []  # own_buffers(): the rig's images to draw in
        bank_rng = np.random.default_rng([seed, 78])
        self.empty = [self.renderer.render(np.eye(3), np.zeros(3), [], None, bank_rng) for _ in range(EMPTY_BANK)]
        # and a MAV's rig in one call (render_rig), every camera seeing a neighbour
        around = np.vstack([np.zeros(3), 2.0 * np.eye(3), -2.0 * np.eye(3)])
        self.images(0, around, np.tile(np.eye(3), (7, 1, 1)), np.arange(1, 7), (np.zeros((0, 3)), np.zeros(0)),
                    np.random.default_rng(0), out=self.own_buffers())

    def images(self, i: int, x: np.ndarray, R: np.ndarray, near: np.ndarray, spheres: tuple[np.ndarray, np.ndarray],
               rng: np.random.Generator, out: list[np.ndarray] | None = None) -> list[np.ndarray | int]:
        """MAV ``i``'s camera images; ``x`` (N, 3), ``R`` (N, 3, 3) every MAV's pose, ``near`` the indices of
        the MAVs within ``draw_range`` of it (i excluded), ``spheres`` the obstacles (centres, radii). A camera
        with nothing in view gets an index into ``self.empty`` instead of an image (and its buffer is left as it
        was). ``out``: an (H, W) uint8 image a camera to draw in (e.g. ``own_buffers()``, or the messages'
        buffers) instead of new ones."""
        p = self.params
        near = np.asarray(near, np.int64).reshape(-1)
        Rc = self.bases @ R[i].T  # (C, 3, 3) world -> each camera
        # what each camera may see: the MAVs (and obstacles) within its field of view, widened by their size
        c = np.einsum("cij,mj->cmi", Rc, x[near] - x[i])  # (C, M, 3)
        lim = self.tan_half * c[:, :, 2] + self.body_radius * 1.5
        seen = (c[:, :, 2] >= -self.body_radius) & (np.abs(c[:, :, 0]) <= lim) & (np.abs(c[:, :, 1]) <= lim)
        sph_seen = None
        if len(spheres[1]):
            cc = np.einsum("cij,mj->cmi", Rc, spheres[0] - x[i])
            lim = self.tan_half * cc[:, :, 2] + spheres[1] * 1.5
            sph_seen = (cc[:, :, 2] > -spheres[1]) & (np.abs(cc[:, :, 0]) <= lim) & (np.abs(cc[:, :, 1]) <= lim)
        scene = bodies_scene(x[near], R[near], p.body_side, p.pattern_diameter, p.inner_ratio) if seen.any() else None
        r = self.renderer
        together = r.flat_ready()  # the cameras that see MAVs and no obstacle: drawn below, in one compiled call
        C = Rc.shape[0]
        draw, dxy = np.zeros(C, np.bool_), np.zeros((C, 2), np.int64)
        shots: list[np.ndarray | int] = []
        for k in range(C):
            any_mav = bool(seen[k].any())
            sph = None
            if sph_seen is not None and sph_seen[k].any():
                sph = (spheres[0][sph_seen[k]], spheres[1][sph_seen[k]])
            if not any_mav and sph is None:
                shots.append(int(rng.integers(0, EMPTY_BANK)))
            elif together and sph is None:  # its noise drawn now, in the order of the cameras, as render() draws it
                draw[k] = True
                dxy[k] = rng.integers(0, r.bank_pad, 2)
                shots.append(out[k] if out is not None else np.empty((self.camera.height, self.camera.width), np.uint8))
            else:
                sel = np.flatnonzero(seen[k])
                shots.append(r.render(Rc[k], x[i], scene if scene is not None else [], sph, rng,
                                      out=None if out is None else out[k], select=sel if scene is not None else None))
        if draw.any():
            r.render_rig(shots, draw, seen, dxy, scene, Rc, x[i])
        return shots

    def own_buffers(self) -> list[np.ndarray]:
        """An image a camera, the rig's own, to draw in again and again (``images(out=...)``)."""
        if not self._buffers:
            self._buffers = [np.empty((self.camera.height, self.camera.width), np.uint8) for _ in self.bases]
        return self._buffers

    def image(self, shot: np.ndarray | int) -> np.ndarray:
        """What ``images`` gave for a camera, as an image."""
        return self.empty[shot] if isinstance(shot, int) else shot
