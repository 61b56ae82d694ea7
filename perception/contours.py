"""The borders of the dark regions of a grey image at a threshold, compiled: what ``cv2.threshold`` (binary
inverted) then ``cv2.findContours`` (``RETR_CCOMP``, ``CHAIN_APPROX_NONE``) give, the same points in the same
order, with the same two-level hierarchy, without a Python object a contour.

Why our own: the detector segments a window around every tracked pattern of a frame and a photograph at 14
thresholds. OpenCV's pair of calls costs a few microseconds of Python a window, and a numpy array a contour (a
cluttered photograph has 2 000 at a threshold, mostly specks), which we then had to concatenate for the compiled
tests. Here every window of a frame is segmented in one call, and the contours come out as one array.

The method is Suzuki and Abe's border following ("Topological structural analysis of digitized binary images by
border following", CVGIP 30, 1985), as OpenCV implements it for these modes:

- a pixel is dark when its grey level is at most the threshold (rounded down, as OpenCV does for 8-bit
  images); the image is framed by a light border, so a region may touch the image's edge;
- the raster scan starts a region's outer border at a dark pixel whose left neighbour is light, and a hole's
  border at a dark pixel, not yet marked as the right end of a border, whose right neighbour is light;
- each border is followed from its start, counter-clockwise around its pixels, every pixel visited listed
  (a pixel may come more than once: a line one pixel wide is walked along both sides);
- a hole belongs to the outer border that the last border met on its row belongs to (Suzuki's LNBD), as
  OpenCV's ``RETR_CCOMP``: outer borders on the top level, each followed by its holes;
- the order is OpenCV's: the outer borders from the last found to the first, each followed by its holes, also
  from the last found to the first; ``hier[i]`` = (next, previous, first hole, outer border), -1 for none.

OpenCV keeps a border's label in a byte, so after 125 borders labels repeat and it tells them apart by their
boxes, tracing when those overlap; here each border has its own number, so that case cannot go wrong.
``tests/test_contours.py`` holds the output to OpenCV's, point for point, on random images and on real photographs.
"""

from __future__ import annotations

import threading

import numpy as np

from mavswarm.jit import njit

# chain code directions: dx, dy of direction s (0: right, counter-clockwise on the screen: 2 is up)
_DX = np.array([1, 1, 0, -1, -1, -1, 0, 1], np.int64)
_DY = np.array([0, -1, -1, -1, 0, 1, 1, 1], np.int64)

LIGHT, DARK, SEEN, RIGHT = 0, 1, 2, 3  # a pixel's state: light; dark, not on a border followed yet; on one; its right end
ALL_ONES = np.uint64(0x0101010101010101)  # times a state: eight pixels of that state in a word
_U1, _U3, _U7, _U8 = np.uint64(1), np.uint64(3), np.uint64(7), np.uint64(8)


@njit(cache=True, nogil=True)
def _grow(a, need):
    """``a`` copied into an array with room for ``need`` rows, at least twice as many (called only when it must grow)."""
    b = np.empty((max(need, 2 * a.shape[0]),) + a.shape[1:], a.dtype)
    b[:a.shape[0]] = a
    return b


