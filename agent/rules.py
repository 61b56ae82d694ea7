"""The swarm rules of Saska, Vakula, Preucil (ICRA 2014), eqs. (2)-(11): one compiled function per equation.

Each function carries its equation above it; ``swarm_force`` composes them into the per-frame kernel the agent
runs. Changing a rule is changing its one function here. The parameters reach every function as ``p``, a
record with a field per constant (``p.Lr``), made from the scenario's ``RuleParams`` by ``Rules.of``.

All vectors are in the MAV's local level frame (its own frame's axes, origin at the MAV); a vector of three is
an array (3,) or a tuple of three floats. Ambiguities of the paper resolved as in DESIGN.md section 6:
- L_oi points from the obstacle to the MAV; Psi_io is the angle between the flight direction and the
  direction towards the obstacle, so delta = 2 flying straight at it, 1 passing, 0 flying away.
- d_oi is the clearance to the obstacle's surface, not the distance to its centre.
- H_oi is undefined when H_i is parallel to F_io: then the push falls back to F_io's own direction.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from mavswarm.jit import njit
from mavswarm.params import RuleParams


class Rules:
    """RuleParams as the compiled rules read them (see mavswarm.params.RuleParams for each field's meaning): a
    numpy record, one field per constant, so that ``p.Lr`` in a compiled function is one load. ``Rules.of``
    gives it in a one-element array, which is what ``swarm_force`` takes (a call unboxes an array in 0.3 µs,
    a record or a named tuple of 21 fields in 3 µs: per frame of every agent); ``Rules.of(...)[0]`` is the
    record the equations' functions take when called one by one (tests)."""

    FLOATS = ("a", "b", "c", "Kd", "Dd", "Lr", "Kg", "Dg", "ao", "bo", "Ko", "Do", "a_max", "min_speed",
              "goal_arrival_radius", "n_ref", "d_close", "obstacle_radial")
    FLAGS = ("keep_clear", "relative", "prioritized")  # relative: obstacle_rule == "relative"; prioritized:
    # saturation == "prioritized"
    DTYPE = np.dtype([(f, np.float64) for f in FLOATS] + [(f, np.bool_) for f in FLAGS], align=True)

    @classmethod
    def of(cls, p: RuleParams) -> np.ndarray:
        rec = np.zeros(1, dtype=cls.DTYPE)
        for f in cls.FLOATS:
            rec[f] = float(getattr(p, f))
        rec["keep_clear"] = bool(p.keep_clear)
        rec["relative"] = p.obstacle_rule == "relative"
        rec["prioritized"] = p.saturation == "prioritized"
        return rec


class Forces(NamedTuple):
    f_ind: np.ndarray  # (3,) eqs (2)-(4)
    f_goal: np.ndarray  # (3,) eq (5)
    f_obs: np.ndarray  # (3,) eqs (6)-(10)
    f_swarm: np.ndarray  # (3,) eq (11)
    accel: np.ndarray  # (3,) saturated setpoint

    @classmethod
    def of(cls, rows: np.ndarray) -> Forces:
        """From ``swarm_force``'s (5, 3) rows."""
        return cls(rows[0], rows[1], rows[2], rows[3], rows[4])


@njit(cache=True, inline="always")
def norm(a0, a1, a2):
    return math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)


# Eq. (4): e_ij = 1 / (exp(a |L_ij| - b) + c) + 1 / (exp(0.5 a |L_ij| - b) + c), |L_ij| in metres: the weight that
# emulates the camera's range (peak 3.23 at contact, below 1 % of it beyond 3 m with the paper's a, b, c).
@njit(cache=True, inline="always")
def weight(dist, p):
    return 1.0 / (math.exp(p.a * dist - p.b) + p.c) + 1.0 / (math.exp(0.5 * p.a * dist - p.b) + p.c)


# Eq. (3), weighted by eq. (4): e_ij F_ij = e_ij [Kd (|L_ij| - Lr) L_ij + Dd dL_ij/dt], one neighbour's spring and
# damper; L, dL (3,), dist = |L|.
@njit(cache=True, inline="always")
def pair_force(L, dL, dist, p):
    e = weight(dist, p)
    return (e * (p.Kd * (dist - p.Lr) * L[0] + p.Dd * dL[0]),
            e * (p.Kd * (dist - p.Lr) * L[1] + p.Dd * dL[1]),
            e * (p.Kd * (dist - p.Lr) * L[2] + p.Dd * dL[2]))


