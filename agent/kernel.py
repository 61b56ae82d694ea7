"""The agent's per-frame tracking arithmetic compiled with Numba: Kalman bank, gating, track lifecycle (the swarm
rules are compiled in ``agent.rules``, one function per equation).

The tests hold the Kalman bank to ``FilterpyBank``, the gating to numpy's inverse (the
line-of-sight covariance is ``perception.noise.los_cov``); the track lifecycle (hits, misses,
duplicate merging) is tested through the tracker's behaviour. A 27-MAV crowd makes every agent run ~200 small numpy
operations per camera frame, and on two shared cores each of them runs cold (the other 26 processes ran
in between): ~1.3 ms of CPU per frame where a compiled pass over the same numbers takes a few tens of µs.
The assignment itself stays with ``scipy.optimize.linear_sum_assignment`` wherever the gates leave a choice
(``unique_pairs`` answers where they leave none); a tracker frame is one call, ``track_frame`` (two, ``predict_gate``
and ``correct``, around the solver).

Numba caches the compiled code (``cache=True``, in ``mavswarm.jit``'s folder); ``warm_up()`` compiles everything once
(the launcher calls it before starting agents, so 27 processes do not compile at the same time).
"""

from __future__ import annotations

import numpy as np

from mavswarm import jit
from mavswarm.agent import rules
from mavswarm.jit import njit
from mavswarm.perception import checks, measure
from mavswarm.perception.circle import circle_image_centre, circle_pose, pattern_pose
from mavswarm.perception.noise import los_cov, los_covariances
from mavswarm.perception.vision import mav_centres


@njit(cache=True)
def _inv3(A, out):
    """Inverse of a symmetric positive definite (3, 3) ``A`` into ``out`` (adjugate / determinant)."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    inv = 1.0 / det
    out[0, 0] = c00 * inv
    out[1, 0] = c01 * inv
    out[2, 0] = c02 * inv
    out[0, 1] = (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) * inv
    out[1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) * inv
    out[2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) * inv
    out[0, 2] = (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) * inv
    out[1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) * inv
    out[2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) * inv


@njit(cache=True)
def _sandwich(A, P, tmp, out):
    """out = A P A^T for (6, 6) matrices (tmp, out: scratch (6, 6), neither aliasing P)."""
    for a in range(6):
        for b in range(6):
            s = 0.0
            for k in range(6):
                s += A[a, k] * P[k, b]
            tmp[a, b] = s
    for a in range(6):
        for b in range(6):
            s = 0.0
            for k in range(6):
                s += tmp[a, k] * A[b, k]
            out[a, b] = s


@njit(cache=True)
def predict(x, P, F, Q):
    """In place for every track: x = F x, P = F P F^T + Q; x (T, 6), P (T, 6, 6)."""
    xn = np.empty(6)
    tmp = np.empty((6, 6))
    FPF = np.empty((6, 6))
    for t in range(x.shape[0]):
        for a in range(6):
            s = 0.0
            for b in range(6):
                s += F[a, b] * x[t, b]
            xn[a] = s
        x[t, :] = xn
        _sandwich(F, P[t], tmp, FPF)
        for a in range(6):
            for b in range(6):
                P[t, a, b] = FPF[a, b] + Q[a, b]


@njit(cache=True)
def gate(x, P, z, own_p, range_coeff, sigma_bearing, min_sigma):
    """Squared Mahalanobis distances (T, M) of detections z (M, 3) to the tracks' predicted positions, with
    each track's line-of-sight noise R_t (T, 3, 3) and inverse innovation covariance S_inv (T, 3, 3)."""
    T, M = x.shape[0], z.shape[0]
    R_t = np.empty((T, 3, 3))
    S_inv = np.empty((T, 3, 3))
    S = np.empty((3, 3))
    d2 = np.empty((T, M))
    for t in range(T):
        los_cov(x[t, 0] - own_p[0], x[t, 1] - own_p[1], x[t, 2] - own_p[2], range_coeff, sigma_bearing, min_sigma, R_t[t])
        for a in range(3):
            for b in range(3):
                S[a, b] = P[t, a, b] + R_t[t, a, b]
        _inv3(S, S_inv[t])
        for m in range(M):
            y0, y1, y2 = z[m, 0] - x[t, 0], z[m, 1] - x[t, 1], z[m, 2] - x[t, 2]
            Si = S_inv[t]
            d2[t, m] = (y0 * (Si[0, 0] * y0 + Si[0, 1] * y1 + Si[0, 2] * y2)
                        + y1 * (Si[1, 0] * y0 + Si[1, 1] * y1 + Si[1, 2] * y2)
                        + y2 * (Si[2, 0] * y0 + Si[2, 1] * y1 + Si[2, 2] * y2))
    return d2, R_t, S_inv