@njit(cache=True, nogil=True)
def _follow(S, owner, p0, s, ws, cid, pts, npts, d):
    """Follows the border that starts at pixel ``p0`` of the framed state image ``S`` (flat, rows of ``ws``),
    whose first neighbour looked at (clockwise from there) is direction ``s`` + 7: marks its pixels (``SEEN``,
    or ``RIGHT`` where its right neighbour is light and was looked at) as border ``cid``'s and appends them,
    in window coordinates, to ``pts`` from row ``npts``. Returns (pts, the new count). ``d``: each direction's step
    in ``S``, as uint64 (a step back wraps round): unsigned indices skip Numba's test for a negative one, and the
    point's coordinates follow its steps, without a division a point."""
    q0 = np.uint64(p0)
    x, y = p0 % ws - 1, p0 // ws - 1
    found = False
    for _ in range(8):  # clockwise from the start's light neighbour, for the border's first step
        s = (s - 1) & 7
        if S[q0 + d[np.uint64(s)]] != LIGHT:
            found = True
            break
    if not found:  # a pixel alone
        S[q0] = RIGHT
        owner[q0] = cid
        if npts >= pts.shape[0]:
            pts = _grow(pts, npts + 1)
        pts[npts, 0], pts[npts, 1] = x, y
        return pts, npts + 1
    q1 = q0 + d[np.uint64(s)]  # the border's last pixel: back there from p0, the border is closed
    q3 = q0
    while True:
        back = np.uint64(s)  # the direction of the pixel we came from
        k = back + _U1
        while S[q3 + d[k & _U7]] == LIGHT:  # counter-clockwise from the one after it, to the next border pixel
            k += _U1
        su = k & _U7
        if _U1 <= su <= back:  # turned through direction 0: the right neighbour is light
            S[q3] = RIGHT
            owner[q3] = cid
        elif S[q3] == DARK:
            S[q3] = SEEN
            owner[q3] = cid
        if npts >= pts.shape[0]:  # (the call only when it must grow: passing an array costs its reference counts)
            pts = _grow(pts, npts + 1)
        pts[npts, 0], pts[npts, 1] = x, y
        npts += 1
        q4 = q3 + d[su]
        if q4 == q0 and q3 == q1:
            return pts, npts
        q3 = q4
        x += _DX[su]
        y += _DY[su]
        s = (np.int64(su) + 4) & 7


@njit(cache=True, nogil=True)
def _states(gray, t, x0, y0, x1, y1, S):
    """The states of window (x0, y0)-(x1, y1) of ``gray`` at threshold ``t`` (an integer: dark at or below it),
    framed by light pixels, in rows of its width + 2, into ``S`` (scratch of at least (h + 2) (w + 2) + 8 bytes).
    Its indices unsigned: with signed ones Numba tests each for a negative value, and the loop is not vectorized
    (0.5 against 0.05 ns a pixel)."""
    hh, ww = y1 - y0, x1 - x0
    ws = ww + 2
    tu = np.uint8(min(max(t, 0), 255))
    S[:ws + 1] = LIGHT  # the frame: the first row, and the left end of the second
    S[(hh + 1) * ws - 1:(hh + 2) * ws + 8] = LIGHT  # the right end of the last row, the last row, a word's slack
    for r in range(hh):
        row = gray[y0 + r, x0:x1]
        base = np.uint64((r + 1) * ws + 1)
        S[base - np.uint64(1)] = LIGHT  # the frame's pixels either side
        S[base + np.uint64(ww)] = LIGHT
        if t < 0:  # (nothing is dark)
            S[base:base + np.uint64(ww)] = LIGHT
            continue
        for c in range(np.uint64(ww)):
            S[base + c] = row[c] <= tu


@njit(cache=True, nogil=True)
def _darkest(gray, x0, y0, x1, y1):
    """Each row's darkest grey level in window (x0, y0)-(x1, y1) of ``gray``, framed (a row above and below, 255): a
    row with none at or below the threshold holds no border. Apart from ``_states``, whose loop it would keep from
    being vectorized."""
    out = np.full(y1 - y0 + 2, 255, np.uint8)
    for r in range(y1 - y0):
        row = gray[y0 + r, x0:x1]
        m = np.uint8(255)
        for c in range(x1 - x0):
            m = min(m, row[c])
        out[r + 1] = m
    return out


