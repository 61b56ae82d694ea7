"""The agent's per-frame arithmetic compiled with Numba: Kalman bank, gating, track lifecycle, and the whole frame
(``agent_frame``: odometry, rotation, the three trackers, the swarm rules, whose equations are compiled in
``agent.rules``, one function each).

The tests hold the Kalman bank to ``FilterpyBank``, the gating to numpy's inverse (the
line-of-sight covariance is ``perception.noise.los_cov``), the one-call frame to its stages called one by one; the
track lifecycle (hits, misses, duplicate merging) is tested through the tracker's behaviour. In a crowd every
agent's Python call runs cold (the other processes ran in between on the same two cores): ~200 small numpy
operations a frame cost ~1.3 ms of CPU where a compiled pass over the same numbers takes a few tens of µs, and the
~40 Python calls that were left around the compiled stages still cost ~100 µs at 100 MAVs. So a frame is one call.
The assignment itself stays with ``scipy.optimize.linear_sum_assignment`` wherever the gates leave a choice
(``unique_pairs`` answers where they leave none; at 100 MAVs one frame in ten): the compiled frame calls it in
object mode (``assignment``).

Numba caches the compiled code (``cache=True``, in ``mavswarm.jit``'s folder); ``warm_up()`` compiles everything once
(the launcher calls it before starting agents, so 27 processes do not compile at the same time).
"""

from __future__ import annotations

import numpy as np
from numba import objmode
from scipy.optimize import linear_sum_assignment

from mavswarm import jit
from mavswarm.agent import rules
from mavswarm.jit import njit
from mavswarm.perception import checks, measure
from mavswarm.perception.circle import circle_image_centre, circle_pose, pattern_pose
from mavswarm.perception.noise import los_cov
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


# A tracker's constants as its compiled frame reads them (``Tracker.record``): one record, one argument.
TRACKER = np.dtype([("range_coeff", np.float64), ("sigma_bearing", np.float64), ("min_sigma", np.float64),
                    ("gate_chi2", np.float64), ("merge_d2", np.float64), ("init_speed_var", np.float64),
                    ("confirm_hits", np.int64), ("tentative_misses", np.int64), ("max_misses", np.int64)], align=True)
_BIG = 1e9  # the assignment's price of a pair outside the gate


def assignment(d2: np.ndarray, gate_chi2: float) -> tuple[np.ndarray, np.ndarray]:
    """(tracks, detections) paired within the gate by ``linear_sum_assignment`` on the gated squared distances
    (T, M): where some track or detection gates two and ``unique_pairs`` leaves the choice to the solver."""
    rows, cols = linear_sum_assignment(np.where(d2 <= gate_chi2, d2, _BIG))
    ok = d2[rows, cols] <= gate_chi2
    return rows[ok].astype(np.int64), cols[ok].astype(np.int64)


@njit(cache=True)
def track(x, P, F, Q, rel, own_p, own_v, extra, extra_z, has_extra, ids, hits, misses, confirmed, next_id, prm):
    """A tracker's whole frame for tracks x (T, 6), P (T, 6, 6) and detections ``rel`` (M, 3) relative to the MAV
    at odometry position ``own_p``, velocity ``own_v``: ``track_frame`` (``correct`` after the solver,
    ``assignment``, where the gates leave a choice), then ``_kept_and_born``. ``prm`` is ``Tracker.record``.
    Returns the tracks' (x, P, ids, hits, misses, confirmed, extra, next_id): the arrays given where none was
    dropped or born."""
    p = prm[0]
    T, M = x.shape[0], rel.shape[0]
    if T == 0 and M == 0:
        return x, P, ids, hits, misses, confirmed, extra, next_id
    if T:
        keep, used, z, d2, R_t, k = track_frame(x, P, F, Q, rel, own_p, p.range_coeff, p.sigma_bearing, p.min_sigma,
                                                p.gate_chi2, extra, extra_z, has_extra, ids, hits, misses, confirmed,
                                                p.confirm_hits, p.tentative_misses, p.max_misses, p.merge_d2)
        if k < 0:
            gate_chi2 = p.gate_chi2
            with objmode(rows="int64[:]", cols="int64[:]"):
                rows, cols = assignment(d2, gate_chi2)
            keep = correct(x, P, rows, cols, z, R_t, extra, extra_z, has_extra, ids, hits, misses, confirmed, used,
                           p.confirm_hits, p.tentative_misses, p.max_misses, p.merge_d2)
    else:
        keep, used = np.zeros(0, np.bool_), np.zeros(M, np.bool_)
        z = np.empty((M, 3))
        for m in range(M):
            for a in range(3):
                z[m, a] = rel[m, a] + own_p[a]
    return _kept_and_born(x, P, ids, hits, misses, confirmed, extra, next_id, keep, used, z, rel, own_v, extra_z,
                          has_extra, p)