@njit(cache=True)
def _update_track(x, P, t, z0, z1, z2, R, K, IKH, tmp, out, S, S_inv):
    """``update`` of track ``t`` with the measurement (z0, z1, z2) of noise R (3, 3) (the rest: scratch)."""
    for a in range(3):
        for b in range(3):
            S[a, b] = P[t, a, b] + R[a, b]
    _inv3(S, S_inv)
    for a in range(6):
        for b in range(3):
            s = 0.0
            for k in range(3):
                s += P[t, a, k] * S_inv[k, b]
            K[a, b] = s
    y0, y1, y2 = z0 - x[t, 0], z1 - x[t, 1], z2 - x[t, 2]
    for a in range(6):
        x[t, a] += K[a, 0] * y0 + K[a, 1] * y1 + K[a, 2] * y2
    for a in range(6):
        for b in range(6):
            IKH[a, b] = (1.0 if a == b else 0.0) - (K[a, b] if b < 3 else 0.0)
    _sandwich(IKH, P[t], tmp, out)
    for a in range(6):
        for b in range(6):
            kr = 0.0
            for k in range(3):
                kk = 0.0
                for l in range(3):
                    kk += R[k, l] * K[b, l]
                kr += K[a, k] * kk
            P[t, a, b] = out[a, b] + kr


@njit(cache=True)
def update(x, P, rows, z, R):
    """In place, Kalman update of tracks ``rows`` with position measurements z (K, 3) of noise R (K, 3, 3):
    K = P H^T (H P H^T + R)^-1, x += K (z - H x), Joseph form P = (I - K H) P (I - K H)^T + K R K^T."""
    K, IKH, tmp, out = np.empty((6, 3)), np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6))
    S, S_inv = np.empty((3, 3)), np.empty((3, 3))
    for j in range(rows.shape[0]):
        _update_track(x, P, rows[j], z[j, 0], z[j, 1], z[j, 2], R[j], K, IKH, tmp, out, S, S_inv)


@njit(cache=True)
def unique_pairs(d2, gate_chi2, rows, cols):
    """The (track, detection) pairs within the gate (``d2 <= gate_chi2``) when each track gates at most one
    detection and each detection at most one track: their number, written into ``rows``/``cols`` by track.
    -1 when some track or detection gates two (an assignment problem). Where it answers, this is what
    ``linear_sum_assignment`` on the gated costs keeps: every pair within the gate (leaving one out costs the
    out-of-gate price) and nothing else."""
    T, M = d2.shape
    taken = np.zeros(M, np.bool_)
    k = 0
    for t in range(T):
        c = -1
        for m in range(M):
            if d2[t, m] <= gate_chi2:
                if c >= 0 or taken[m]:
                    return -1
                c = m
        if c >= 0:
            taken[c] = True
            rows[k], cols[k] = t, c
            k += 1
    return k


@njit(cache=True)
def predict_gate(x, P, F, Q, rel, own_p, range_coeff, sigma_bearing, min_sigma, gate_chi2, rows, cols):
    """A tracker frame's first half for tracks x (T >= 1, 6), P: ``predict``; the detections ``rel`` (M, 3),
    relative to the MAV at odometry position ``own_p``, in the odometry frame (z); ``gate``; ``unique_pairs``
    into ``rows``/``cols`` (room for min(T, M)). Returns (z, d2, R_t, the pairs' number or -1)."""
    predict(x, P, F, Q)
    M = rel.shape[0]
    z = np.empty((M, 3))
    for m in range(M):
        for k in range(3):
            z[m, k] = rel[m, k] + own_p[k]
    d2, R_t, _ = gate(x, P, z, own_p, range_coeff, sigma_bearing, min_sigma)
    return z, d2, R_t, unique_pairs(d2, gate_chi2, rows, cols)


