"""The world's physics tick compiled with Numba: autopilot and rigid-body dynamics, vehicle by vehicle.

``world.autopilot`` and ``world.vehicle`` hold the same equations in batched numpy: they are the readable
reference and what the dynamics tests exercise; ``tests/test_world_dynamics.py`` holds this kernel to them
to 1e-7 after 5 s of hard manoeuvres. The numpy form costs ~150 array operations per substep whatever the
swarm's size (8 ms per 30 Hz tick at 510 Hz physics, the serial part of every lockstep tick); compiled, a
tick of 27 vehicles takes ~0.2 ms. Vehicles are independent between sensor frames, so the loop runs each
vehicle through all substeps in turn.

Numba caches the compiled code next to this file (``cache=True``); the first process to run it compiles
(a few seconds), later ones load it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# layout of the parameter vector ``prm`` (built by ``params_vector``)
_MASS, _G, _DRAG, _JX, _JY, _JZ, _ROTOR_MAX, _ALPHA, _KX, _KV, _KR, _KW, _VMAX, _TAN_TILT, _RESET = range(15)


def params_vector(vp, app, g: float, dt: float) -> np.ndarray:
    """The kernel's parameter vector from VehicleParams ``vp`` and AutopilotParams ``app`` (one substep ``dt``)."""
    alpha = 1.0 - math.exp(-dt / vp.motor_tau) if vp.motor_tau > 0.0 else 1.0
    return np.array([
        vp.mass, g, vp.drag, *vp.inertia, vp.rotor_max, alpha,
        app.k_x, app.k_v, app.k_R, app.k_W, app.v_max, math.tan(math.radians(app.tilt_max_deg)), app.reset_distance,
    ], dtype=np.float64)


@njit(cache=True)
def _gyro(w0, w1, w2, jx, jy, jz):
    """W x J W for diagonal J."""
    return w1 * w2 * (jz - jy), w2 * w0 * (jx - jz), w0 * w1 * (jy - jx)


@njit(cache=True)
def _wdot(w0, w1, w2, m0, m1, m2, jx, jy, jz):
    g0, g1, g2 = _gyro(w0, w1, w2, jx, jy, jz)
    return (m0 - g0) / jx, (m1 - g1) / jy, (m2 - g2) / jz


