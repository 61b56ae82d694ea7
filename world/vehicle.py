"""Rigid-body quadrotor dynamics (the paper's eq. 1, written z-up), one compiled function per equation:

    x' = v,  m v' = -m g e3 + f R e3 - c_d v         translate: RK4 with the force held over the step
    J W' + W x J W = M                                euler_rates, rotate: RK4 on W
    R' = R hat(W)                                     expm_so3 + reorthonormalise: R stays in SO(3)
    tau r' = r_cmd - r                                motors: first-order lag, exact discretisation

``rigid_body_step`` composes them for one vehicle and one substep; ``world.kernel.advance`` runs it with the
autopilot for every vehicle. The states of N vehicles: x/v/W (N, 3), R (N, 3, 3) (body -> world), rotor
thrusts (N, 4). The parameters arrive as ``p``, a ``world.kernel.Physics`` record (``p.mass``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from mavswarm.params import G, VehicleParams


@dataclass(frozen=True)
class Mixer:
    """X-configuration mixer: rotor thrusts (4,) <-> collective thrust and body moments (f, Mx, My, Mz)."""

    A: np.ndarray  # (4, 4): [f, Mx, My, Mz] = A @ rotor
    A_inv: np.ndarray

    @staticmethod
    def for_params(p: VehicleParams) -> Mixer:
        d = p.arm / np.sqrt(2.0)
        k = p.yaw_moment_coeff
        # Rotors at 45 deg: front-left, front-right, back-right, back-left (FLU body frame);
        # front-left and back-right spin so that their drag torque is +z.
        pos = np.array([[d, d], [d, -d], [-d, -d], [-d, d]])
        spin = np.array([1.0, -1.0, 1.0, -1.0])
        A = np.vstack([np.ones(4), pos[:, 1], -pos[:, 0], k * spin])
        return Mixer(A=A, A_inv=np.linalg.inv(A))


@dataclass
class VehicleState:
    """Batched state of N vehicles in the world frame (ENU)."""

    x: np.ndarray  # (N, 3) position [m]
    v: np.ndarray  # (N, 3) velocity [m/s]
    R: np.ndarray  # (N, 3, 3) attitude, body -> world
    W: np.ndarray  # (N, 3) body rates [rad/s]
    rotor: np.ndarray = field(default=None)  # (N, 4) current rotor thrusts [N]

    @staticmethod
    def hover(x: np.ndarray, yaw: np.ndarray, params: VehicleParams) -> VehicleState:
        n = x.shape[0]
        rotor = np.full((n, 4), params.mass * G / 4.0)
        return VehicleState(x=x.astype(float).copy(), v=np.zeros((n, 3)), R=yaw_matrices(yaw), W=np.zeros((n, 3)), rotor=rotor)


def yaw_matrices(yaw: np.ndarray) -> np.ndarray:
    """(N,) yaw angles [rad] -> (N, 3, 3) rotations about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((yaw.shape[0], 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


# W x J W for the diagonal inertia J = diag(jx, jy, jz): the gyroscopic moment.
@njit(cache=True, inline="always")
def gyroscopic(w0, w1, w2, p):
    return w1 * w2 * (p.jz - p.jy), w2 * w0 * (p.jx - p.jz), w0 * w1 * (p.jy - p.jx)


# Euler's equation: W' = J^-1 (M - W x J W).
@njit(cache=True, inline="always")
def euler_rates(w0, w1, w2, M0, M1, M2, p):
    g0, g1, g2 = gyroscopic(w0, w1, w2, p)
    return (M0 - g0) / p.jx, (M1 - g1) / p.jy, (M2 - g2) / p.jz


# The motors: tau r' = r_cmd - r, exactly discretised over a substep (alpha = 1 - exp(-dt / tau); alpha = 1
# without lag), each thrust within [0, rotor_max]; ``rotor`` (4,) in place, ``cmd`` (4,) already clipped.
@njit(cache=True, inline="always")
def motors(rotor, cmd, p):
    for j in range(4):
        r_j = rotor[j] + p.alpha * (cmd[j] - rotor[j]) if p.alpha < 1.0 else cmd[j]
        rotor[j] = min(max(r_j, 0.0), p.rotor_max)


# m v' = -m g e3 + f R e3 - c_d v, the force held over the step: the ODE is linear, v' = c - k v, and RK4 on it
# reduces to v += cv a, x += dt v + cx a with a = c - k v (p.cv, p.cx: RK4's polynomial in k dt). x, v (3,) in
# place, R (3, 3) body -> world, f the collective thrust [N].
@njit(cache=True, inline="always")
def translate(x, v, R, f, p):
    for k in range(3):
        c_k = f / p.mass * R[k, 2] - (p.g if k == 2 else 0.0)
        acc = c_k - p.drag / p.mass * v[k]
        x[k] = x[k] + p.dt * v[k] + p.cx * acc
        v[k] = v[k] + p.cv * acc


# J W' + W x J W = M by RK4 over one substep; returns the new body rates.
@njit(cache=True, inline="always")
def rotate(w0, w1, w2, M0, M1, M2, p):
    dt = p.dt
    k10, k11, k12 = euler_rates(w0, w1, w2, M0, M1, M2, p)
    k20, k21, k22 = euler_rates(w0 + 0.5 * dt * k10, w1 + 0.5 * dt * k11, w2 + 0.5 * dt * k12, M0, M1, M2, p)
    k30, k31, k32 = euler_rates(w0 + 0.5 * dt * k20, w1 + 0.5 * dt * k21, w2 + 0.5 * dt * k22, M0, M1, M2, p)
    k40, k41, k42 = euler_rates(w0 + dt * k30, w1 + dt * k31, w2 + dt * k32, M0, M1, M2, p)
    return (w0 + dt / 6.0 * (k10 + 2 * k20 + 2 * k30 + k40),
            w1 + dt / 6.0 * (k11 + 2 * k21 + 2 * k31 + k41),
            w2 + dt / 6.0 * (k12 + 2 * k22 + 2 * k32 + k42))


# Rodrigues: exp(hat(phi)) = I + sin(t)/t hat(phi) + (1 - cos t)/t^2 (phi phi^T - t^2 I), t = |phi|, into E (3, 3)
# (series for t < 1e-6).
@njit(cache=True, inline="always")
def expm_so3(p0, p1, p2, E):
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


# R' = R hat(W) over one substep: R <- R exp(hat(phi)), phi the mid-step rate times dt, then one first-order
# re-orthonormalisation R <- R (3 I - R^T R) / 2. R (3, 3) in place; E, Rn (3, 3) scratch.
@njit(cache=True, inline="always")
def attitude_step(R, w0, w1, w2, n0, n1, n2, p, E, Rn):
    expm_so3(0.5 * (w0 + n0) * p.dt, 0.5 * (w1 + n1) * p.dt, 0.5 * (w2 + n2) * p.dt, E)
    for r in range(3):
        for c in range(3):
            Rn[r, c] = R[r, 0] * E[0, c] + R[r, 1] * E[1, c] + R[r, 2] * E[2, c]
    for r in range(3):
        for c in range(3):
            E[r, c] = Rn[0, r] * Rn[0, c] + Rn[1, r] * Rn[1, c] + Rn[2, r] * Rn[2, c]
    for r in range(3):
        for c in range(3):
            R[r, c] = 1.5 * Rn[r, c] - 0.5 * (Rn[r, 0] * E[0, c] + Rn[r, 1] * E[1, c] + Rn[r, 2] * E[2, c])


# One vehicle, one substep of eq. (1) under its rotor thrusts (4,): the mixer A gives the wrench (f, M), then
# translation, body rates and attitude. x, v, W (3,), R (3, 3) in place; wrench (4,), E, Rn (3, 3) scratch.
@njit(cache=True, inline="always")
def rigid_body_step(x, v, R, W, rotor, A, p, wrench, E, Rn):
    for j in range(4):
        wrench[j] = A[j, 0] * rotor[0] + A[j, 1] * rotor[1] + A[j, 2] * rotor[2] + A[j, 3] * rotor[3]
    translate(x, v, R, wrench[0], p)
    w0, w1, w2 = W[0], W[1], W[2]
    n0, n1, n2 = rotate(w0, w1, w2, wrench[1], wrench[2], wrench[3], p)
    W[0], W[1], W[2] = n0, n1, n2
    attitude_step(R, w0, w1, w2, n0, n1, n2, p, E, Rn)
