"""The detections-mode sensor model: range, field of view, occlusion, noise statistics."""

import dataclasses
import platform
import subprocess
import sys

import numpy as np
import pytest

from mavswarm.env import Obstacles
from mavswarm.world.sensors import SensorModel, SensorParams

NOISELESS = SensorParams(sigma_a_px=0.0, sigma_bearing_px=0.0, dropout=0.0)
I3 = np.eye(3)


def detect(params, x, R=None, obstacles=None, seed=0):
    R = np.repeat(I3[None], len(x), axis=0) if R is None else R
    return SensorModel(params).detect(x, R, obstacles or Obstacles.none(), 0.0, np.random.default_rng(seed))


def test_default_rig_geometry():
    p = SensorParams()
    assert p.focal_px == pytest.approx(240.0)
    assert p.max_range == pytest.approx(240 * 0.2 / 14)  # ~3.4 m: the pattern spans 14 px
    # WhyCon range noise at 2 m: 2 z^2 sigma_a / (f D)
    assert p.range_coeff * 2.0**2 == pytest.approx(2 * 4 * 0.2 / (240 * 0.2))


def test_range_limit():
    r = NOISELESS.max_range
    x = np.array([[0, 0, 0], [r - 0.01, 0, 0], [0, r + 0.01, 0]], float)
    det = detect(NOISELESS, x)
    assert len(det[0]) == 1 and det[0][0] == pytest.approx([r - 0.01, 0, 0])
    assert len(det[2]) == 0  # beyond range of everyone (2 is 4.8 m from 1)


def test_full_sphere_coverage_of_default_rig():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(500, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    assert SensorModel(NOISELESS).in_view(u).all()


def test_field_of_view_of_a_single_camera():
    p = dataclasses.replace(NOISELESS, camera_axes=((1.0, 0.0, 0.0),), fov_deg=90.0)
    m = SensorModel(p)
    inside = np.array([[1, 0.99, 0], [1, 0, -0.99], [1, 0.5, 0.5]], float)
    outside = np.array([[1, 1.01, 0], [-1, 0, 0], [0, 0, 1]], float)
    assert m.in_view(inside).all() and not m.in_view(outside).any()


def test_detections_are_in_body_frame():
    yaw = np.pi / 2  # observer faces +y (world); a neighbour at +y world is straight ahead (+x body)
    R = np.array([[[0, -1, 0], [1, 0, 0], [0, 0, 1]], [[1, 0, 0], [0, 1, 0], [0, 0, 1]]], float)
    assert np.allclose(R[0], [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    x = np.array([[0, 0, 0], [0, 2, 0]], float)
    det = detect(NOISELESS, x, R)
    assert det[0][0] == pytest.approx([2, 0, 0], abs=1e-12)


def test_occlusion_by_another_mav_and_by_obstacle():
    x = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 2, 0]], float)
    det = detect(NOISELESS, x)
    seen = {tuple(np.round(d, 6)) for d in det[0]}
    assert (1.0, 0.0, 0.0) in seen and (2.0, 0.0, 0.0) not in seen  # 2 hides behind 1
    assert (0.0, 2.0, 0.0) in seen
    obst = Obstacles(np.array([[0, 1.0, 0]]), np.zeros((1, 3)), np.array([0.3]))
    det = detect(NOISELESS, x, obstacles=obst)
    seen = {tuple(np.round(d, 6)) for d in det[0]}
    assert (0.0, 2.0, 0.0) not in seen and (1.0, 0.0, 0.0) in seen


def test_detections_are_anonymous_and_shuffled():
    x = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0]], float)
    orders = {tuple(map(tuple, np.round(detect(NOISELESS, x, seed=s)[0], 6))) for s in range(10)}
    assert len(orders) > 1


def test_noise_statistics_match_whycon_formula():
    p = dataclasses.replace(SensorParams(), dropout=0.0)
    m = SensorModel(p)
    rng = np.random.default_rng(7)
    z = 2.5
    L = np.tile([[0.0, 0.0, z]], (20000, 1))
    noisy = m.add_noise(L, rng)
    r = np.linalg.norm(noisy, axis=1)
    assert np.std(r - z) == pytest.approx((p.range_coeff * z**2), rel=0.03)
    assert abs(np.mean(r - z)) < 3 * (p.range_coeff * z**2) / np.sqrt(len(r))
    bearing = np.arccos(np.clip(noisy[:, 2] / r, -1, 1))
    # the angle off the true line of sight is Rayleigh with scale sigma_theta (two perpendicular axes)
    assert np.sqrt(np.mean(bearing**2) / 2) == pytest.approx(p.sigma_bearing, rel=0.03)


def test_dropout_rate():
    p = dataclasses.replace(NOISELESS, dropout=0.2)
    x = np.array([[0, 0, 0], [1, 0, 0]], float)
    seen = sum(len(detect(p, x, seed=s)[0]) for s in range(2000))
    assert seen / 2000 == pytest.approx(0.8, abs=0.03)


