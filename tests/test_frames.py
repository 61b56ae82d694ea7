"""ENU/NED, FLU/FRD and quaternion conversions against hand-computed values."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mavswarm.wire import frames as f


def test_vectors_enu_ned_flu_frd_by_hand():
    # 1 m east, 2 m north, 3 m up is 2 m north, 1 m east, 3 m down
    assert f.enu_to_ned([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert f.ned_to_enu([2.0, 1.0, -3.0]).tolist() == [1.0, 2.0, 3.0]
    # forward 1, left 2, up 3 is forward 1, right -2, down -3
    assert f.flu_to_frd([1.0, 2.0, 3.0]).tolist() == [1.0, -2.0, -3.0]
    assert f.frd_to_flu([1.0, -2.0, -3.0]).tolist() == [1.0, 2.0, 3.0]
    batch = np.arange(12.0).reshape(4, 3)
    assert np.array_equal(f.ned_to_enu(f.enu_to_ned(batch)), batch)
    # the bridge's per-message forms: plain floats, the same conventions
    assert f.enu_ned3((1, 2, 3)) == (2.0, 1.0, -3.0)
    assert f.enu_ned3(f.enu_ned3((1.5, -2.0, 0.25))) == (1.5, -2.0, 0.25)
    assert f.flu_frd3((1, 2, 3)) == (1.0, -2.0, -3.0)
    assert all(type(c) is float for c in f.enu_ned3(np.array([1, 2, 3])))


def test_quaternion_rotation_by_hand():
    # 90 deg about z (x, y, z, w) = (0, 0, sin 45, cos 45): x -> y, y -> -x, z stays
    q = (0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5))
    assert f.quat_rotate(q, (1.0, 0.0, 0.0)) == pytest.approx((0.0, 1.0, 0.0), abs=1e-15)
    assert f.quat_rotate(q, (0.0, 1.0, 0.0)) == pytest.approx((-1.0, 0.0, 0.0), abs=1e-15)
    assert f.quat_rotate(q, (0.0, 0.0, 2.0)) == pytest.approx((0.0, 0.0, 2.0), abs=1e-15)
    assert f.quat_rotate(q, (0.0, 1.0, 0.0), inverse=True) == pytest.approx((1.0, 0.0, 0.0), abs=1e-15)
    # 180 deg about x: y -> -y, z -> -z
    assert f.quat_rotate((1.0, 0.0, 0.0, 0.0), (1.0, 2.0, 3.0)) == pytest.approx((1.0, -2.0, -3.0))


def test_yaw_conventions_by_hand():
    # ENU yaw 0 faces east = NED heading 90 deg; ENU yaw 90 deg faces north = heading 0
    assert f.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)
    assert f.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)
    assert f.yaw_enu_to_ned(math.pi) == pytest.approx(-math.pi / 2)  # facing west
    assert f.yaw_ned_to_enu(f.yaw_enu_to_ned(0.3)) == pytest.approx(0.3)


def test_level_attitudes_by_hand():
    # level, facing east (ENU yaw 0): MAVLink heading 90 deg -> q = (cos 45, 0, 0, sin 45) (w, x, y, z)
    q = f.mavlink_q_from_enu_flu([0.0, 0.0, 0.0, 1.0])
    assert q == pytest.approx([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
    # level, facing north (ENU yaw 90): MAVLink identity
    qn = Rotation.from_euler("z", 90, degrees=True).as_quat()
    assert f.mavlink_q_from_enu_flu(qn) == pytest.approx([1.0, 0.0, 0.0, 0.0], abs=1e-12)
    # and back
    back = f.q_enu_flu_from_mavlink([1.0, 0.0, 0.0, 0.0])
    assert back == pytest.approx(qn)


def test_pitch_up_by_hand():
    """Nose up 10 deg facing north: in ENU/FLU that is a rotation about the body's left axis by -10 deg
    (y left, nose up = negative rotation about +y); in NED/FRD a positive pitch of 10 deg."""
    R_enu_flu = Rotation.from_euler("ZY", [90, -10], degrees=True).as_matrix()  # intrinsic: yaw, then about body y
    q = f.mavlink_q_from_enu_flu(Rotation.from_matrix(R_enu_flu).as_quat())
    yaw, pitch, roll = Rotation.from_quat(f.quat_wxyz_to_xyzw(q)).as_euler("ZYX", degrees=True)
    assert (yaw, pitch, roll) == pytest.approx((0.0, 10.0, 0.0), abs=1e-9)
    # the nose (body x) points north and up in ENU
    nose = R_enu_flu @ [1.0, 0.0, 0.0]
    assert nose == pytest.approx([0.0, math.cos(math.radians(10)), math.sin(math.radians(10))])


@pytest.mark.parametrize("seed", range(8))
def test_quaternion_arithmetic_matches_the_matrix_form(seed):
    R = Rotation.random(random_state=seed).as_matrix()
    q = f.mavlink_q_from_enu_flu(Rotation.from_matrix(R).as_quat())
    assert q[0] >= 0.0
    R_ned_frd = Rotation.from_quat(f.quat_wxyz_to_xyzw(q)).as_matrix()
    assert np.allclose(R_ned_frd, f.R_ned_frd_from_enu_flu(R), atol=1e-12)
    assert np.allclose(f.quat_to_matrix(f.q_enu_flu_from_mavlink(q)), R, atol=1e-12)
    # a body vector seen either way is the same physical vector
    b_flu = np.array([0.3, -0.2, 0.9])
    assert np.allclose(f.ned_to_enu(R_ned_frd @ f.flu_to_frd(b_flu)), R @ b_flu, atol=1e-12)
    # and the quaternion rotation the bridge uses is the matrix's
    q_xyzw = Rotation.from_matrix(R).as_quat()
    assert np.allclose(f.quat_rotate(q_xyzw, b_flu), R @ b_flu, atol=1e-12)
    assert np.allclose(f.quat_rotate(q_xyzw, b_flu, inverse=True), R.T @ b_flu, atol=1e-12)


def test_local_frame_with_yaw_offset_by_hand():
    origin = np.array([10.0, -5.0, 0.0])
    # a local frame turned 90 deg: its x axis points north in the world
    p_world = np.array([10.0, -3.0, 2.0])  # 2 m north of the origin, 2 m up
    p_local = f.world_to_local(p_world, origin, math.pi / 2)
    assert p_local == pytest.approx([2.0, 0.0, 2.0])
    assert f.local_to_world(p_local, origin, math.pi / 2) == pytest.approx(p_world)
    # in that local frame's NED form, "north" is the local y axis: the point is 2 m along local x = local east
    assert f.enu_to_ned(p_local) == pytest.approx([0.0, 2.0, -2.0])
