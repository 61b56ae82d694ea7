"""The swarm rules of Saska, Vakula, Preucil (ICRA 2014), eqs. (2)-(11), as pure functions.

All vectors are in the MAV's local level frame (its own frame's axes, origin at the MAV), shapes noted.
Ambiguities of the paper resolved as in DESIGN.md section 6:
- L_oi points from the obstacle to the MAV; Psi_io is the angle between the flight direction and the
  direction towards the obstacle, so delta = 2 flying straight at it, 1 passing, 0 flying away.
- d_oi is the clearance to the obstacle's surface, not the distance to its centre.
- H_oi is undefined when H_i is parallel to F_io: then the push falls back to F_io's own direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mavswarm.params import RuleParams


@dataclass(frozen=True)
class Forces:
    f_ind: np.ndarray  # (3,) eqs (2)-(4)
    f_goal: np.ndarray  # (3,) eq (5)
    f_obs: np.ndarray  # (3,) eqs (6)-(10)
    f_swarm: np.ndarray  # (3,) eq (11)
    accel: np.ndarray  # (3,) saturated setpoint


def weight(dist: np.ndarray, p: RuleParams) -> np.ndarray:
    """Eq. (4): e_ij = 1/(exp(a|L| - b) + c) + 1/(exp(0.5 a |L| - b) + c), |L| in metres."""
    return 1.0 / (np.exp(p.a * dist - p.b) + p.c) + 1.0 / (np.exp(0.5 * p.a * dist - p.b) + p.c)


def pair_forces(L: np.ndarray, dL: np.ndarray, p: RuleParams) -> np.ndarray:
    """Eqs. (3)-(4) per neighbour: e_ij [Kd (|L_ij| - Lr) L_ij + Dd dL_ij/dt]; L, dL (M, 3) -> (M, 3)."""
    dist = np.linalg.norm(L, axis=1)
    e = weight(dist, p)
    return e[:, None] * (p.Kd * (dist - p.Lr)[:, None] * L + p.Dd * dL)


def individual_parts(L: np.ndarray, dL: np.ndarray, p: RuleParams) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (2) split in two: (close, rest), both (3,).

    ``close`` sums the neighbours nearer than ``d_close`` at full strength. ``rest`` sums the others, scaled
    by min(1, n_ref / M) when the MAV tracks M > n_ref neighbours: eq. (2) sums over every neighbour, so
    its stiffness and damping grow with the crowd (Dd * sum e_ij ~ 75 1/s in a 27-MAV block) far past what
    a 30 Hz camera loop and a real vehicle's response can close stably. With few neighbours, or n_ref = 0,
    and d_close = 0, this is eq. (2) exactly.
    """
    if L.shape[0] == 0:
        return np.zeros(3), np.zeros(3)
    dist = np.linalg.norm(L, axis=1)
    F = pair_forces(L, dL, p)
    near = dist < p.d_close
    close = F[near].sum(axis=0)
    rest = F[~near].sum(axis=0)
    m = L.shape[0]
    if p.n_ref > 0 and m > p.n_ref:
        rest = rest * (p.n_ref / m)
    return close, rest


def f_individual(L: np.ndarray, dL: np.ndarray, p: RuleParams) -> np.ndarray:
    """Eq. (2): F_ind = sum_j e_ij F_ij (see ``individual_parts`` for the crowd scaling); (M, 3) -> (3,)."""
    close, rest = individual_parts(L, dL, p)
    return close + rest


def f_goal(L_ig: np.ndarray | None, dL_ig: np.ndarray | None, p: RuleParams) -> np.ndarray:
    """Eq. (5): Kg L_ig/|L_ig| + Dg dL_ig/dt; zero without a target.

    With ``goal_arrival_radius`` R > 0 the pull is Kg L_ig / max(|L_ig|, R) (Reynolds' "arrival"): the
    same as eq. (5) farther than R, falling linearly to zero at the goal, so a swarm that has arrived is not
    squeezed onto the goal point by a constant pull on every MAV.
    """
    if L_ig is None:
        return np.zeros(3)
    n = float(np.linalg.norm(L_ig))
    scale = max(n, p.goal_arrival_radius)
    pull = L_ig / scale if scale > 1e-9 else np.zeros(3)
    return p.Kg * pull + p.Dg * (dL_ig if dL_ig is not None else 0.0)


