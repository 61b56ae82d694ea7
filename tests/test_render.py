"""The renderer's compiled projection of a scene against the camera model and OpenCV (the simulated cameras)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mavswarm.camera import CameraModel
from mavswarm.world.render import _SEG, _UNIT, NEAR, CameraRenderer, Look, Scene, body_panels, scene_outlines


def test_scene_outlines_project_as_opencv_and_cull_back_faces_and_the_near_plane():
    """Each drawn panel's outline points are where ``cv2.projectPoints`` puts them through a distorted lens;
    only panels whose printed side faces the camera are drawn; an object partly nearer than the near plane is
    left out; the distance is the camera's to the middle of the object's panels."""
    dist = np.array([-0.12, 0.03, 0.001, -0.002, 0.0])
    cam = CameraModel.from_fov(90.0, 480, dist=dist)
    rng = np.random.default_rng(3)
    R_cw = Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix()
    x_cam = np.array([0.2, -0.1, 0.05])
    bodies = [body_panels(x_cam + R_cw.T @ np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(1.0, 3.0)]),
                          Rotation.random(random_state=k).as_matrix(), 0.3, 0.2, 0.41) for k in range(5)]
    bodies.append(body_panels(x_cam + R_cw.T @ np.array([0.0, 0.0, 0.1]), np.eye(3), 0.3, 0.2, 0.41))  # through the near plane
    scene = Scene.of(bodies)
    uv = np.empty((36, _UNIT.shape[0], 2))
    info = np.empty((6, 4))
    n = scene_outlines(scene.centre, scene.e1, scene.e2, scene.normal, scene.first, scene.base, np.arange(6), R_cw, x_cam,
                       cam.K, dist, True, uv, info)
    assert n == 5  # the sixth is cut by the near plane
    rvec, _ = cv2.Rodrigues(R_cw)
    for k in range(n):
        r0, rows = int(info[k, 0]), int(info[k, 1])
        o = bodies[k]
        faces = [t for t in range(6) if (R_cw @ o.normal[t]) @ (R_cw @ (o.centre[t] - x_cam)) < 0]
        assert rows == len(faces) and 1 <= rows <= 3
        size = np.array([o.half, o.radius, o.radius * o.inner_ratio])[_SEG]
        for row, t in zip(range(r0, r0 + rows), faces):
            pts = o.centre[t] + (size * _UNIT[:, 0])[:, None] * o.e1[t] + (size * _UNIT[:, 1])[:, None] * o.e2[t]
            want, _ = cv2.projectPoints(pts, rvec, -R_cw @ x_cam, cam.K, dist)
            np.testing.assert_allclose(uv[row], want.reshape(-1, 2), atol=1e-6)
        assert abs(info[k, 3] - np.linalg.norm(o.centre.mean(axis=0) - x_cam)) < 1e-12
        assert (R_cw @ (o.centre - x_cam).T)[2].min() >= NEAR


def test_a_scene_and_its_panels_render_the_same_image_and_select_draws_a_subset():
    """``render`` of a ``Scene`` with ``select`` is the image of just those objects given as panels."""
    cam = CameraModel.from_fov(90.0, 320)
    r = CameraRenderer(cam, Look(), 0)
    bodies = [body_panels(np.array([x, 0.1, z]), Rotation.from_euler("z", 0.4 * k).as_matrix(), 0.3, 0.2, 0.41)
              for k, (x, z) in enumerate([(-0.5, 1.5), (0.3, 1.0), (0.6, 2.5)])]
    scene = Scene.of(bodies)
    a = r.render(np.eye(3), np.zeros(3), scene, rng=np.random.default_rng(1), select=np.array([0, 2], np.int64))
    b = r.render(np.eye(3), np.zeros(3), [bodies[0], bodies[2]], rng=np.random.default_rng(1))
    c = r.render(np.eye(3), np.zeros(3), bodies, rng=np.random.default_rng(1))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.mark.parametrize("sigma", [0.3, 0.6, 1.0, 1.7])
def test_the_compiled_blur_is_opencvs_to_the_last_bit(sigma):
    """``blur_boxes`` with ``gaussian_taps``: each region as OpenCV's 8-bit GaussianBlur of that region alone, on
    random images and regions of every shape down to one pixel (the renderer blurs what it drew with it)."""
    from mavswarm.world.render import blur_boxes, gaussian_taps

    taps = gaussian_taps(sigma)
    assert taps is not None and taps.size == (int(round(sigma * 6 + 1)) | 1) and int(taps.sum()) == 256
    rng = np.random.default_rng(int(sigma * 10))
    for _ in range(300):
        h, w = (int(v) for v in rng.integers(1, 60, 2))
        img = rng.integers(0, 256, (h, w)).astype(np.uint8)
        if rng.random() < 0.5:  # flat with a few drawn blocks, as a render is
            img = np.full((h, w), 158, np.uint8)
            for _ in range(3):
                y, x = rng.integers(0, h), rng.integers(0, w)
                img[y:y + rng.integers(1, 20), x:x + rng.integers(1, 20)] = rng.integers(0, 256)
        x0, x1 = sorted(int(v) for v in rng.integers(0, w + 1, 2))
        y0, y1 = sorted(int(v) for v in rng.integers(0, h + 1, 2))
        if x1 == x0 or y1 == y0:
            continue
        want = img.copy()
        want[y0:y1, x0:x1] = cv2.GaussianBlur(img[y0:y1, x0:x1], (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
        blur_boxes(img, np.array([[x0, y0, x1, y1]], np.int64), taps, np.empty(w + taps.size, np.int32),
                   np.empty((taps.size + 1, w + taps.size), np.int32))
        assert np.array_equal(img, want), (h, w, x0, y0, x1, y1)


def test_blurring_what_was_drawn_cluster_by_cluster_is_blurring_it_all_at_once():
    """On a flat background, the clusters of drawn boxes grown by the blur's margin (``merge_regions``), each blurred
    on its own, give the image one blur of their common box gives, and the flat level stays where nothing was drawn."""
    from mavswarm.world.render import merge_regions

    rng = np.random.default_rng(3)
    for _ in range(200):
        h, w = 120, 160
        img = np.full((h, w), 158, np.uint8)
        boxes = []
        for _ in range(int(rng.integers(1, 7))):
            x, y = int(rng.integers(-10, w)), int(rng.integers(-10, h))
            bw, bh = int(rng.integers(1, 40)), int(rng.integers(1, 40))
            x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + bw, w), min(y + bh, h)
            if x1 > x0 and y1 > y0:
                img[y0:y1, x0:x1] = rng.integers(0, 256, (y1 - y0, x1 - x0))
                boxes.append((x0, y0, x1, y1))
        if not boxes:
            continue
        m = int(math.ceil(3 * 0.6)) + 1
        X0, Y0 = max(min(b[0] for b in boxes) - m, 0), max(min(b[1] for b in boxes) - m, 0)
        X1, Y1 = min(max(b[2] for b in boxes) + m, w), min(max(b[3] for b in boxes) + m, h)
        want = img.copy()
        want[Y0:Y1, X0:X1] = cv2.GaussianBlur(img[Y0:Y1, X0:X1], (0, 0), 0.6, borderType=cv2.BORDER_REPLICATE)
        b = np.array(boxes, np.int64)
        out = np.empty_like(b)
        regions = out[:merge_regions(b, m, w, h, out)].tolist()
        for i, a in enumerate(regions):  # none overlaps another
            assert all(not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]) for b in regions[i + 1:])
        for x0, y0, x1, y1 in regions:
            img[y0:y1, x0:x1] = cv2.GaussianBlur(img[y0:y1, x0:x1], (0, 0), 0.6, borderType=cv2.BORDER_REPLICATE)
        assert np.array_equal(img, want)


def test_the_noise_on_what_was_drawn_and_the_noisy_background_elsewhere_is_opencvs():
    """``add_noise``: on a flat image but for some regions, the regions' pixels with the noise added and the rest
    copied from the noisy flat background give what OpenCV's saturating add and subtract over the whole image give."""
    from mavswarm.world.render import add_noise

    rng = np.random.default_rng(8)
    h, w, pad, level = 90, 120, 16, 158
    pos = rng.integers(0, 8, (h + pad, w + pad)).astype(np.uint8)
    neg = rng.integers(0, 8, (h + pad, w + pad)).astype(np.uint8)
    pos[0, :] = 255  # saturating both ways
    neg[1, :] = 255
    noisy = cv2.subtract(cv2.add(np.full(pos.shape, level, np.uint8), pos), neg)
    for _ in range(200):
        img = np.full((h, w), level, np.uint8)
        regions = []
        for _ in range(int(rng.integers(0, 5))):
            x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
            box = (x0, y0, min(x0 + int(rng.integers(1, 50)), w), min(y0 + int(rng.integers(1, 50)), h))
            if all(not (box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3]) for b in regions):
                regions.append(box)
                img[box[1]:box[3], box[0]:box[2]] = rng.integers(0, 256, (box[3] - box[1], box[2] - box[0]))
        dx, dy = (int(v) for v in rng.integers(0, pad, 2))
        want = cv2.subtract(cv2.add(img, pos[dy:dy + h, dx:dx + w]), neg[dy:dy + h, dx:dx + w])
        add_noise(img, np.array(regions, np.int64).reshape(-1, 4), pos, neg, noisy, dx, dy)
        assert np.array_equal(img, want)