@njit(cache=True)
def correct(x, P, rows, cols, z, R_t, extra, extra_z, has_extra, ids, hits, misses, confirmed, used,
            confirm_hits, tentative_misses, max_misses, merge_d2):
    """A tracker frame's second half: ``update`` each assigned track ``rows[j]`` with detection ``cols[j]``
    (its line-of-sight noise ``R_t[rows[j]]``), filter its scalar attribute towards the detection's
    (``has_extra``: extra += 0.2 (extra_z - extra)), mark the detections ``used``; then ``lifecycle``, whose
    mask of tracks to keep it returns."""
    K, IKH, tmp, out = np.empty((6, 3)), np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6))
    S, S_inv = np.empty((3, 3)), np.empty((3, 3))
    hit = np.zeros(x.shape[0], np.bool_)
    for j in range(rows.shape[0]):
        t, c = rows[j], cols[j]
        _update_track(x, P, t, z[c, 0], z[c, 1], z[c, 2], R_t[t], K, IKH, tmp, out, S, S_inv)
        hit[t] = True
        used[c] = True
        if has_extra:
            extra[t] += 0.2 * (extra_z[c] - extra[t])
    return lifecycle(x, ids, hits, misses, confirmed, hit, confirm_hits, tentative_misses, max_misses, merge_d2)


@njit(cache=True)
def track_frame(x, P, F, Q, rel, own_p, range_coeff, sigma_bearing, min_sigma, gate_chi2, extra, extra_z, has_extra,
                ids, hits, misses, confirmed, confirm_hits, tentative_misses, max_misses, merge_d2):
    """A tracker frame in one call where the gates leave no choice: ``predict_gate``, then ``correct`` with its
    pairs. Returns (the mask of tracks to keep, the detections used, z, d2, R_t, the pairs' number); where some
    track or detection gates two (number -1) nothing is corrected and the mask is empty: the caller solves the
    assignment on d2 and calls ``correct``."""
    n = min(x.shape[0], rel.shape[0])
    rows, cols = np.empty(n, np.int64), np.empty(n, np.int64)
    used = np.zeros(rel.shape[0], np.bool_)
    z, d2, R_t, k = predict_gate(x, P, F, Q, rel, own_p, range_coeff, sigma_bearing, min_sigma, gate_chi2, rows, cols)
    if k < 0:
        return np.zeros(0, np.bool_), used, z, d2, R_t, k
    keep = correct(x, P, rows[:k], cols[:k], z, R_t, extra, extra_z, has_extra, ids, hits, misses, confirmed, used,
                   confirm_hits, tentative_misses, max_misses, merge_d2)
    return keep, used, z, d2, R_t, k


@njit(cache=True)
def lifecycle(x, ids, hits, misses, confirmed, t_hit, confirm_hits, tentative_misses, max_misses, merge_d2):
    """Count hits and misses (in place), confirm, and return the tracks to keep: within their miss limit and
    not the weaker (fewer hits, then younger) of two tracks closer than sqrt(merge_d2)."""
    T = ids.shape[0]
    keep = np.ones(T, np.bool_)
    for t in range(T):
        if t_hit[t]:
            hits[t] += 1
            misses[t] = 0
        else:
            misses[t] += 1
        if hits[t] >= confirm_hits:
            confirmed[t] = True
    # duplicates first (among all tracks), then the miss limits, as the numpy form does
    for a in range(T):
        for b in range(a + 1, T):
            d0, d1, d2 = x[a, 0] - x[b, 0], x[a, 1] - x[b, 1], x[a, 2] - x[b, 2]
            if d0 * d0 + d1 * d1 + d2 * d2 < merge_d2 and keep[a] and keep[b]:
                a_stronger = hits[a] > hits[b] or (hits[a] == hits[b] and -ids[a] >= -ids[b])
                keep[b if a_stronger else a] = False
    for t in range(T):
        limit = max_misses if confirmed[t] else tentative_misses
        if misses[t] > limit:
            keep[t] = False
    return keep


@njit(cache=True)
def view(x, confirmed, ids, hits, extra, own_p, own_v):
    """The confirmed tracks relative to the MAV at odometry position ``own_p`` and velocity ``own_v``: their
    (ids, positions x[:3] - own_p (M, 3), velocities x[3:] - own_v (M, 3), hits, extra), in one pass instead of
    five masked copies and two subtractions (in flight each numpy call runs cold: sim1, 27 agents, 28 us of the
    agent's thread a frame)."""
    n = 0
    for t in range(confirmed.shape[0]):
        if confirmed[t]:
            n += 1
    out_ids, out_hits, out_extra = np.empty(n, ids.dtype), np.empty(n, hits.dtype), np.empty(n)
    rel, vrel = np.empty((n, 3)), np.empty((n, 3))
    k = 0
    for t in range(confirmed.shape[0]):
        if confirmed[t]:
            out_ids[k], out_hits[k], out_extra[k] = ids[t], hits[t], extra[t]
            for a in range(3):
                rel[k, a] = x[t, a] - own_p[a]
                vrel[k, a] = x[t, 3 + a] - own_v[a]
            k += 1
    return out_ids, rel, vrel, out_hits, out_extra