def obstacle_delta(H_i: np.ndarray, L_oi: np.ndarray) -> np.ndarray:
    """Eq. (8): delta = 1 + cos(Psi_io), Psi_io between H_i (3,) and the direction towards each obstacle.

    L_oi (K, 3) points from obstacle to MAV, so the direction towards the obstacle is -L_oi.
    """
    n = np.linalg.norm(L_oi, axis=1)
    towards = -L_oi / np.maximum(n, 1e-12)[:, None]
    return 1.0 + towards @ H_i


def lateral_push(H_i: np.ndarray, F_io: np.ndarray) -> np.ndarray:
    """Eq. (9): unit H_oi = (H_i x F_io) x H_i per obstacle (K, 3); F_io's direction where H_i || F_io."""
    H = np.cross(np.cross(H_i[None, :], F_io), H_i[None, :])
    nH = np.linalg.norm(H, axis=1)
    nF = np.linalg.norm(F_io, axis=1)
    parallel = nH <= 1e-6 * np.maximum(nF, 1e-12)
    out = np.where(parallel[:, None], F_io / np.maximum(nF, 1e-12)[:, None], H / np.maximum(nH, 1e-12)[:, None])
    out[nF <= 1e-12] = 0.0
    return out


def f_obstacles(
    L_oi: np.ndarray, dL_oi: np.ndarray, radius: np.ndarray, H_i: np.ndarray, p: RuleParams
) -> np.ndarray:
    """Eqs. (6)-(10): sum_o delta e_oi H_oi/|H_oi|.

    L_oi (K, 3) obstacle centre -> MAV, dL_oi (K, 3) its rate, radius (K,), H_i (3,) unit flight direction.
    """
    if L_oi.shape[0] == 0:
        return np.zeros(3)
    d = np.linalg.norm(L_oi, axis=1) - radius  # clearance to the surface
    e = p.bo * np.exp(p.ao * d)  # eq. (7)
    delta = obstacle_delta(H_i, L_oi)  # eq. (8)
    F_io = p.Ko * L_oi + p.Do * dL_oi  # eq. (10)
    return ((delta * e)[:, None] * lateral_push(H_i, F_io)).sum(axis=0)  # eq. (6), (9)