@njit(cache=True)
def advance(x, v, R, W, rotor, x_d, v_d, yaw_d, failsafe, hold, a_cmd, A, A_inv, prm, dt, substeps):  # noqa: C901 - the physics tick compiled in one kernel (Numba inlines little across calls); issue 20 item 2
    """Integrate every vehicle ``substeps`` steps of ``dt``, in place.

    x, v, W, x_d, v_d, hold, a_cmd (N, 3); R (N, 3, 3) body -> world; rotor (N, 4); yaw_d (N,);
    failsafe (N,) bool; A, A_inv (4, 4) the mixer; prm from ``params_vector``.
    """
    m, g, drag = prm[_MASS], prm[_G], prm[_DRAG]
    jx, jy, jz = prm[_JX], prm[_JY], prm[_JZ]
    rmax, alpha = prm[_ROTOR_MAX], prm[_ALPHA]
    kx, kv, kR, kW = prm[_KX], prm[_KV], prm[_KR], prm[_KW]
    vmax, tan_tilt, reset = prm[_VMAX], prm[_TAN_TILT], prm[_RESET]
    kap = drag / m * dt
    cv = dt * (1.0 - kap / 2.0 + kap * kap / 6.0 - kap * kap * kap / 24.0)
    cx = dt * dt * (0.5 - kap / 6.0 + kap * kap / 24.0)
    a_ff = np.empty(3)
    Acmd = np.empty(3)
    wrench = np.empty(4)
    rot = np.empty(4)
    Rd = np.empty((3, 3))
    E = np.empty((3, 3))
    Rn = np.empty((3, 3))
    for i in range(x.shape[0]):
        cy, sy = math.cos(yaw_d[i]), math.sin(yaw_d[i])
        fs = failsafe[i]
        for _ in range(substeps):
            # ---- reference model (world.autopilot.reference_step)
            for k in range(3):
                a_ff[k] = 0.0 if fs else a_cmd[i, k]
            vd0 = v_d[i, 0] + a_ff[0] * dt
            vd1 = v_d[i, 1] + a_ff[1] * dt
            vd2 = v_d[i, 2] + a_ff[2] * dt
            speed = math.sqrt(vd0 * vd0 + vd1 * vd1 + vd2 * vd2)
            if speed > vmax:
                s = vmax / speed
                vd0, vd1, vd2 = vd0 * s, vd1 * s, vd2 * s
                a_ff[0] = a_ff[1] = a_ff[2] = 0.0
            if fs:
                vd0 = vd1 = vd2 = 0.0
                xd0, xd1, xd2 = hold[i, 0], hold[i, 1], hold[i, 2]
            else:
                xd0, xd1, xd2 = x_d[i, 0] + vd0 * dt, x_d[i, 1] + vd1 * dt, x_d[i, 2] + vd2 * dt
            e0, e1, e2 = x[i, 0] - xd0, x[i, 1] - xd1, x[i, 2] - xd2
            if math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) > reset:
                xd0, xd1, xd2 = x[i, 0], x[i, 1], x[i, 2]
                if fs:
                    vd0 = vd1 = vd2 = 0.0
                    hold[i, 0], hold[i, 1], hold[i, 2] = x[i, 0], x[i, 1], x[i, 2]
                else:
                    vd0, vd1, vd2 = v[i, 0], v[i, 1], v[i, 2]
            x_d[i, 0], x_d[i, 1], x_d[i, 2] = xd0, xd1, xd2
            v_d[i, 0], v_d[i, 1], v_d[i, 2] = vd0, vd1, vd2

            # ---- SE(3) controller (world.autopilot.control)
            Acmd[0] = -kx * (x[i, 0] - xd0) - kv * (v[i, 0] - vd0) + m * a_ff[0]
            Acmd[1] = -kx * (x[i, 1] - xd1) - kv * (v[i, 1] - vd1) + m * a_ff[1]
            Acmd[2] = -kx * (x[i, 2] - xd2) - kv * (v[i, 2] - vd2) + m * g + m * a_ff[2]
            Acmd[2] = max(Acmd[2], 0.1 * m * g)
            horiz = math.sqrt(Acmd[0] * Acmd[0] + Acmd[1] * Acmd[1])
            limit = tan_tilt * Acmd[2]
            if horiz > limit:
                s = limit / max(horiz, 1e-12)
                Acmd[0] *= s
                Acmd[1] *= s
            f = Acmd[0] * R[i, 0, 2] + Acmd[1] * R[i, 1, 2] + Acmd[2] * R[i, 2, 2]
            nA = math.sqrt(Acmd[0] * Acmd[0] + Acmd[1] * Acmd[1] + Acmd[2] * Acmd[2])
            b30, b31, b32 = Acmd[0] / nA, Acmd[1] / nA, Acmd[2] / nA
            b20, b21, b22 = -b32 * sy, b32 * cy, b30 * sy - b31 * cy
            n2 = math.sqrt(b20 * b20 + b21 * b21 + b22 * b22)
            b20, b21, b22 = b20 / n2, b21 / n2, b22 / n2
            Rd[0, 0], Rd[1, 0], Rd[2, 0] = b21 * b32 - b22 * b31, b22 * b30 - b20 * b32, b20 * b31 - b21 * b30
            Rd[0, 1], Rd[1, 1], Rd[2, 1] = b20, b21, b22
            Rd[0, 2], Rd[1, 2], Rd[2, 2] = b30, b31, b32
            # X = Rd^T R; e_R = vee(X - X^T) / 2
            for r in range(3):
                for c in range(3):
                    E[r, c] = Rd[0, r] * R[i, 0, c] + Rd[1, r] * R[i, 1, c] + Rd[2, r] * R[i, 2, c]
            eR0, eR1, eR2 = 0.5 * (E[2, 1] - E[1, 2]), 0.5 * (E[0, 2] - E[2, 0]), 0.5 * (E[1, 0] - E[0, 1])
            w0, w1, w2 = W[i, 0], W[i, 1], W[i, 2]
            g0, g1, g2 = _gyro(w0, w1, w2, jx, jy, jz)
            wrench[0] = max(f, 0.0)
            wrench[1] = -kR * eR0 - kW * w0 + g0
            wrench[2] = -kR * eR1 - kW * w1 + g1
            wrench[3] = -kR * eR2 - kW * w2 + g2
            # allocation, clipped to [0, rotor_max], then the motors (first-order lag when alpha < 1)
            for j in range(4):
                cmd = A_inv[j, 0] * wrench[0] + A_inv[j, 1] * wrench[1] + A_inv[j, 2] * wrench[2] + A_inv[j, 3] * wrench[3]
                cmd = min(max(cmd, 0.0), rmax)
                r_j = rotor[i, j] + alpha * (cmd - rotor[i, j]) if alpha < 1.0 else cmd
                rot[j] = min(max(r_j, 0.0), rmax)
                rotor[i, j] = rot[j]

            # ---- rigid body (world.vehicle.step)
            for j in range(4):
                wrench[j] = A[j, 0] * rot[0] + A[j, 1] * rot[1] + A[j, 2] * rot[2] + A[j, 3] * rot[3]
            f, M0, M1, M2 = wrench[0], wrench[1], wrench[2], wrench[3]
            for k in range(3):
                c_k = f / m * R[i, k, 2] - (g if k == 2 else 0.0)
                acc = c_k - drag / m * v[i, k]
                x[i, k] = x[i, k] + dt * v[i, k] + cx * acc
                v[i, k] = v[i, k] + cv * acc
            k10, k11, k12 = _wdot(w0, w1, w2, M0, M1, M2, jx, jy, jz)
            k20, k21, k22 = _wdot(w0 + 0.5 * dt * k10, w1 + 0.5 * dt * k11, w2 + 0.5 * dt * k12, M0, M1, M2, jx, jy, jz)
            k30, k31, k32 = _wdot(w0 + 0.5 * dt * k20, w1 + 0.5 * dt * k21, w2 + 0.5 * dt * k22, M0, M1, M2, jx, jy, jz)
            k40, k41, k42 = _wdot(w0 + dt * k30, w1 + dt * k31, w2 + dt * k32, M0, M1, M2, jx, jy, jz)
            n0 = w0 + dt / 6.0 * (k10 + 2 * k20 + 2 * k30 + k40)
            n1 = w1 + dt / 6.0 * (k11 + 2 * k21 + 2 * k31 + k41)
            n2_ = w2 + dt / 6.0 * (k12 + 2 * k22 + 2 * k32 + k42)
            W[i, 0], W[i, 1], W[i, 2] = n0, n1, n2_
            # R <- R expm(hat(phi)), phi the mid-step rate times dt (Rodrigues), then re-orthonormalise
            p0, p1, p2 = 0.5 * (w0 + n0) * dt, 0.5 * (w1 + n1) * dt, 0.5 * (w2 + n2_) * dt
            th2 = p0 * p0 + p1 * p1 + p2 * p2
            th = math.sqrt(th2)
            if th < 1e-6:
                a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
            else:
                a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
            d = 1.0 - b * th2
            E[0, 0], E[0, 1], E[0, 2] = d + b * p0 * p0, -a * p2 + b * p0 * p1, a * p1 + b * p0 * p2
            E[1, 0], E[1, 1], E[1, 2] = a * p2 + b * p1 * p0, d + b * p1 * p1, -a * p0 + b * p1 * p2
            E[2, 0], E[2, 1], E[2, 2] = -a * p1 + b * p2 * p0, a * p0 + b * p2 * p1, d + b * p2 * p2
            for r in range(3):
                for c in range(3):
                    Rn[r, c] = R[i, r, 0] * E[0, c] + R[i, r, 1] * E[1, c] + R[i, r, 2] * E[2, c]
            # R <- 1.5 R - 0.5 R (R^T R)
            for r in range(3):
                for c in range(3):
                    E[r, c] = Rn[0, r] * Rn[0, c] + Rn[1, r] * Rn[1, c] + Rn[2, r] * Rn[2, c]
            for r in range(3):
                for c in range(3):
                    R[i, r, c] = 1.5 * Rn[r, c] - 0.5 * (Rn[r, 0] * E[0, c] + Rn[r, 1] * E[1, c] + Rn[r, 2] * E[2, c])


