"""The pose of a circle from its image: WhyCon's pattern (a white disc in a black ring) seen as an ellipse
is the cone's section by the pattern's plane; from the cone and the known radius, the circle's centre and
normal (two solutions, mirror images about the line of sight). Compiled: the detector runs it for every
candidate pattern of every frame."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def circle_pose(Q, radius, centres, normals):
    """``perception.detector.circle_pose`` compiled (the tests hold the two equal): the two circles of ``radius``
    whose image is the conic ``Q`` (3, 3), normalized coordinates; centres and normals (2, 3) written in
    place, normals towards the camera. Returns False when Q is no ellipse's cone."""
    qmax = np.abs(Q).max()
    if not qmax > 0.0:
        return False
    Qn = Q / qmax
    w, V = np.linalg.eigh(Qn)
    npos = (w[0] > 0) + (w[1] > 0) + (w[2] > 0)
    if npos == 1:  # two eigenvalues of one sign: make them the positive ones
        w = -w[::-1].copy()
        V = V[:, ::-1].copy()
    elif npos != 2:
        return False
    l3, l2, l1 = -w[0], w[1], w[2]
    if not (l3 > 0.0 and l2 > 0.0):
        return False
    sa = math.sqrt(max(l1 - l2, 0.0) / (l1 + l3))
    sc = math.sqrt((l2 + l3) / (l1 + l3))
    e1, e2, e3 = V[:, 2], V[:, 1], V[:, 0]
    for k in range(2):
        sign = 1.0 if k == 0 else -1.0
        n = sign * sa * e1 + sc * e3
        n = n / math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        p = e2 - (e2[0] * n[0] + e2[1] * n[1] + e2[2] * n[2]) * n
        p = p / math.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2])
        q = np.array([n[1] * p[2] - n[2] * p[1], n[2] * p[0] - n[0] * p[2], n[0] * p[1] - n[1] * p[0]])
        Qp, Qq, Qnn = Qn @ p, Qn @ q, Qn @ n
        alpha = 0.5 * ((p * Qp).sum() + (q * Qq).sum())
        s0, t0 = -(p * Qnn).sum() / alpha, -(q * Qnn).sum() / alpha
        rho2 = s0 * s0 + t0 * t0 - (n * Qnn).sum() / alpha
        d = radius / math.sqrt(max(rho2, 1e-300))
        c = d * (n + s0 * p + t0 * q)
        if c[2] < 0:
            c = -c
        if (n * c).sum() >= 0:
            n = -n
        for j in range(3):
            centres[k, j] = c[j]
            normals[k, j] = n[j]
    return True
