"""Frame conversions between mavswarm (ENU world/local, FLU body) and MAVLink (NED local, FRD body).

Pure functions, each its own inverse where the maths is (DESIGN.md section 4; REP 103 and MAVLink's
MAV_FRAME_LOCAL_NED / body FRD conventions):

    p_ned = M p_enu,  M = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]      (x north = y north, y east = x east, z down)
    v_frd = F v_flu,  F = diag(1, -1, -1)                          (forward, right, down)
    R_ned_frd = M R_enu_flu F                                      (body -> local, both conventions)
    yaw_ned = pi/2 - yaw_enu                                       (heading from north, clockwise)

Quaternions: mavswarm (and Foxglove) order (x, y, z, w); MAVLink's ``q`` fields are (w, x, y, z).
A vehicle's local frame (origin at its take-off point, its own yaw offset in the world) is the same set of
axes in either convention: ``world_to_local`` / ``local_to_world`` handle the offset on the ENU side.
"""

from __future__ import annotations

import math

import numpy as np

M_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # its own inverse and transpose
F_FLU_FRD = np.diag([1.0, -1.0, -1.0])  # its own inverse and transpose


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """(..., 3) vectors from ENU (east, north, up) to NED (north, east, down)."""
    v = np.asarray(v, float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the swap is its own inverse


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """(..., 3) body vectors from FLU (forward, left, up) to FRD (forward, right, down)."""
    v = np.asarray(v, float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


frd_to_flu = flu_to_frd


def R_ned_frd_from_enu_flu(R_enu_flu: np.ndarray) -> np.ndarray:
    """(3, 3) attitude body FLU -> ENU as body FRD -> NED."""
    return M_ENU_NED @ np.asarray(R_enu_flu, float) @ F_FLU_FRD


R_enu_flu_from_ned_frd = R_ned_frd_from_enu_flu  # M and F are involutions


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, float)
    return np.array([q[1], q[2], q[3], q[0]])


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, float)
    return np.array([q[3], q[0], q[1], q[2]])


def quat_mul(a, b) -> tuple[float, float, float, float]:
    """Hamilton product of (x, y, z, w) quaternions: R(a b) = R(a) R(b)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def quat_rotate(q, v, inverse: bool = False) -> tuple[float, float, float]:
    """R(q) v for an (x, y, z, w) unit quaternion and a 3-vector (R(q)^T v with ``inverse``):
    v + 2 w (u x v) + 2 u x (u x v), u the vector part."""
    x, y, z, w = q
    if inverse:
        x, y, z = -x, -y, -z
    vx, vy, vz = v
    cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx  # u x v
    return (vx + 2.0 * (w * cx + y * cz - z * cy),
            vy + 2.0 * (w * cy + z * cx - x * cz),
            vz + 2.0 * (w * cz + x * cy - y * cx))


# The bridge converts one message at a time: these per-vector forms are plain float arithmetic (a numpy
# call per component costs more than the arithmetic, ~40 of them a frame).
def enu_ned3(v) -> tuple[float, float, float]:
    """One vector ENU -> NED (or back: the swap is its own inverse)."""
    return (float(v[1]), float(v[0]), -float(v[2]))


def flu_frd3(v) -> tuple[float, float, float]:
    """One body vector FLU -> FRD (or back)."""
    return (float(v[0]), -float(v[1]), -float(v[2]))


# M and F as rotations: M is 180 deg about (1, 1, 0)/sqrt(2), F is 180 deg about x
Q_M = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)
Q_F = (1.0, 0.0, 0.0, 0.0)


def q_enu_flu_from_mavlink(q_wxyz) -> tuple[float, float, float, float]:
    """MAVLink attitude (w, x, y, z; body FRD -> local NED) as (x, y, z, w) body FLU -> local ENU:
    R_enu_flu = M R_ned_frd F, i.e. q_M q q_F (quaternion arithmetic: this runs for every frame)."""
    w, x, y, z = (float(c) for c in q_wxyz)
    q = quat_mul(quat_mul(Q_M, (x, y, z, w)), Q_F)
    return q if q[3] >= 0 else (-q[0], -q[1], -q[2], -q[3])


def mavlink_q_from_enu_flu(q_xyzw: np.ndarray) -> np.ndarray:
    """(x, y, z, w) body FLU -> local ENU as MAVLink's (w, x, y, z) body FRD -> local NED, w >= 0."""
    q = quat_xyzw_to_wxyz(quat_mul(quat_mul(Q_M, np.asarray(q_xyzw, float)), Q_F))
    return q if q[0] >= 0 else -q


def quat_to_matrix(q) -> np.ndarray:
    """(x, y, z, w) quaternion -> (3, 3) rotation matrix (normalized first). In plain float arithmetic: every
    agent turns its frame's measurements with it 30 times a second (the norm summed in order, as numpy's)."""
    x, y, z, w = (float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def wrap_pi(a: float) -> float:
    """Angle in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def yaw_enu_to_ned(yaw_enu: float) -> float:
    """Yaw from the x (east) axis counter-clockwise -> heading from north clockwise [rad]."""
    return wrap_pi(math.pi / 2.0 - yaw_enu)


yaw_ned_to_enu = yaw_enu_to_ned


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def world_to_local(p_world: np.ndarray, origin_world: np.ndarray, yaw_world: float) -> np.ndarray:
    """A world ENU point in a local ENU frame whose origin is ``origin_world`` and whose x axis points at
    ``yaw_world`` [rad] in the world."""
    return yaw_matrix(yaw_world).T @ (np.asarray(p_world, float) - np.asarray(origin_world, float))


def local_to_world(p_local: np.ndarray, origin_world: np.ndarray, yaw_world: float) -> np.ndarray:
    return yaw_matrix(yaw_world) @ np.asarray(p_local, float) + np.asarray(origin_world, float)