def brute_force_visible(params, x, obst):
    """Per pair, per occluder loops: who sees whom (noise-free), for checking the vectorised model."""
    m = SensorModel(params)
    seen = set()
    for i in range(len(x)):
        for j in range(len(x)):
            if i == j:
                continue
            L = x[j] - x[i]
            r = np.linalg.norm(L)
            if params.focal_px * params.pattern_diameter / r < params.min_pixels or not m.in_view(L[None] / r)[0]:
                continue
            u = L / r
            blocked = False
            for k in range(len(x)):
                if k in (i, j):
                    continue
                tk = u @ (x[k] - x[i])
                if 0 < tk < r - 1e-6 and np.sum((x[k] - x[i]) ** 2) - tk**2 < params.occluder_radius**2:
                    blocked = True
            for c, rad in zip(obst.c0, obst.radius):
                to = u @ (c - x[i])
                perp2 = np.sum((c - x[i]) ** 2) - to**2
                if perp2 < rad**2 and to > 0 and to - np.sqrt(max(rad**2 - perp2, 0)) < r:
                    blocked = True
            if not blocked:
                seen.add((i, j))
    return seen


def test_vectorised_model_matches_brute_force():
    rng = np.random.default_rng(11)
    x = rng.uniform(-1.5, 1.5, size=(25, 3))
    obst = Obstacles(np.array([[0.3, 0.2, 0.1]]), np.zeros((1, 3)), np.array([0.4]))
    x = x[np.linalg.norm(x - obst.c0[0], axis=1) > 0.5]
    det = detect(NOISELESS, x, obstacles=obst)
    got = set()
    for i, d in enumerate(det):
        for rel in d:
            j = int(np.argmin(np.linalg.norm(x - (x[i] + rel), axis=1)))
            got.add((i, j))
    assert got == brute_force_visible(NOISELESS, x, obst)
    assert len(got) > 50


def _occluded_reference(L, r, mask, radius):
    """The padded (N, M, M) test the compiled kernel replaced (what detect computed before)."""
    r_safe = np.where(mask & (r > 1e-9), r, 1.0)
    u = L / r_safe[:, :, None]
    tt = u @ np.swapaxes(L, 1, 2)
    perp2 = (r**2)[:, None, :] - tt**2
    blocks = mask[:, None, :] & (tt > 0) & (tt < r[:, :, None] - 1e-6) & (perp2 < radius**2)
    idx = np.arange(L.shape[1])
    blocks[:, idx, idx] = False
    return blocks.any(axis=2)


@pytest.mark.parametrize("layout", ["block", "random", "line"])
def test_compiled_occlusion_equals_the_tensor_test(layout):
    from mavswarm.world import kernel

    rng = np.random.default_rng(5)
    if layout == "block":  # a dense crowd: most candidates hidden behind the first shell
        g = np.arange(6) * 0.5
        x = np.array([(a, b, c) for a in g for b in g for c in g]) + rng.normal(0, 0.02, (216, 3))
    elif layout == "random":
        x = rng.uniform(-3, 3, (80, 3))
    else:  # collinear: every MAV hides the ones behind it
        x = np.c_[np.arange(12) * 0.7, np.zeros(12), np.zeros(12)]
    n = x.shape[0]
    L = np.zeros((n, n - 1, 3))
    for i in range(n):
        L[i] = np.delete(x, i, axis=0) - x[i]
    mask = rng.random((n, n - 1)) > 0.1
    L[~mask] = 0.0
    r = np.linalg.norm(L, axis=2)
    want = _occluded_reference(L, r, mask, 0.15)
    got = kernel.occluded(L, r, mask, 0.15, mask)
    assert want.any() and (~want & mask).any()
    assert np.array_equal(got, want)
    some = mask & (rng.random(mask.shape) > 0.5)  # only where asked, the same answers
    assert np.array_equal(kernel.occluded(L, r, mask, 0.15, some), want & some)
    # both searches, whatever the crowd's size: every candidate against every nearer one, and by direction bins
    assert np.array_equal(kernel.occluded(L, r, mask, 0.15, mask, 1 << 30), want)
    assert np.array_equal(kernel.occluded(L, r, mask, 0.15, mask, 0), want)



_TICKS = """
import resource, sys
import numpy as np
from mavswarm.world.node import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
def tick():  # what a world's tick at 100 MAVs makes and lets go: the sensor model's (N, M, 3) pairs, ~240 kB each
    arrays = [np.ones((100, 99, 3)) for _ in range(8)]
    return sum(float(a[0, 0, 0]) for a in arrays)
for _ in range(5):
    tick()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    tick()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 50)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")
def test_a_worlds_ticks_reuse_their_memory_instead_of_faulting_it_in_again():
    """``keep_freed_memory`` (the world calls it before its first tick): a tick's large arrays come from memory
    glibc kept from the tick before. By default glibc gives the heap's top back when they are freed and faults
    the pages in again on the next tick (at 100 MAVs in flight: 4 500 page faults a second, 490 with it)."""
    faults = {}
    for how in ("default", "keep"):
        r = subprocess.run([sys.executable, "-c", _TICKS, how], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        faults[how] = float(r.stdout.split()[-1])
    assert faults["default"] > 100, faults  # 8 arrays of 58 pages: most of them faulted in again every tick
    assert faults["keep"] < 5, faults