def _side(H: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to H (3,), horizontal where it can be: the step aside from a head-on course."""
    s = np.cross(H, [0.0, 0.0, 1.0])
    if np.linalg.norm(s) < 1e-6:
        s = np.cross(H, [1.0, 0.0, 0.0])
    return s / np.linalg.norm(s)


def f_obstacles_relative(L_oi: np.ndarray, dL_oi: np.ndarray, radius: np.ndarray, v_i: np.ndarray, p: RuleParams) -> np.ndarray:
    """Eqs. (6)-(10) measured against the MAV's motion relative to each obstacle (obstacle_rule = "relative").

    dL_oi is the MAV's velocity relative to obstacle o, so with H_io = dL_oi / |dL_oi| in place of H_i:
    delta (eq. 8) grows as the two close in, whichever of them moves, and H_oi (eq. 9) pushes across the
    relative course. For a static obstacle that is the paper's rule. A moving obstacle adds a push straight
    away from it, weighted by its speed (``obstacle_radial`` at >= 1 m/s): a hovering MAV it comes at is
    pushed aside and back instead of not at all, and a head-on course (H_io parallel to F_io) steps aside.
    A MAV not moving relative to the obstacle gets delta = 1 along F_io."""
    out = np.zeros(3)
    for o in range(L_oi.shape[0]):
        L, dL = L_oi[o], dL_oi[o]
        nL = max(float(np.linalg.norm(L)), 1e-12)
        e = p.bo * np.exp(p.ao * (nL - radius[o]))  # eq. (7)
        F = p.Ko * L + p.Do * dL  # eq. (10)
        nF = float(np.linalg.norm(F))
        v_o = v_i - dL
        kappa = p.obstacle_radial * min(1.0, float(np.linalg.norm(v_o)))
        s_rel = float(np.linalg.norm(dL))
        if s_rel >= p.min_speed:
            H = dL / s_rel
            delta = 1.0 - float(L @ H) / nL  # eq. (8) with the relative course
            lat = np.cross(np.cross(H, F), H)  # eq. (9)
            n_lat = float(np.linalg.norm(lat))
            if n_lat <= 1e-6 * max(nF, 1e-12):
                lat, n_lat = (F, nF) if kappa == 0.0 else (_side(H), 1.0)
        else:
            delta, lat, n_lat = 1.0, F, nF
        if n_lat <= 1e-12:
            lat, n_lat = L, nL
        u = lat / n_lat + kappa * L / nL
        nu = float(np.linalg.norm(u))
        if nu > 1e-12:
            out += delta * e * u / nu
    return out


def saturate(a: np.ndarray, a_max: float) -> np.ndarray:
    n = np.linalg.norm(a)
    return a * (a_max / n) if n > a_max else a


def keep_clear(f: np.ndarray, L: np.ndarray, d_close: float) -> np.ndarray:
    """``f`` (3,) without its components towards the neighbours nearer than ``d_close`` (L (M, 3), each
    neighbour relative to the MAV), taken out one neighbour after the other, nearest first.

    Eq. (3)'s spring is Kd (|L| - Lr) L: its push is largest at |L| = Lr / 2 and falls to zero at contact. A
    neighbour that answers it (every MAV of a flying swarm) pushes back as hard, so the pair keeps apart; one
    that does not (a MAV holding position after its agent died or lost its link) leaves the whole avoidance to
    the other — whose goal pull and the cohesion of the swarm flying on beyond it then press it on into that
    MAV, past the spring's peak, where the push only weakens (measured in one process: sim1 with the front
    MAV's agent killed at 8 s, closest pair 0.047 m). Pulled no longer towards a close neighbour, the MAV is
    stopped by eq. (3)'s damper and held off by its spring, whatever the neighbour does."""
    if L.shape[0] == 0:
        return f
    dist = np.linalg.norm(L, axis=1)
    for j in np.argsort(dist, kind="stable"):
        if dist[j] >= d_close or dist[j] <= 1e-9:
            continue
        u = L[j] / dist[j]
        towards = float(f @ u)
        if towards > 0.0:
            f = f - towards * u
    return f


def allocate(parts: tuple[np.ndarray, ...], a_max: float) -> np.ndarray:
    """Reynolds' prioritized acceleration allocation: take the requests in order, each truncated to what is
    left of the magnitude budget ``a_max``, so a lower-priority request never dilutes a higher one."""
    total = np.zeros(3)
    left = a_max
    for f in parts:
        n = float(np.linalg.norm(f))
        if left <= 0.0:
            break
        if n <= left:
            total = total + f
            left -= n
        else:
            total = total + f * (left / n)
            left = 0.0
    return total


def flight_direction(v: np.ndarray, previous: np.ndarray | None, p: RuleParams) -> np.ndarray | None:
    """Unit H_i from the MAV's velocity; the previous direction when slower than ``min_speed``."""
    s = np.linalg.norm(v)
    if s >= p.min_speed:
        return v / s
    return previous


def swarm_force(
    L: np.ndarray, dL: np.ndarray,
    L_ig: np.ndarray | None, dL_ig: np.ndarray | None,
    L_oi: np.ndarray, dL_oi: np.ndarray, radius: np.ndarray,
    H_i: np.ndarray | None, p: RuleParams, v_i: np.ndarray | None = None,
) -> Forces:
    """Eq. (11): F_swarm = F_ind + F_goal + F_obs, and the setpoint saturated to ``a_max``.

    Without a flight direction (hovering from the start) delta = 1 and the push is along F_io. ``v_i`` (3,),
    the MAV's velocity, is what the relative obstacle rule needs.
    """
    f_close, f_rest = individual_parts(L, dL, p)
    fi = f_close + f_rest
    fg = f_goal(L_ig, dL_ig, p)
    if p.obstacle_rule == "relative":
        fo = f_obstacles_relative(L_oi, dL_oi, radius, np.zeros(3) if v_i is None else v_i, p)
    elif H_i is None and L_oi.shape[0]:
        d = np.linalg.norm(L_oi, axis=1) - radius
        F_io = p.Ko * L_oi + p.Do * dL_oi
        nF = np.maximum(np.linalg.norm(F_io, axis=1), 1e-12)
        fo = ((p.bo * np.exp(p.ao * d))[:, None] * F_io / nF[:, None]).sum(axis=0)
    else:
        fo = f_obstacles(L_oi, dL_oi, radius, H_i, p) if H_i is not None else np.zeros(3)
    fs = fi + fg + fo
    if p.saturation == "prioritized":
        if p.keep_clear:
            f_rest, fg = keep_clear(f_rest, L, p.d_close), keep_clear(fg, L, p.d_close)
        accel = allocate((f_close, fo, f_rest, fg), p.a_max)
    else:
        accel = saturate(fs, p.a_max)
    return Forces(fi, fg, fo, fs, accel)