# Eq. (2): F_ind = sum_j e_ij F_ij over the M neighbours, L, dL (M, 3), split in two: (close, rest). ``close``
# sums the neighbours nearer than d_close at full strength; ``rest`` the others, scaled by min(1, n_ref / M): eq.
# (2) sums over every neighbour, so its stiffness and damping grow with the crowd (Dd sum e_ij ~ 75 1/s in a
# 27-MAV block) far past what a 30 Hz camera loop and a real vehicle's response close stably. With n_ref = 0 and
# d_close = 0 this is eq. (2) exactly, in ``rest``.
@njit(cache=True, inline="always")
def individual(L, dL, p):
    close = np.zeros(3)
    rest = np.zeros(3)
    m = L.shape[0]
    for j in range(m):
        dist = norm(L[j, 0], L[j, 1], L[j, 2])
        f = pair_force(L[j], dL[j], dist, p)
        part = close if dist < p.d_close else rest
        for k in range(3):
            part[k] += f[k]
    if p.n_ref > 0 and m > p.n_ref:
        for k in range(3):
            rest[k] *= p.n_ref / m
    return close, rest


# Eq. (5): F_goal = Kg L_ig / |L_ig| + Dg dL_ig/dt, zero without a target. With goal_arrival_radius R > 0 the pull
# is Kg L_ig / max(|L_ig|, R) (Reynolds' "arrival"): eq. (5) farther than R, falling linearly to zero at the goal,
# so a swarm that has arrived is not squeezed onto the goal point by a constant pull on every MAV.
@njit(cache=True, inline="always")
def goal(has_goal, L_ig, dL_ig, p):
    out = np.zeros(3)
    if has_goal:
        scale = max(norm(L_ig[0], L_ig[1], L_ig[2]), p.goal_arrival_radius)
        for k in range(3):
            out[k] = p.Kg * (L_ig[k] / scale if scale > 1e-9 else 0.0) + p.Dg * dL_ig[k]
    return out


# Eq. (7): e_oi = bo exp(ao d_oi), d_oi the clearance to the obstacle's surface.
@njit(cache=True, inline="always")
def obstacle_weight(clearance, p):
    return p.bo * math.exp(p.ao * clearance)


# Eq. (10): F_io = Ko L_oi + Do dL_oi/dt, L_oi from the obstacle's centre to the MAV.
@njit(cache=True, inline="always")
def obstacle_force(L, dL, p):
    return p.Ko * L[0] + p.Do * dL[0], p.Ko * L[1] + p.Do * dL[1], p.Ko * L[2] + p.Do * dL[2]


# Eq. (8): delta_io = 1 + cos Psi_io, Psi_io between the course H (unit) and the direction towards the obstacle,
# -L / |L|: 2 flying straight at it, 1 passing, 0 flying away.
@njit(cache=True, inline="always")
def heading_factor(L, H, nL):
    return 1.0 - (L[0] * H[0] + L[1] * H[1] + L[2] * H[2]) / nL


# Eq. (9): H_oi = (H x F_io) x H, F_io's part across the course H (unit); returned with its length.
@njit(cache=True, inline="always")
def across(H, F):
    c0, c1, c2 = H[1] * F[2] - H[2] * F[1], H[2] * F[0] - H[0] * F[2], H[0] * F[1] - H[1] * F[0]
    h0, h1, h2 = c1 * H[2] - c2 * H[1], c2 * H[0] - c0 * H[2], c0 * H[1] - c1 * H[0]
    return (h0, h1, h2), norm(h0, h1, h2)


# Eqs. (6)-(10) for one obstacle, the paper's rule: delta_io e_io H_oi / |H_oi| with the MAV's own flight
# direction H (unit); without one yet (hovering from the start) delta = 1 and the push is along F_io; where H is
# parallel to F_io, H_oi is undefined and the push falls back to F_io's own direction.
@njit(cache=True, inline="always")
def obstacle_push(L, dL, radius, has_H, H, p):
    nL = norm(L[0], L[1], L[2])
    e = obstacle_weight(nL - radius, p)
    F = obstacle_force(L, dL, p)
    nF = norm(F[0], F[1], F[2])
    if not has_H:
        s = e / max(nF, 1e-12)
        return s * F[0], s * F[1], s * F[2]
    delta = heading_factor(L, H, max(nL, 1e-12))
    if nF <= 1e-12:
        return 0.0, 0.0, 0.0
    lat, n_lat = across(H, F)
    if n_lat <= 1e-6 * max(nF, 1e-12):
        lat, n_lat = F, nF
    s = delta * e / max(n_lat, 1e-12)
    return s * lat[0], s * lat[1], s * lat[2]