@njit(cache=True)
def predict_update_one(x, P, F, Q, rel, own_p, R):
    """One filter (x (1, 6), P (1, 6, 6)), in place: ``predict``, then ``update`` with the measurement
    rel + own_p of noise R (3, 3): the target filter's frame in one call."""
    predict(x, P, F, Q)
    K, IKH, tmp, out = np.empty((6, 3)), np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6))
    S, S_inv = np.empty((3, 3)), np.empty((3, 3))
    _update_track(x, P, 0, rel[0] + own_p[0], rel[1] + own_p[1], rel[2] + own_p[2], R, K, IKH, tmp, out, S, S_inv)


# the image detector's kernels, about half of a cold compile: ``warm_up_all`` compiles them in a child process
DETECTOR_WARM_UP = "from mavswarm.perception import checks; checks.warm_up()"


def warm_up_all(also=None) -> None:
    """``warm_up()`` and ``also()`` (e.g. the world's kernels), with an empty cache and more than one core compiled
    on two: the image detector's kernels (``DETECTOR_WARM_UP``) in a child process while this one compiles the rest,
    then all loaded (``jit.beside``). With a warm cache this only loads them."""
    with jit.beside("checks.camera_frame", DETECTOR_WARM_UP) as split:
        if split:
            measure.warm_up()  # first: the detector's tests call it
            warm_up(detector=False)
        if also is not None:
            also()
    warm_up()


def warm_up(detector: bool = True) -> None:
    """Compile (or load from the cache) every kernel with the types the agent uses (``detector=False``: all but the
    image detector's tests and measurement, ``checks.warm_up``)."""
    x = np.zeros((2, 6))
    x[1, :3] = 1.0
    P = np.tile(np.eye(6), (2, 1, 1))
    F, Q = np.eye(6), np.eye(6) * 0.01
    F.setflags(write=False)  # the tracker's cached models are read-only: a type of their own to Numba
    Q.setflags(write=False)
    z = np.ones((1, 3)) * 2.0
    own = np.zeros(3)
    predict(x, P, F, Q)
    d2, R_t, S_inv = gate(x, P, z, own, 0.01, 1e-3, 0.01)
    update(x, P, np.zeros(1, np.int64), z, R_t[:1])
    ids, hits, misses = np.arange(2, dtype=np.int64), np.ones(2, np.int64), np.zeros(2, np.int64)
    lifecycle(x, ids, hits, misses, np.zeros(2, np.bool_), np.ones(2, np.bool_), 3, 2, 8, 0.01)
    rows, cols = np.empty(1, np.int64), np.empty(1, np.int64)  # the tracker's frame: both halves
    z, d2, R_t, k = predict_gate(x, P, F, Q, z - 1.0, own, 0.01, 1e-3, 0.01, 16.0, rows, cols)
    unique_pairs(d2, 16.0, rows, cols)
    correct(x, P, rows[:max(k, 0)], cols[:max(k, 0)], z, R_t, np.zeros(2), np.ones(1), True, ids, hits, misses,
            np.zeros(2, np.bool_), np.zeros(1, np.bool_), 3, 2, 8, 0.01)
    view(x, np.ones(2, np.bool_), ids, hits, np.zeros(2), own, own)
    predict_update_one(x[:1].copy(), P[:1].copy(), F, Q, own, own, np.eye(3))
    for has_extra in (False, True):
        track_frame(x, P, F, Q, z - 1.0, own, 0.01, 1e-3, 0.01, 16.0, np.zeros(2), np.ones(1), has_extra, ids, hits,
                    misses, np.zeros(2, np.bool_), 3, 2, 8, 0.01)
    los_covariances(z, 0.01, 1e-3, 0.01)
    circle_pose(np.diag([1.0, 1.0, -0.01]), 0.1, np.zeros((2, 3)), np.zeros((2, 3)))  # the image detector's
    pattern_pose(1.0, 1.0, 2.0, 1.0, 0.1, np.eye(3), 0.1, 0.4, 0.0, 0.0, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2))
    if detector:
        checks.warm_up()  # the image detector's tests and measurement
    mav_centres(np.zeros((2, 2, 3)), np.eye(3)[:2], np.zeros(2), 0.3, 0.15, 0.3)  # the rig's patterns to MAVs
    circle_image_centre(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]), 0.1)
    rules.warm_up()
