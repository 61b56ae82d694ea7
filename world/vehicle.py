"""Rigid-body quadrotor dynamics, batched over vehicles (the paper's eq. 1, written z-up).

    x' = v
    m v' = -m g e3 + f R e3 - c_d v
    R' = R hat(W)
    J W' + W x J W = M

Translation is integrated with RK4 (force held over the step), rotation with the exponential map plus a
first-order re-orthonormalisation, so R stays in SO(3). Shapes: N vehicles, x/v/W (N, 3), R (N, 3, 3)
(body -> world), rotor thrusts (N, 4).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mavswarm.params import G, VehicleParams

E3 = np.array([0.0, 0.0, 1.0])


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


def gyroscopic(W: np.ndarray, J_diag: np.ndarray) -> np.ndarray:
    """W x J W for a diagonal inertia J: (Wy Wz (Jz - Jy), Wz Wx (Jx - Jz), Wx Wy (Jy - Jx)); W (N, 3)."""
    return W[:, [1, 2, 0]] * W[:, [2, 0, 1]] * (J_diag[[2, 0, 1]] - J_diag[[1, 2, 0]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (several times faster than np.cross at small N)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def hat(w: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) skew-symmetric matrices, hat(w) @ u = w x u."""
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -w[:, 2], w[:, 1]
    K[:, 1, 0], K[:, 1, 2] = w[:, 2], -w[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -w[:, 1], w[:, 0]
    return K


def expm_so3(phi: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, batched: (N, 3) rotation vectors -> (N, 3, 3) rotation matrices.

    exp(hat(phi)) = I + sin(t)/t hat(phi) + (1 - cos t)/t^2 (phi phi^T - t^2 I),  t = |phi|.
    """
    theta2 = np.einsum("ij,ij->i", phi, phi)
    theta = np.sqrt(theta2)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(theta) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(theta)) / (safe * safe))
    out = a[:, None, None] * hat(phi) + b[:, None, None] * (phi[:, :, None] * phi[:, None, :])
    diag = 1.0 - b * theta2
    out[:, 0, 0] += diag
    out[:, 1, 1] += diag
    out[:, 2, 2] += diag
    return out


def allocate(f: np.ndarray, M: np.ndarray, params: VehicleParams, mixer: Mixer) -> np.ndarray:
    """Rotor thrusts (N, 4) realising collective thrust f (N,) and moments M (N, 3), clipped to [0, f_max]."""
    wrench = np.concatenate([f[:, None], M], axis=1)
    rotor = wrench @ mixer.A_inv.T
    return np.clip(rotor, 0.0, params.rotor_max)


def step(
    s: VehicleState,
    rotor_cmd: np.ndarray,
    dt: float,
    params: VehicleParams,
    mixer: Mixer,
    disturbance: np.ndarray | None = None,
) -> VehicleState:
    """Advance the N vehicles by ``dt`` [s] under commanded rotor thrusts (N, 4) [N]; returns the new state.

    ``disturbance`` (N, 3) is an external force in the world frame [N] (e.g. wind); None for none.
    """
    if params.motor_tau > 0.0:
        # first-order motor lag, exact discretisation
        alpha = 1.0 - np.exp(-dt / params.motor_tau)
        rotor = s.rotor + alpha * (rotor_cmd - s.rotor)
    else:
        rotor = rotor_cmd
    rotor = np.clip(rotor, 0.0, params.rotor_max)
    wrench = rotor @ mixer.A.T  # (N, 4): f, Mx, My, Mz
    f, M = wrench[:, 0], wrench[:, 1:]
    m = params.mass

    # m v' = -m g e3 + f R e3 - c_d v (+ disturbance), force held over the step: the ODE is linear,
    # v' = c - k v, and RK4 applied to it reduces to the closed form below (same numbers, fewer operations)
    c = (f / m)[:, None] * s.R[:, :, 2]
    c[:, 2] -= G
    if disturbance is not None:
        c = c + disturbance / m
    kap = params.drag / m * dt
    acc = c - (params.drag / m) * s.v
    v_new = s.v + (dt * (1.0 - kap / 2.0 + kap**2 / 6.0 - kap**3 / 24.0)) * acc
    x_new = s.x + dt * s.v + (dt * dt * (0.5 - kap / 6.0 + kap**2 / 24.0)) * acc

    # J W' = M - W x J W: RK4 on W
    Jd = np.asarray(params.inertia)

    def wdot(W: np.ndarray) -> np.ndarray:
        return (M - gyroscopic(W, Jd)) / Jd

    k1 = wdot(s.W)
    k2 = wdot(s.W + 0.5 * dt * k1)
    k3 = wdot(s.W + 0.5 * dt * k2)
    k4 = wdot(s.W + dt * k3)
    W_new = s.W + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    # R' = R hat(W): exponential map with the mid-step rate, then R <- R (3I - R^T R) / 2
    R_new = s.R @ expm_so3(0.5 * (s.W + W_new) * dt)
    R_new = 1.5 * R_new - 0.5 * (R_new @ (np.swapaxes(R_new, 1, 2) @ R_new))
    return VehicleState(x=x_new, v=v_new, R=R_new, W=W_new, rotor=rotor)
