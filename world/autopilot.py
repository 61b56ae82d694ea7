"""Simulated autopilot, batched over vehicles: a reference model following the acceleration setpoint, and
the geometric SE(3) tracking controller of Lee, Leok, McClamroch, "Geometric tracking control of a
quadrotor UAV on SE(3)", CDC 2010 (the paper's [13]), in z-up form.

Reference model (DESIGN.md section 5):
    v_d <- sat(v_d + a_d dt, v_max),  x_d <- x_d + v_d dt,  reset to the vehicle's state when far.
Controller:
    A = -k_x e_x - k_v e_v + m g e3 + m a_d        (tilt-limited)
    f = A . R e3,  b3d = A / |A|,  R_d = [b2d x b3d, b2d, b3d] with b2d = b3d x b1c / |b3d x b1c|
    e_R = vee(R_d^T R - R^T R_d) / 2,  e_W = W
    M = -k_R e_R - k_W e_W + W x J W
Failsafe: with no setpoint for ``setpoint_timeout`` the vehicle holds the position where it entered it, as
PX4's offboard-loss failsafe does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mavswarm.params import AutopilotParams
from mavswarm.world.vehicle import E3, G, Mixer, VehicleParams, VehicleState, allocate, cross, gyroscopic


@dataclass
class AutopilotState:
    x_d: np.ndarray  # (N, 3) reference position [m]
    v_d: np.ndarray  # (N, 3) reference velocity [m/s]
    yaw_d: np.ndarray  # (N,) desired yaw [rad], world frame
    failsafe: np.ndarray  # (N,) bool: holding position
    hold: np.ndarray  # (N, 3) position held in failsafe

    @staticmethod
    def at(vs: VehicleState, yaw: np.ndarray) -> AutopilotState:
        n = vs.x.shape[0]
        return AutopilotState(
            x_d=vs.x.copy(), v_d=vs.v.copy(), yaw_d=np.asarray(yaw, float).copy(),
            failsafe=np.zeros(n, bool), hold=vs.x.copy(),
        )


def reference_step(ap: AutopilotState, vs: VehicleState, a_d: np.ndarray, dt: float, p: AutopilotParams) -> np.ndarray:
    """Advance the reference model in place; returns the feed-forward acceleration actually used (N, 3)."""
    a_ff = np.where(ap.failsafe[:, None], 0.0, a_d)
    v_d = ap.v_d + a_ff * dt
    speed = np.linalg.norm(v_d, axis=1)
    over = speed > p.v_max
    if over.any():
        v_d[over] *= (p.v_max / speed[over])[:, None]
        a_ff = np.where(over[:, None], 0.0, a_ff)
    v_d = np.where(ap.failsafe[:, None], 0.0, v_d)
    x_d = np.where(ap.failsafe[:, None], ap.hold, ap.x_d + v_d * dt)
    far = np.linalg.norm(vs.x - x_d, axis=1) > p.reset_distance
    if far.any():
        x_d[far] = vs.x[far]
        v_d[far] = np.where(ap.failsafe[far, None], 0.0, vs.v[far])
        ap.hold[far & ap.failsafe] = vs.x[far & ap.failsafe]
    ap.x_d, ap.v_d = x_d, v_d
    return a_ff


def control(
    ap: AutopilotState, vs: VehicleState, a_ff: np.ndarray, vp: VehicleParams, p: AutopilotParams, mixer: Mixer
) -> np.ndarray:
    """Lee et al. SE(3) controller: rotor thrust commands (N, 4) [N] tracking (x_d, v_d, a_ff, yaw_d)."""
    m = vp.mass
    e_x = vs.x - ap.x_d
    e_v = vs.v - ap.v_d
    A = -p.k_x * e_x - p.k_v * e_v + m * G * E3 + m * a_ff
    # tilt limit: keep the horizontal part within tan(tilt_max) of the vertical part, vertical >= 0.1 m g
    A[:, 2] = np.maximum(A[:, 2], 0.1 * m * G)
    horiz = np.linalg.norm(A[:, :2], axis=1)
    limit = np.tan(np.radians(p.tilt_max_deg)) * A[:, 2]
    scale = np.where(horiz > limit, limit / np.maximum(horiz, 1e-12), 1.0)
    A[:, :2] *= scale[:, None]

    b3 = vs.R[:, :, 2]
    f = np.einsum("ij,ij->i", A, b3)
    b3d = A / np.linalg.norm(A, axis=1, keepdims=True)
    cy, sy = np.cos(ap.yaw_d), np.sin(ap.yaw_d)
    # b2d = b3d x b1c with b1c = (cos yaw, sin yaw, 0)
    b2d = np.stack([-b3d[:, 2] * sy, b3d[:, 2] * cy, b3d[:, 0] * sy - b3d[:, 1] * cy], axis=1)
    b2d /= np.linalg.norm(b2d, axis=1, keepdims=True)
    b1d = cross(b2d, b3d)
    R_d = np.stack([b1d, b2d, b3d], axis=2)
    X = np.swapaxes(R_d, 1, 2) @ vs.R  # e_R = vee(R_d^T R - R^T R_d) / 2 = vee(X - X^T) / 2
    e_R = 0.5 * np.stack([X[:, 2, 1] - X[:, 1, 2], X[:, 0, 2] - X[:, 2, 0], X[:, 1, 0] - X[:, 0, 1]], axis=1)
    e_W = vs.W
    Jd = np.asarray(vp.inertia)
    M = -p.k_R * e_R - p.k_W * e_W + gyroscopic(vs.W, Jd)
    return allocate(np.maximum(f, 0.0), M, vp, mixer)