_NZ, _NP = 24, 48  # direction bins for the occlusion search: cos(polar angle) x azimuth, equal areas


@njit(cache=True)
def _dir_bin(ux, uy, uz):
    zb = min(_NZ - 1, max(0, int((uz + 1.0) * 0.5 * _NZ)))
    pb = min(_NP - 1, max(0, int((math.atan2(uy, ux) + math.pi) / (2.0 * math.pi) * _NP)))
    return zb * _NP + pb


@njit(cache=True)
def occluded(L: np.ndarray, r: np.ndarray, mask: np.ndarray, radius: float, want: np.ndarray,  # noqa: C901 - the occlusion search compiled in one kernel
             binned_from: int = 48) -> np.ndarray:
    """(N, M) bool, computed where ``want`` (the candidates still visible otherwise; False elsewhere):
    candidate j of observer i is hidden by another candidate k of i, i.e. k lies ahead on
    the ray i -> j (0 < t < r_j - 1e-6, t = u_j . L_k) within ``radius`` of it (r_k^2 - t^2 < radius^2).

    The same test as the padded (N, M, M) tensor of ``SensorModel.detect``, pair by pair with two exits: per
    observer the candidates are visited nearest first and the first occluder found ends the search for j;
    and no k with r_k^2 >= r_j^2 + radius^2 can block j (then t^2 > r_j^2), so the search stops there.

    A visible j still meets every nearer k, so in a crowd the cost grew as visible x candidates. From
    ``binned_from`` candidates on, the k are first filed by direction: k can only block a ray within its
    angular radius asin(radius / r_k) of u_k (then r_k^2 - t^2 < radius^2), so k goes into every bin that
    cap overlaps (its bounding box in cos(polar angle) and azimuth, a hair wider) and j meets only the k
    of its own bin, nearest first with the same exits: the same answers, a few tests per pair.
    """
    n, m = r.shape
    out = np.zeros((n, m), np.bool_)
    rad2 = radius * radius
    nb = _NZ * _NP
    start = np.zeros(nb + 1, np.int64)
    fill = np.zeros(nb, np.int64)
    z0 = np.zeros(m, np.int64)
    z1 = np.zeros(m, np.int64)
    p0 = np.zeros(m, np.int64)
    pn = np.zeros(m, np.int64)
    items = np.zeros(0, np.int64)
    for i in range(n):
        order = np.argsort(np.where(mask[i], r[i], np.inf))
        cnt = 0
        for q in range(m):
            if mask[i, order[q]]:
                cnt += 1
        binned = cnt >= binned_from
        if binned:  # file every candidate k (nearest first) under the direction bins its blocking cap overlaps
            start[:] = 0
            for a in range(cnt):
                k = order[a]
                rk = r[i, k]
                if rk <= 1e-9:
                    pn[a] = 0
                    continue
                uz = min(1.0, max(-1.0, L[i, k, 2] / rk))
                alpha = math.pi if rk <= radius else math.asin(radius / rk) * (1.0 + 1e-9) + 1e-9
                theta = math.acos(uz)
                lo, hi = theta - alpha, theta + alpha
                zlo = -1.0 if hi >= math.pi else math.cos(hi)
                zhi = 1.0 if lo <= 0.0 else math.cos(lo)
                z0[a] = min(_NZ - 1, max(0, int((zlo + 1.0) * 0.5 * _NZ)))
                z1[a] = min(_NZ - 1, max(0, int((zhi + 1.0) * 0.5 * _NZ)))
                if lo <= 0.0 or hi >= math.pi:  # the cap holds a pole: every azimuth
                    p0[a], pn[a] = 0, _NP
                else:
                    dphi = math.asin(min(1.0, math.sin(alpha) / math.sin(theta)))
                    phi = math.atan2(L[i, k, 1], L[i, k, 0])
                    first = int(math.floor((phi - dphi + math.pi) / (2.0 * math.pi) * _NP))
                    last = int(math.floor((phi + dphi + math.pi) / (2.0 * math.pi) * _NP))
                    p0[a], pn[a] = first, min(_NP, last - first + 1)
                for zb in range(z0[a], z1[a] + 1):
                    for c in range(pn[a]):
                        start[zb * _NP + (p0[a] + c) % _NP + 1] += 1
            for b in range(nb):
                start[b + 1] += start[b]
            items = np.empty(start[nb], np.int64)
            fill[:] = 0
            for a in range(cnt):
                for zb in range(z0[a], z1[a] + 1):
                    for c in range(pn[a]):
                        b = zb * _NP + (p0[a] + c) % _NP
                        items[start[b] + fill[b]] = order[a]
                        fill[b] += 1
        for a in range(cnt):
            j = order[a]
            rj = r[i, j]
            if rj <= 1e-9 or not want[i, j]:
                continue
            ux, uy, uz = L[i, j, 0] / rj, L[i, j, 1] / rj, L[i, j, 2] / rj
            reach = rj * rj + rad2
            if binned:  # the k filed under j's direction, nearest first
                b = _dir_bin(ux, uy, uz)
                near, first, last = items, start[b], start[b + 1]
            else:  # every candidate, nearest first
                near, first, last = order, 0, cnt
            for q in range(first, last):
                k = near[q]
                rk2 = r[i, k] * r[i, k]
                if rk2 >= reach:
                    break
                if k == j:
                    continue
                t = ux * L[i, k, 0] + uy * L[i, k, 1] + uz * L[i, k, 2]
                if t > 0.0 and t < rj - 1e-6 and rk2 - t * t < rad2:
                    out[i, j] = True
                    break
    return out