@njit(cache=True)
def _kept_and_born(x, P, ids, hits, misses, confirmed, extra, next_id, keep, used, z, rel, own_v, extra_z, has_extra, p):
    """The tracks that ``keep`` keeps, in order, then a tentative track born at each detection not ``used`` (at z,
    moving with the MAV, with the detection's line-of-sight noise and ``init_speed_var`` on its velocity)."""
    T, M = x.shape[0], rel.shape[0]
    kept = 0
    for t in range(T):
        if keep[t]:
            kept += 1
    born = 0
    for m in range(M):
        if not used[m]:
            born += 1
    if kept == T and born == 0:
        return x, P, ids, hits, misses, confirmed, extra, next_id
    n = kept + born
    x2, P2 = np.zeros((n, 6)), np.zeros((n, 6, 6))
    ids2, hits2, misses2 = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    confirmed2, extra2 = np.empty(n, np.bool_), np.empty(n)
    R0 = np.empty((3, 3))
    j = 0
    for t in range(T):
        if keep[t]:
            x2[j] = x[t]
            P2[j] = P[t]
            ids2[j], hits2[j], misses2[j], confirmed2[j], extra2[j] = ids[t], hits[t], misses[t], confirmed[t], extra[t]
            j += 1
    for m in range(M):
        if used[m]:
            continue
        los_cov(rel[m, 0], rel[m, 1], rel[m, 2], p.range_coeff, p.sigma_bearing, p.min_sigma, R0)
        for a in range(3):
            x2[j, a] = z[m, a]
            x2[j, 3 + a] = own_v[a]
            P2[j, 3 + a, 3 + a] = p.init_speed_var
            for b in range(3):
                P2[j, a, b] = R0[a, b]
        ids2[j], hits2[j], misses2[j], confirmed2[j] = next_id, 1, 0, p.confirm_hits <= 1
        extra2[j] = extra_z[m] if has_extra else 0.0
        next_id += 1
        j += 1
    return x2, P2, ids2, hits2, misses2, confirmed2, extra2, next_id


@njit(cache=True)
def target_step(x, P, F, Q, has_rel, rel, own_p, R, misses, max_misses):
    """The target filter's frame (x (1, 6) or (0, 6) without a target yet, P): predicted, and updated with ``rel``
    (3,), the goal relative to the MAV, when ``has_rel``; born at the first one, still and of noise R (3, 3),
    dropped after ``max_misses`` frames without one. Returns (x, P, misses)."""
    has = x.shape[0] == 1
    if not has_rel:
        if has:
            predict(x, P, F, Q)
        misses += 1
        if has and misses > max_misses:
            return np.zeros((0, 6)), np.zeros((0, 6, 6)), misses
        return x, P, misses
    if has:
        predict_update_one(x, P, F, Q, rel, own_p, R)
        return x, P, 0
    x, P = np.zeros((1, 6)), np.zeros((1, 6, 6))
    for a in range(3):
        x[0, a] = rel[a] + own_p[a]
        P[0, 3 + a, 3 + a] = 1.0
        for b in range(3):
            P[0, a, b] = R[a, b]
    return x, P, 0


