"""The agent's per-frame arithmetic compiled with Numba: Kalman bank, gating, track lifecycle, swarm rules.

The tests hold the Kalman bank to ``FilterpyBank``, the gating to ``agent.tracker.los_covariance`` and
numpy's inverse, and ``swarm_force`` to ``agent.rules.swarm_force``; the track lifecycle (hits, misses,
duplicate merging) is tested through the tracker's behaviour. A 27-MAV crowd makes every agent run ~200 small numpy
operations per camera frame, and on two shared cores each of them runs cold (the other 26 processes ran
in between): ~1.3 ms of CPU per frame where a compiled pass over the same numbers takes a few tens of µs.
The assignment itself stays with ``scipy.optimize.linear_sum_assignment``.

Numba caches the compiled code next to this file (``cache=True``); ``warm_up()`` compiles everything once
(the launcher calls it before starting agents, so 27 processes do not compile at the same time).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mavswarm.perception.circle import circle_pose


@njit(cache=True)
def los_cov(r0, r1, r2, range_coeff, sigma_bearing, min_sigma, out):
    """Measurement covariance along the line of sight (r0, r1, r2) into ``out`` (3, 3):
    R = s_r^2 u u^T + s_t^2 (I - u u^T), s_r = max(range_coeff r^2, min_sigma), s_t = max(r sigma_bearing,
    min_sigma, 1e-4)."""
    r = max(math.sqrt(r0 * r0 + r1 * r1 + r2 * r2), 1e-6)
    u = (r0 / r, r1 / r, r2 / r)
    sr = max(range_coeff * r * r, min_sigma)
    st = max(r * sigma_bearing, max(min_sigma, 1e-4))
    sr2, st2 = sr * sr, st * st
    for a in range(3):
        for b in range(3):
            uu = u[a] * u[b]
            out[a, b] = sr2 * uu + st2 * ((1.0 if a == b else 0.0) - uu)


@njit(cache=True)
def los_covariances(rel, range_coeff, sigma_bearing, min_sigma):
    """(M, 3) lines of sight -> (M, 3, 3) covariances (see ``los_cov``)."""
    out = np.empty((rel.shape[0], 3, 3))
    for k in range(rel.shape[0]):
        los_cov(rel[k, 0], rel[k, 1], rel[k, 2], range_coeff, sigma_bearing, min_sigma, out[k])
    return out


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
def update(x, P, rows, z, R):
    """In place, Kalman update of tracks ``rows`` with position measurements z (K, 3) of noise R (K, 3, 3):
    K = P H^T (H P H^T + R)^-1, x += K (z - H x), Joseph form P = (I - K H) P (I - K H)^T + K R K^T."""
    K = np.empty((6, 3))
    IKH = np.empty((6, 6))
    tmp = np.empty((6, 6))
    out = np.empty((6, 6))
    S = np.empty((3, 3))
    S_inv = np.empty((3, 3))
    for j in range(rows.shape[0]):
        t = rows[j]
        for a in range(3):
            for b in range(3):
                S[a, b] = P[t, a, b] + R[j, a, b]
        _inv3(S, S_inv)
        for a in range(6):
            for b in range(3):
                s = 0.0
                for k in range(3):
                    s += P[t, a, k] * S_inv[k, b]
                K[a, b] = s
        y0, y1, y2 = z[j, 0] - x[t, 0], z[j, 1] - x[t, 1], z[j, 2] - x[t, 2]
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
                        kk += R[j, k, l] * K[b, l]
                    kr += K[a, k] * kk
                P[t, a, b] = out[a, b] + kr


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
def _norm(a0, a1, a2):
    return math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)


@njit(cache=True)
def _keep_clear(f, L, d_close):
    """``agent.rules.keep_clear`` in place on ``f`` (3,): its components towards the neighbours nearer than
    ``d_close`` taken out, nearest first."""
    m = L.shape[0]
    dist = np.empty(m)
    for j in range(m):
        dist[j] = _norm(L[j, 0], L[j, 1], L[j, 2])
    for j in np.argsort(dist, kind="mergesort"):
        d = dist[j]
        if d >= d_close or d <= 1e-9:
            continue
        t = (f[0] * L[j, 0] + f[1] * L[j, 1] + f[2] * L[j, 2]) / d
        if t > 0.0:
            for k in range(3):
                f[k] -= t * L[j, k] / d


@njit(cache=True)
def swarm_force(L, dL, has_goal, L_ig, dL_ig, L_oi, dL_oi, radius, has_H, H, prm, prioritized, v):  # noqa: C901 - eqs. (2)-(11) in one compiled loop; one function per equation is issue 20's item 2
    """Eqs. (2)-(11), as ``agent.rules.swarm_force``: returns (5, 3) rows f_ind, f_goal, f_obs, f_swarm,
    accel. ``prm`` = (a, b, c, Kd, Dd, Lr, Kg, Dg, ao, bo, Ko, Do, a_max, goal_arrival_radius, n_ref, d_close,
    relative rule 0/1, obstacle_radial, min_speed, keep_clear 0/1); ``v`` (3,) the MAV's velocity."""
    a, b, c, Kd, Dd, Lr = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    Kg, Dg, ao, bo, Ko, Do = prm[6], prm[7], prm[8], prm[9], prm[10], prm[11]
    a_max, arrival, n_ref, d_close = prm[12], prm[13], prm[14], prm[15]
    out = np.zeros((5, 3))
    close = np.zeros(3)
    rest = np.zeros(3)
    m = L.shape[0]
    for j in range(m):
        dist = _norm(L[j, 0], L[j, 1], L[j, 2])
        e = 1.0 / (math.exp(a * dist - b) + c) + 1.0 / (math.exp(0.5 * a * dist - b) + c)  # eq. (4)
        for k in range(3):
            f = e * (Kd * (dist - Lr) * L[j, k] + Dd * dL[j, k])  # eq. (3)
            if dist < d_close:
                close[k] += f
            else:
                rest[k] += f
    if n_ref > 0 and m > n_ref:
        for k in range(3):
            rest[k] *= n_ref / m
    goal = np.zeros(3)
    if has_goal:  # eq. (5) with arrival
        n = _norm(L_ig[0], L_ig[1], L_ig[2])
        scale = max(n, arrival)
        for k in range(3):
            goal[k] = Kg * (L_ig[k] / scale if scale > 1e-9 else 0.0) + Dg * dL_ig[k]
    obs = np.zeros(3)
    relative, radial, min_speed = prm[16] > 0.5, prm[17], prm[18]
    for o in range(L_oi.shape[0] if relative else 0):  # agent.rules.f_obstacles_relative
        Lx, Ly, Lz = L_oi[o, 0], L_oi[o, 1], L_oi[o, 2]
        dx, dy, dz = dL_oi[o, 0], dL_oi[o, 1], dL_oi[o, 2]
        nL = max(_norm(Lx, Ly, Lz), 1e-12)
        e = bo * math.exp(ao * (nL - radius[o]))  # eq. (7)
        F0, F1, F2 = Ko * Lx + Do * dx, Ko * Ly + Do * dy, Ko * Lz + Do * dz  # eq. (10)
        nF = _norm(F0, F1, F2)
        kappa = radial * min(1.0, _norm(v[0] - dx, v[1] - dy, v[2] - dz))
        s_rel = _norm(dx, dy, dz)
        if s_rel >= min_speed:
            h0, h1, h2 = dx / s_rel, dy / s_rel, dz / s_rel
            delta = 1.0 - (Lx * h0 + Ly * h1 + Lz * h2) / nL  # eq. (8) with the relative course
            c0, c1, c2 = h1 * F2 - h2 * F1, h2 * F0 - h0 * F2, h0 * F1 - h1 * F0
            l0, l1, l2 = c1 * h2 - c2 * h1, c2 * h0 - c0 * h2, c0 * h1 - c1 * h0  # eq. (9)
            n_lat = _norm(l0, l1, l2)
            if n_lat <= 1e-6 * max(nF, 1e-12):
                if kappa == 0.0:
                    l0, l1, l2, n_lat = F0, F1, F2, nF
                else:  # head-on: step aside, horizontally where possible
                    s0, s1, s2 = h1, -h0, 0.0  # H x z
                    if _norm(s0, s1, s2) < 1e-6:
                        s0, s1, s2 = 0.0, h2, -h1  # H x x
                    n_s = _norm(s0, s1, s2)
                    l0, l1, l2, n_lat = s0 / n_s, s1 / n_s, s2 / n_s, 1.0
        else:
            delta, l0, l1, l2, n_lat = 1.0, F0, F1, F2, nF
        if n_lat <= 1e-12:
            l0, l1, l2, n_lat = Lx, Ly, Lz, nL
        u0, u1, u2 = l0 / n_lat + kappa * Lx / nL, l1 / n_lat + kappa * Ly / nL, l2 / n_lat + kappa * Lz / nL
        nu = _norm(u0, u1, u2)
        if nu > 1e-12:
            obs[0] += delta * e * u0 / nu
            obs[1] += delta * e * u1 / nu
            obs[2] += delta * e * u2 / nu
    for o in range(0 if relative else L_oi.shape[0]):
        d = _norm(L_oi[o, 0], L_oi[o, 1], L_oi[o, 2]) - radius[o]
        e = bo * math.exp(ao * d)  # eq. (7)
        F0 = Ko * L_oi[o, 0] + Do * dL_oi[o, 0]  # eq. (10)
        F1 = Ko * L_oi[o, 1] + Do * dL_oi[o, 1]
        F2 = Ko * L_oi[o, 2] + Do * dL_oi[o, 2]
        nF = _norm(F0, F1, F2)
        if not has_H:  # no flight direction yet: delta = 1, push along F_io
            s = e / max(nF, 1e-12)
            obs[0] += s * F0
            obs[1] += s * F1
            obs[2] += s * F2
            continue
        nL = max(_norm(L_oi[o, 0], L_oi[o, 1], L_oi[o, 2]), 1e-12)
        delta = 1.0 - (L_oi[o, 0] * H[0] + L_oi[o, 1] * H[1] + L_oi[o, 2] * H[2]) / nL  # eq. (8)
        if nF <= 1e-12:
            continue
        # eq. (9): (H x F) x H
        c0, c1, c2 = H[1] * F2 - H[2] * F1, H[2] * F0 - H[0] * F2, H[0] * F1 - H[1] * F0
        h0, h1, h2 = c1 * H[2] - c2 * H[1], c2 * H[0] - c0 * H[2], c0 * H[1] - c1 * H[0]
        nH = _norm(h0, h1, h2)
        if nH <= 1e-6 * max(nF, 1e-12):
            h0, h1, h2, nH = F0, F1, F2, nF
        s = delta * e / max(nH, 1e-12)
        obs[0] += s * h0
        obs[1] += s * h1
        obs[2] += s * h2
    for k in range(3):
        out[0, k] = close[k] + rest[k]
        out[1, k] = goal[k]
        out[2, k] = obs[k]
        out[3, k] = out[0, k] + goal[k] + obs[k]
    if prioritized:  # close neighbours, obstacles, the other neighbours, the goal
        if prm[19] > 0.5:  # agent.rules.keep_clear on the other neighbours and the goal
            _keep_clear(rest, L, d_close)
            _keep_clear(goal, L, d_close)
        left = a_max
        for part in (close, obs, rest, goal):
            n = _norm(part[0], part[1], part[2])
            if left <= 0.0:
                break
            s = 1.0 if n <= left else left / n
            for k in range(3):
                out[4, k] += part[k] * s
            left = left - n if n <= left else 0.0
    else:
        n = _norm(out[3, 0], out[3, 1], out[3, 2])
        s = a_max / n if n > a_max else 1.0
        for k in range(3):
            out[4, k] = out[3, k] * s
    return out


def warm_up() -> None:
    """Compile (or load from the cache) every kernel with the types the agent uses."""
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
    los_covariances(z, 0.01, 1e-3, 0.01)
    circle_pose(np.diag([1.0, 1.0, -0.01]), 0.1, np.zeros((2, 3)), np.zeros((2, 3)))  # the image detector's
    prm = np.ones(20)
    swarm_force(x[:, :3].copy(), x[:, 3:].copy(), True, own, own, z, z, np.ones(1), True, np.array([1.0, 0, 0]), prm, True,
                np.zeros(3))