@njit(cache=True, nogil=True)
def _trace(gray, thr, x0, y0, x1, y1, words, owner, pts, npts, info, ni):
    """The borders of window (x0, y0)-(x1, y1) of ``gray`` at threshold ``thr``, in the order found: their
    points appended to ``pts`` from row ``npts``, and for each border a row of ``info`` from row ``ni``: (first
    point, point count, 1 for a hole, its outer border's index among this window's, -1 for an outer one).
    ``words`` (uint64) and ``owner`` (int32): scratch, used again call after call (in an agent, fresh arrays of a whole
    image's size a scan made its received images' copies fault their pages in again). Returns (pts, npts, info, ni)."""
    t = np.int64(min(max(np.floor(thr), -1.0), 255.0))  # OpenCV's 8-bit threshold: the level rounded down
    hh, ww = y1 - y0, x1 - x0
    ws = ww + 2
    S = words.view(np.uint8)  # the framed states, 8 a word for the skips below
    _states(gray, t, x0, y0, x1, y1, S)
    darkest = _darkest(gray, x0, y0, x1, y1)
    d = (_DY * ws + _DX).astype(np.uint64)  # each direction's step in S (a step back wraps round)
    first = ni
    for r in range(1, hh + 1):
        if darkest[r] > t:
            continue  # all light: nothing starts here, and no border passes
        lpos = -1  # the last pixel of a border met on this row (-1: none, the frame); its border is Suzuki's LNBD
        q = r * ws + 1
        end = q + ww  # the frame's light pixel after the row
        prev = LIGHT  # the state of the run that ends before q (the frame's, first)
        outer_at = -1  # where the last outer border started: no hole starts at the same pixel
        while True:
            # the run of ``prev`` goes on to the next pixel that differs (8 at a time where aligned) or the row's end;
            # unsigned, so that Numba does not test each index for a negative value (and all of one type: an
            # unsigned and a signed integer make a float in Numba)
            uq, uend, pv = np.uint64(q), np.uint64(end), np.uint8(prev)
            while uq < uend and uq & _U7 and S[uq] == pv:
                uq += _U1
            run = ALL_ONES * np.uint64(pv)
            while uq + _U8 <= uend and words[uq >> _U3] == run:
                uq += _U8
            while uq < uend and S[uq] == pv:
                uq += _U1
            q = np.int64(uq)
            v = S[uq]  # LIGHT at the row's end
            if prev >= SEEN:
                lpos = q - 1
            if v == LIGHT and prev in (DARK, SEEN) and q - 1 != outer_at:
                p0, start, hole = q - 1, 0, True  # a hole's border, from the light pixel on its right
            elif q < end and v == DARK and prev == LIGHT:
                p0, start, hole = q, 4, False  # an outer border, from the light pixel on its left
            elif q < end:
                prev = v
                q += 1
                continue
            else:
                break
            parent = -1
            if hole and lpos >= 0:  # the hole of the last border met, or of the region whose hole that one is
                lnbd = owner[lpos] - first
                parent = lnbd if info[first + lnbd, 2] == 0 else info[first + lnbd, 3]
            if ni >= info.shape[0]:
                info = _grow(info, ni + 1)
            info[ni, 0], info[ni, 2], info[ni, 3] = npts, 1 if hole else 0, parent
            pts, n_after = _follow(S, owner, p0, start, ws, ni, pts, npts, d)
            info[ni, 1] = n_after - npts
            npts = n_after
            ni += 1
            lpos = p0
            if not hole:
                outer_at = p0
            if q >= end:
                break
            prev = S[q]
            q += 1
    return pts, npts, info, ni


@njit(cache=True, nogil=True)
def _ordered(pts, info, i0, i1, out_pts, n_out, starts, s0, hier, h0):
    """Border ``i0:i1`` of ``info`` (one window's, as ``_trace`` found them) written in OpenCV's order: points
    into ``out_pts`` from row ``n_out``, offsets into ``starts`` from ``s0`` (``starts[s0]`` = ``n_out``), and the
    hierarchy, indexing this window's contours, into ``hier`` from row ``h0``. Returns the points written."""
    n = i1 - i0
    last_hole = np.full(n, -1, np.int64)  # each outer border's holes: a chain from the last found
    prev_hole = np.full(n, -1, np.int64)
    for k in range(n):
        if info[i0 + k, 2] == 1:
            par = info[i0 + k, 3]
            prev_hole[k] = last_hole[par]
            last_hole[par] = k
    pos = np.empty(n, np.int64)  # each border's place in the output
    j = 0
    for k in range(n - 1, -1, -1):
        if info[i0 + k, 2] == 0:
            pos[k] = j
            j += 1
            h = last_hole[k]
            while h != -1:
                pos[h] = j
                j += 1
                h = prev_hole[h]
    order = np.empty(n, np.int64)
    for k in range(n):
        order[pos[k]] = k
    m = n_out
    for j in range(n):
        k = order[j]
        a, c = info[i0 + k, 0], info[i0 + k, 1]
        out_pts[m:m + c] = pts[a:a + c]
        starts[s0 + j] = m
        m += c
    starts[s0 + n] = m
    prev_outer = -1
    for j in range(n):
        k = order[j]
        row = h0 + j
        if info[i0 + k, 2] == 0:
            hier[row, 0], hier[row, 1], hier[row, 3] = -1, prev_outer, -1
            hier[row, 2] = pos[last_hole[k]] if last_hole[k] != -1 else -1
            if prev_outer != -1:
                hier[h0 + prev_outer, 0] = j
            prev_outer = j
        else:
            par = info[i0 + k, 3]
            hier[row, 3] = pos[par]
            hier[row, 2] = -1
            hier[row, 1] = j - 1 if j > pos[par] + 1 else -1  # the hole before, unless it is the first
            hier[row, 0] = j + 1 if j + 1 < n and info[i0 + order[j + 1], 2] == 1 else -1
    return m - n_out