@njit(cache=True)
def odometry(R, v, v_prev, p_odom, dt, nb_body, ob_body, tg_body):
    """A frame's first stage: the odometry position integrated by the trapezoidal rule (an end-point rule would
    bias every track's velocity by dt / 2 and feed the MAV's own acceleration back through the damper of eq. 3),
    and the body-frame detections turned into the local level frame by the MAV's attitude R (3, 3):
    rel_local = R rel_body (row-wise rel @ R^T, through BLAS as numpy's ``@``). Returns (p_odom, nb, ob, tg)."""
    p = np.empty(3)
    for a in range(3):
        p[a] = p_odom[a] + 0.5 * (v_prev[a] + v[a]) * dt
    Rt = R.T
    nb = np.dot(np.ascontiguousarray(nb_body), Rt) if nb_body.shape[0] else np.zeros((0, 3))
    ob = np.dot(np.ascontiguousarray(ob_body), Rt) if ob_body.shape[0] else np.zeros((0, 3))
    return p, nb, ob, np.dot(R, np.ascontiguousarray(tg_body))


@njit(cache=True)
def act(nx, nconf, nids, nhits, nextra, ox, oconf, oids, ohits, oextra, tx, p_odom, v, lead_s, has_H, H_prev, prm):
    """A frame's last stage, from the filters to the setpoint: the confirmed neighbours and obstacles relative to
    the MAV (``view``), the target's (L_ig, dL_ig), each position carried ``lead_s`` ahead on its relative velocity
    (when the setpoint starts to act: pipelined lockstep's frame, a camera pipeline's delay; the velocities stay
    as measured: the form measured to keep sim1's and sim2's margins, docs/rules.md), the flight direction
    (``rules.heading``) and eqs. (2)-(11) (``rules.swarm_force``). Returns (the (5, 3) rows of ``swarm_force``,
    the flight direction's (has_H, H), the neighbours' view (ids, rel, vrel, hits, extra) as measured)."""
    ids, L0, dL, hits, extra = view(nx, nconf, nids, nhits, nextra, p_odom, v)
    _, orel, ovrel, _, radius = view(ox, oconf, oids, ohits, oextra, p_odom, v)
    L_oi, dL_oi = -orel, -ovrel  # obstacle -> MAV
    has_goal = tx.shape[0] == 1
    L_ig, dL_ig = np.zeros(3), np.zeros(3)
    if has_goal:
        for a in range(3):
            L_ig[a] = tx[0, a] - p_odom[a]
            dL_ig[a] = tx[0, 3 + a] - v[a]
    L = L0
    if lead_s > 0.0:
        L = L0 + lead_s * dL
        L_oi = L_oi + lead_s * dL_oi
        if has_goal:
            L_ig = L_ig + lead_s * dL_ig
    has_H, H = rules.heading(v, has_H, H_prev, prm[0])
    rows = rules.swarm_force(L, dL, has_goal, L_ig, dL_ig, L_oi, dL_oi, radius, has_H, H, v, prm)
    return rows, has_H, H, ids, L0, dL, hits, extra