# Eqs. (6)-(10) for one obstacle against the MAV's motion relative to it (obstacle_rule = "relative"): dL is the
# MAV's velocity relative to the obstacle, and with H_io = dL / |dL| in place of H_i, delta (eq. 8) grows as the
# two close in, whichever moves, and H_oi (eq. 9) pushes across the relative course. For a static obstacle that
# is the paper's rule. A moving obstacle adds a push straight away from it, weighted by its speed
# (kappa = obstacle_radial at >= 1 m/s): a hovering MAV it comes at is pushed aside and back instead of not at
# all, and a head-on course (H_io parallel to F_io) steps aside, horizontally where it can. A MAV not moving
# relative to the obstacle gets delta = 1 along F_io. ``v`` (3,) is the MAV's own velocity.
@njit(cache=True, inline="always")
def obstacle_push_relative(L, dL, radius, v, p):
    nL = max(norm(L[0], L[1], L[2]), 1e-12)
    e = obstacle_weight(nL - radius, p)
    F = obstacle_force(L, dL, p)
    nF = norm(F[0], F[1], F[2])
    kappa = p.obstacle_radial * min(1.0, norm(v[0] - dL[0], v[1] - dL[1], v[2] - dL[2]))
    s_rel = norm(dL[0], dL[1], dL[2])
    if s_rel >= p.min_speed:
        H = (dL[0] / s_rel, dL[1] / s_rel, dL[2] / s_rel)
        delta = heading_factor(L, H, nL)
        lat, n_lat = across(H, F)
        if n_lat <= 1e-6 * max(nF, 1e-12):
            if kappa == 0.0:
                lat, n_lat = F, nF
            else:  # head-on: step aside, H x z, or H x x when H is vertical
                s = (H[1], -H[0], 0.0)
                if norm(s[0], s[1], s[2]) < 1e-6:
                    s = (0.0, H[2], -H[1])
                n_s = norm(s[0], s[1], s[2])
                lat, n_lat = (s[0] / n_s, s[1] / n_s, s[2] / n_s), 1.0
    else:
        delta, lat, n_lat = 1.0, F, nF
    if n_lat <= 1e-12:
        lat, n_lat = (L[0], L[1], L[2]), nL
    u0, u1, u2 = lat[0] / n_lat + kappa * L[0] / nL, lat[1] / n_lat + kappa * L[1] / nL, lat[2] / n_lat + kappa * L[2] / nL
    nu = norm(u0, u1, u2)
    if nu <= 1e-12:
        return 0.0, 0.0, 0.0
    return delta * e * u0 / nu, delta * e * u1 / nu, delta * e * u2 / nu


# Eq. (6): F_obs = sum_o delta_io e_io H_oi / |H_oi| over the K obstacles, L_oi, dL_oi (K, 3), radius (K,).
@njit(cache=True, inline="always")
def obstacles(L_oi, dL_oi, radius, has_H, H, v, p):
    out = np.zeros(3)
    for o in range(L_oi.shape[0]):
        if p.relative:
            f = obstacle_push_relative(L_oi[o], dL_oi[o], radius[o], v, p)
        else:
            f = obstacle_push(L_oi[o], dL_oi[o], radius[o], has_H, H, p)
        for k in range(3):
            out[k] += f[k]
    return out


# Keep clear: ``f`` (3,) loses, in place, its components towards the neighbours nearer than d_close (L (M, 3)),
# nearest first. Eq. (3)'s spring pushes hardest at |L| = Lr / 2 and not at all at contact; a neighbour that
# answers it pushes back as hard, one that does not (a MAV holding position after its agent died or lost its
# link) leaves the whole avoidance to the other, whose goal pull and the cohesion of the swarm beyond press it on
# past the spring's peak into that MAV (sim1, front MAV's agent killed at 8 s: closest pair 0.047 m). Pulled no
# longer towards a close neighbour, the MAV is stopped by eq. (3)'s damper and held off by its spring.
@njit(cache=True, inline="always")
def keep_clear(f, L, d_close):
    m = L.shape[0]
    dist = np.empty(m)
    for j in range(m):
        dist[j] = norm(L[j, 0], L[j, 1], L[j, 2])
    for j in np.argsort(dist, kind="mergesort"):
        d = dist[j]
        if d >= d_close or d <= 1e-9:
            continue
        t = (f[0] * L[j, 0] + f[1] * L[j, 1] + f[2] * L[j, 2]) / d
        if t > 0.0:
            for k in range(3):
                f[k] -= t * L[j, k] / d
    return f