def test_a_rig_drawn_in_one_call_is_the_rig_drawn_step_by_step():
    """``RigRenderer.images`` draws the cameras that see MAVs and no obstacle in one compiled call (``render_rig``):
    the same images, to the bit, and the same draws of the noise generator, as ``CameraRenderer.render``'s steps one
    by one (objects in order, the clusters' regions, their blur, the noise) - crowds, lattices of equally far MAVs,
    tilted MAVs, obstacles in some cameras, MAVs at the edge of the view; into given buffers and into new images."""
    from mavswarm.params import SensorParams
    from mavswarm.world.render import RigRenderer

    params = SensorParams(mode="images")
    one, steps = RigRenderer(params, seed=4), RigRenderer(params, seed=4)
    steps.renderer.one_call = False
    rng = np.random.default_rng(21)
    drawn_together = 0
    for case in range(60):
        n = int(rng.integers(2, 14))
        if case % 4 == 0:  # a lattice: many MAVs equally far from the observer
            g = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3) * float(rng.uniform(0.5, 1.5))
            x = g[:n]
        else:
            x = rng.uniform(-3, 3, (n, 3))
        R = Rotation.from_rotvec(rng.normal(0, 0.3 if case % 2 else 0.0, (n, 3))).as_matrix()
        spheres = (rng.uniform(-3, 3, (1, 3)), np.array([0.5])) if case % 3 == 0 else (np.zeros((0, 3)), np.zeros(0))
        near = np.arange(1, n)
        seed = int(rng.integers(1 << 30))
        buffers = [np.full((params.camera_model().height, params.camera_model().width), 7, np.uint8) for _ in one.bases]
        a_rng, b_rng = np.random.default_rng(seed), np.random.default_rng(seed)
        a = one.images(0, x, R, near, spheres, a_rng, out=buffers if case % 2 else None)
        b = steps.images(0, x, R, near, spheres, b_rng)
        assert len(a) == len(b)
        for sa, sb in zip(a, b):
            assert type(sa) is type(sb)
            assert np.array_equal(one.image(sa), steps.image(sb)), case
            drawn_together += isinstance(sa, np.ndarray)
        assert a_rng.integers(1 << 62) == b_rng.integers(1 << 62)  # as many draws of the noise generator
    assert drawn_together > 100