@njit(cache=True)
def agent_frame(R, v, v_prev, p_odom, dt, nb_body, ob_body, ob_radius, has_tg, tg_body, models,
                nx, nP, nids, nhits, nmisses, nconf, nextra, n_next, nprm,
                ox, oP, oids, ohits, omisses, oconf, oextra, o_next, oprm,
                tx, tP, t_misses, t_R, t_max_misses, lead_s, has_H, H_prev, rprm):
    """An agent's frame (``SwarmAgent.step``) in one call: ``odometry``; the neighbours' and the obstacles' ``track``
    and the ``target_step`` (``models`` (3, 2, 6, 6): each one's (F, Q) for this dt); ``act``. Returns the new
    state (p_odom, the neighbours' and obstacles' tracks as ``track`` gives them, the target's (x, P, misses), the
    flight direction's (has_H, H)) and ``act``'s rows and view."""
    p, nb, ob, tg = odometry(R, v, v_prev, p_odom, dt, nb_body, ob_body, tg_body)
    _NO = np.zeros(0)
    nx, nP, nids, nhits, nmisses, nconf, nextra, n_next = track(
        nx, nP, models[0, 0], models[0, 1], nb, p, v, nextra, _NO, False, nids, nhits, nmisses, nconf, n_next, nprm)
    ox, oP, oids, ohits, omisses, oconf, oextra, o_next = track(
        ox, oP, models[1, 0], models[1, 1], ob, p, v, oextra, ob_radius, True, oids, ohits, omisses, oconf, o_next, oprm)
    tx, tP, t_misses = target_step(tx, tP, models[2, 0], models[2, 1], has_tg, tg, p, t_R, t_misses, t_max_misses)
    rows, has_H, H, ids, L, dL, hits, extra = act(nx, nconf, nids, nhits, nextra, ox, oconf, oids, ohits, oextra, tx,
                                                 p, v, lead_s, has_H, H_prev, rprm)
    return (p, nx, nP, nids, nhits, nmisses, nconf, nextra, n_next, ox, oP, oids, ohits, omisses, oconf, oextra, o_next,
            tx, tP, t_misses, has_H, H, rows, ids, L, dL, hits, extra)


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
    z = np.ones((1, 3)) * 2.0
    own = np.zeros(3)
    # what the filterpy backend calls from Python around filterpy's filters (its stages ``odometry`` and ``act``
    # below); the compiled frame's own stages (predict, track_frame, ...) are compiled as part of it
    d2, R_t, S_inv = gate(x, P, z, own, 0.01, 1e-3, 0.01)
    ids, hits, misses = np.arange(2, dtype=np.int64), np.ones(2, np.int64), np.zeros(2, np.int64)
    lifecycle(x, ids, hits, misses, np.zeros(2, np.bool_), np.ones(2, np.bool_), 3, 2, 8, 0.01)
    unique_pairs(d2, 16.0, np.empty(1, np.int64), np.empty(1, np.int64))
    # the agent's frame, with the types its node gives it: every array C-contiguous and writable, the models read-only
    # (the tracker's cached models are: a type of their own to Numba)
    models = np.array([[np.eye(6), np.eye(6) * 0.01]] * 3)
    models.setflags(write=False)
    prm = np.zeros(1, TRACKER)
    prm["gate_chi2"], prm["confirm_hits"], prm["max_misses"] = 16.0, 3, 8
    none_int, none_bool = np.zeros(0, np.int64), np.zeros(0, np.bool_)
    frame = [np.eye(3), np.ones(3), np.ones(3), np.zeros(3), 0.03, np.ones((2, 3)), np.ones((1, 3)), np.ones(1), True,
             np.ones(3), models]
    tracks = [np.zeros((0, 6)), np.zeros((0, 6, 6)), none_int, none_int, none_int, none_bool, np.zeros(0), 1, prm]
    for _ in range(2):  # born, then tracked
        out = agent_frame(*frame, *tracks, *tracks, np.zeros((0, 6)), np.zeros((0, 6, 6)), 0, np.eye(3), 30, 0.03, False,
                          np.zeros(3), rules.Rules.of(rules.RuleParams()))
        tracks = [*out[1:9], prm]
    odometry(*frame[:6], frame[6], frame[9])  # the filterpy backend's stages
    n, o = out[1:9], out[9:17]
    act(n[0], n[5], n[2], n[3], n[6], o[0], o[5], o[2], o[3], o[6], out[17], own, own, 0.0, False, own,
        rules.Rules.of(rules.RuleParams()))
    circle_pose(np.diag([1.0, 1.0, -0.01]), 0.1, np.zeros((2, 3)), np.zeros((2, 3)))  # the image detector's
    pattern_pose(1.0, 1.0, 2.0, 1.0, 0.1, np.eye(3), 0.1, 0.4, 0.0, 0.0, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2))
    if detector:
        checks.warm_up()  # the image detector's tests and measurement
    mav_centres(np.zeros((2, 2, 3)), np.eye(3)[:2], np.zeros(2), 0.3, 0.15, 0.3)  # the rig's patterns to MAVs
    circle_image_centre(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]), 0.1)
    rules.warm_up()