# Eq. (11)'s setpoint, prioritized (Reynolds 1987): the requests in order, each truncated to what is left of the
# magnitude budget a_max, so a lower priority never dilutes a higher one. parts (N, 3) in priority order.
@njit(cache=True, inline="always")
def allocate(parts, a_max):
    out = np.zeros(3)
    left = a_max
    for i in range(parts.shape[0]):
        n = norm(parts[i, 0], parts[i, 1], parts[i, 2])
        if left <= 0.0:
            break
        s = 1.0 if n <= left else left / n
        for k in range(3):
            out[k] += parts[i, k] * s
        left = left - n if n <= left else 0.0
    return out


# Eq. (11)'s setpoint, uniform: F_swarm scaled down to a_max when longer.
@njit(cache=True, inline="always")
def saturate(f, a_max):
    n = norm(f[0], f[1], f[2])
    s = a_max / n if n > a_max else 1.0
    return f * s


# The flight direction H_i of eqs. (8)-(9): the MAV's velocity v (3,), unit; below min_speed the previous
# direction (has_prev, prev (3,)) stays, the course a hovering MAV last flew. Returns (has_H, H).
@njit(cache=True, inline="always")
def heading(v, has_prev, prev, p):
    s = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])  # np.linalg.norm's sum, in its order
    if s >= p.min_speed:
        return True, v / s
    return has_prev, prev


# Eq. (11): F_swarm = F_ind + F_goal + F_obs, and the acceleration setpoint: (5, 3) rows f_ind, f_goal, f_obs,
# f_swarm, accel. Prioritized: close neighbours, obstacles, the other neighbours, the goal; with keep_clear the
# last two never pull towards a close neighbour.
@njit(cache=True)
def swarm_force(L, dL, has_goal, L_ig, dL_ig, L_oi, dL_oi, radius, has_H, H, v, prm):
    p = prm[0]
    close, rest = individual(L, dL, p)
    g = goal(has_goal, L_ig, dL_ig, p)
    obs = obstacles(L_oi, dL_oi, radius, has_H, H, v, p)
    out = np.zeros((5, 3))
    for k in range(3):
        out[0, k] = close[k] + rest[k]
        out[1, k] = g[k]
        out[2, k] = obs[k]
        out[3, k] = out[0, k] + g[k] + obs[k]
    if p.prioritized:
        if p.keep_clear:
            keep_clear(rest, L, p.d_close)
            keep_clear(g, L, p.d_close)
        parts = np.empty((4, 3))
        parts[0], parts[1], parts[2], parts[3] = close, obs, rest, g
        out[4] = allocate(parts, p.a_max)
    else:
        out[4] = saturate(out[3], p.a_max)
    return out


def evaluate(L: np.ndarray, dL: np.ndarray, L_ig: np.ndarray | None, dL_ig: np.ndarray | None, L_oi: np.ndarray,
             dL_oi: np.ndarray, radius: np.ndarray, H: np.ndarray | None, v: np.ndarray | None, p: np.ndarray) -> Forces:
    """``swarm_force`` from Python's point of view (the agent's step calls it every frame): no target or no flight
    direction is None (``v``, the MAV's velocity, None for zero), ``p`` is ``Rules.of(...)``, and the five rows
    come back as ``Forces``. The arrays go in as they are — float64, (M, 3), (K, 3), (K,) — with no conversion
    on the per-frame path."""
    none = _ZERO3
    return Forces.of(swarm_force(L, dL, L_ig is not None, none if L_ig is None else L_ig, none if dL_ig is None else dL_ig,
                                 L_oi, dL_oi, radius, H is not None, none if H is None else H,
                                 none if v is None else np.ascontiguousarray(v, dtype=np.float64), p))


_ZERO3 = np.zeros(3)  # never written: the rules write only arrays of their own


def flight_direction(v: np.ndarray, previous: np.ndarray | None, p: RuleParams) -> np.ndarray | None:
    """``heading`` from Python's point of view: H_i, or None while there is none."""
    has, H = heading(np.ascontiguousarray(v, dtype=np.float64), previous is not None,
                     _ZERO3 if previous is None else np.ascontiguousarray(previous, dtype=np.float64), Rules.of(p)[0])
    return H if has else None


def warm_up() -> None:
    """Compile (or load from the cache) the rules with the types the agent uses."""
    x, z, one = np.ones((2, 3)), np.ones((1, 3)) * 2.0, np.array([1.0, 0.0, 0.0])
    swarm_force(x, x, True, one, one, z, z, np.ones(1), True, one, np.zeros(3), Rules.of(RuleParams()))