@njit(cache=True)
def in_view(b: np.ndarray, bases: np.ndarray, tan_half: float) -> np.ndarray:
    """(K,) bool: which unit bearings ``b`` (K, 3), body frame, fall inside at least one camera's square
    field of view; ``bases`` (C, 3, 3) the cameras' axes as rows (x, y, optical axis z) in the body frame."""
    out = np.zeros(b.shape[0], np.bool_)
    for q in range(b.shape[0]):
        bx, by, bz = b[q, 0], b[q, 1], b[q, 2]
        for c in range(bases.shape[0]):
            z = bases[c, 2, 0] * bx + bases[c, 2, 1] * by + bases[c, 2, 2] * bz
            if z <= 1e-9:
                continue
            lim = tan_half * z
            if abs(bases[c, 0, 0] * bx + bases[c, 0, 1] * by + bases[c, 0, 2] * bz) <= lim and \
                    abs(bases[c, 1, 0] * bx + bases[c, 1, 1] * by + bases[c, 1, 2] * bz) <= lim:
                out[q] = True
                break
    return out


def warm_up() -> None:
    """Compile (or load from the cache) ``advance`` with the types the world uses, before the run starts."""
    from mavswarm.world.autopilot import AutopilotParams
    from mavswarm.world.vehicle import G, Mixer, VehicleParams

    vp, app = VehicleParams(), AutopilotParams()
    mixer = Mixer.for_params(vp)
    x, v, W, x_d, v_d, hold, a = (np.zeros((1, 3)) for _ in range(7))
    R = np.eye(3)[None].copy()
    rotor = np.full((1, 4), vp.mass * G / 4)
    advance(x, v, R, W, rotor, x_d, v_d, np.zeros(1), np.zeros(1, np.bool_), hold, a, mixer.A, mixer.A_inv,
            params_vector(vp, app, G, 0.002), 0.002, 1)
    occluded(np.zeros((1, 1, 3)), np.zeros((1, 1)), np.zeros((1, 1), np.bool_), 0.1, np.zeros((1, 1), np.bool_))
    in_view(np.zeros((1, 3)), np.eye(3)[None].copy(), 1.0)