@njit(cache=True, nogil=True)
def windows_contours(gray, wins, thrs, words, owner):
    """The contours of several windows of ``gray`` (``wins`` (n, 4): x0, y0, x1, y1), window ``i`` segmented at
    ``thrs[i]``: (pts (N, 2) int32, in each window's own coordinates; starts (C + 1,): contour ``k`` is
    ``pts[starts[k]:starts[k + 1]]``; hier (C, 4) int32, each window's indexing its own contours; first (n + 1,):
    window ``i``'s contours are ``first[i]:first[i + 1]``), as ``findContours`` gives each window's. ``words``,
    ``owner``: scratch for the largest window (``scratch``)."""
    n = wins.shape[0]
    pts = np.empty((1024, 2), np.int32)
    info = np.empty((64, 4), np.int64)
    npts = ni = 0
    first = np.zeros(n + 1, np.int64)
    for i in range(n):
        pts, npts, info, ni = _trace(gray, thrs[i], wins[i, 0], wins[i, 1], wins[i, 2], wins[i, 3], words, owner,
                                     pts, npts, info, ni)
        first[i + 1] = ni
    out = np.empty((npts, 2), np.int32)
    starts = np.empty(ni + 1, np.int64)
    hier = np.empty((ni, 4), np.int32)
    m = 0
    for i in range(n):
        a, b = first[i], first[i + 1]
        if b > a:
            m += _ordered(pts, info, a, b, out, m, starts, a, hier, a)
    starts[ni] = m
    return out, starts, hier, first


_local = threading.local()  # each thread's scratch (a photograph's thresholds are segmented side by side)


def scratch(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """This thread's scratch for ``windows_contours`` in an h x w image (enough for any window of it), grown when
    an image is larger."""
    need = (h + 2) * (w + 2) + 16
    owner = getattr(_local, "owner", None)
    if owner is None or owner.shape[0] < need:
        _local.words = np.zeros(need // 8 + 2, np.uint64)
        _local.owner = owner = np.empty(need, np.int32)
    return _local.words, owner


def read_only(gray: np.ndarray) -> np.ndarray:
    """``gray`` as every compiled function of the detector takes an image: read-only (a view of a writable one).
    Numba compiles a function once for each kind of array, and a writable array is another kind than a read-only
    one; an agent's received images are read-only, so a photograph is handed over read-only too, and each
    function is compiled once."""
    if gray.flags.writeable:
        gray = gray.view()
        gray.flags.writeable = False
    return gray


def segment(gray: np.ndarray, wins: np.ndarray, thrs: np.ndarray):
    """``windows_contours`` with this thread's scratch."""
    return windows_contours(read_only(gray), wins, thrs, *scratch(*gray.shape))


def find_contours(gray: np.ndarray, thr: float, win: tuple[int, int, int, int] | None = None):
    """The contours of ``gray`` (or of its window ``win``: x0, y0, x1, y1) segmented at ``thr``: (pts, starts,
    hier) as ``windows_contours`` gives one window's."""
    h, w = gray.shape
    wins = np.array([win if win is not None else (0, 0, w, h)], np.int64)
    pts, starts, hier, _ = segment(gray, wins, np.array([float(thr)]))
    return pts, starts, hier
