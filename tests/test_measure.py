"""The detector's compiled measurement (``perception.measure``) against the same figures computed with OpenCV's own
masks: contours filled by ``cv2.drawContours``, ``cv2.erode`` / ``cv2.dilate``, ``cv2.distanceTransform`` and
``cv2.moments`` (the detector's measurement before it was compiled)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from mavswarm.perception import measure as M
from mavswarm.world.render import CameraRenderer, Look
from tests.test_detector import CAM, random_cases, rim_inside

K3, K5 = np.ones((3, 3), np.uint8), np.ones((5, 5), np.uint8)
WIN = np.array([5, 7], np.int32)  # the contours handed over as those of an image window at (5, 7)


def opencv_measure(gray, thr, outer, hole, blur_px):
    """The figures of ``measure_region`` from OpenCV's masks, for the region of ``outer`` / ``hole`` (contours of
    ``gray`` thresholded at ``thr``, image pixels)."""
    bx, by, bw, bh = cv2.boundingRect(outer)
    h, w = gray.shape
    m = max(2, int(0.08 * max(bw, bh)))
    rx0, ry0 = max(bx - m - 2, 0), max(by - m - 2, 0)
    rx1, ry1 = min(bx + bw + m + 2, w), min(by + bh + m + 2, h)
    roi = gray[ry0:ry1, rx0:rx1].astype(np.float64)
    shift = (-rx0, -ry0)
    filled = np.zeros(roi.shape, np.uint8)
    cv2.drawContours(filled, [outer], 0, 1, -1, offset=shift)
    disc = np.zeros(roi.shape, np.uint8)
    cv2.drawContours(disc, [hole], 0, 1, -1, offset=shift)
    cv2.drawContours(disc, [hole], 0, 0, 1, offset=shift)
    near, inside = cv2.dilate(filled, K5), cv2.erode(filled, K3)
    disc_core, disc_near = cv2.erode(disc, K3), cv2.dilate(disc, K5) & inside
    ring_core = inside & (1 - disc_near)
    black, paper = roi[ring_core > 0].mean(), roi[disc_core > 0].mean()
    dark = (paper - roi) / (paper - black)
    inner = cv2.moments(((1.0 - dark) * disc_near).astype(np.float64))
    outer_w = dark * near + (1.0 - dark) * disc_near
    el = M.moment_ellipse(*(cv2.moments(outer_w)[k] for k in ("m00", "m10", "m01", "mu20", "mu11", "mu02")), blur_px)
    el_in = M.moment_ellipse(*(inner[k] for k in ("m00", "m10", "m01", "mu20", "mu11", "mu02")), blur_px)
    dist = cv2.distanceTransform(1 - filled, cv2.DIST_L2, 3)
    rim = (dist > 1.5) & (dist <= m)
    return {"black": black, "paper": paper, "outer": (el[0] + rx0, el[1] + ry0, *el[2:]),
            "inner": (el_in[0] + rx0, el_in[1] + ry0, *el_in[2:]), "rim_n": int(rim.sum()),
            "rim_dark": int((rim & (roi < 0.5 * (black + paper))).sum()), "rim_median": float(np.median(roi[rim])),
            "window": (rx0, ry0, rx1, ry1, m)}


def rings(gray, thr):
    """Each dark region of ``gray`` at ``thr`` with a hole: its contour and its largest hole's (image pixels)."""
    _, dark = cv2.threshold(gray, thr, 255, cv2.THRESH_BINARY_INV)
    contours, hier = cv2.findContours(dark, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    for k in range(len(contours)):
        child, parent = hier[0][k][2], hier[0][k][3]
        if parent != -1 or child == -1 or cv2.contourArea(contours[k]) < 100:
            continue
        holes = []
        while child != -1:
            holes.append(contours[child])
            child = hier[0][child][0]
        yield contours[k], max(holes, key=cv2.contourArea)


@pytest.mark.parametrize("noise", [0.0, 2.0])
def test_compiled_measurement_equals_opencvs_masks(noise):
    """Rendered patterns (tilted to 60 deg, blurred; with and without pixel noise): the same black and white, the
    same ellipses, the same margin. Without noise a pattern's rows are each one run and every figure is OpenCV's
    to rounding; the noise's one-pixel notches in the outline are filled by the rows' runs, which moves the
    ellipse by a few thousandths of a pixel."""
    r = CameraRenderer(CAM, Look(noise_px=noise), seed=11)
    out, n = np.empty(M.N_OUT), 0
    for p, rng in random_cases(60, seed=12):
        if not rim_inside(CAM, p, 12.0):
            continue
        gray = r.render(np.eye(3), np.zeros(3), [p], rng=rng)
        for outer, hole in rings(gray, 128):
            ref = opencv_measure(gray, 128, outer, hole, Look().blur_px)
            x0, y0, x1, y1, m = ref["window"]
            M.measure_region(gray, x0, y0, x1, y1, outer.reshape(-1, 2) - WIN, hole.reshape(-1, 2) - WIN, 5, 7,
                             float(m), Look().blur_px, 0.0, out)  # contours of a window at (5, 7)
            n += 1
            tol = 1e-9 if noise == 0 else 5e-3
            assert out[M.BLACK] == pytest.approx(ref["black"], abs=max(tol, 1e-9) * 100)
            assert out[M.PAPER] == pytest.approx(ref["paper"], abs=max(tol, 1e-9) * 100)
            assert np.allclose(out[M.OUTER:M.OUTER + 5], ref["outer"][:5], atol=tol)
            assert np.allclose(out[M.INNER:M.INNER + 5], ref["inner"][:5], atol=tol)
            rim = (out[M.RIM_N], out[M.RIM_DARK], out[M.RIM_MEDIAN])
            if noise == 0:
                assert rim == (ref["rim_n"], ref["rim_dark"], ref["rim_median"])
            else:
                assert abs(rim[0] - ref["rim_n"]) <= 0.02 * ref["rim_n"] and abs(rim[2] - ref["rim_median"]) <= 1
    assert n > 30


def test_margin_is_opencvs_chamfer_distance_band():
    """The rows' runs' chamfer reach gives the band 1.5 < d <= m of ``cv2.distanceTransform(DIST_L2, 3)`` exactly, on
    ellipses of every size and angle (rows of one run) and where the window's border cuts the band."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        H, W = rng.integers(20, 90, size=2)
        filled = np.zeros((H, W), np.uint8)
        centre = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        axes = (int(rng.integers(2, W // 2 + 3)), int(rng.integers(2, H // 2 + 3)))
        cv2.ellipse(filled, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        if not filled.any() or filled.all():
            continue
        m = int(rng.integers(2, 9))
        dist = cv2.distanceTransform(1 - filled, cv2.DIST_L2, 3)
        ref = (dist > 1.5) & (dist <= m)
        lo = np.array([np.flatnonzero(row)[0] if row.any() else M._NONE for row in filled])
        hi = np.array([np.flatnonzero(row)[-1] if row.any() else -M._NONE for row in filled])
        rows = int(m / 0.955) + 2
        far, near = M.chamfer_reach(int(m * 65536), rows), M.chamfer_reach(98304, rows)
        band = np.zeros_like(ref)
        for y in range(H):
            a, b = M._within(lo, hi, y, far)
            c, d = M._within(lo, hi, y, near)
            for x in range(max(a, 0), min(b, W - 1) + 1):
                band[y, x] = not c <= x <= d
        assert (band == ref).all()


def test_moment_ellipse_of_a_uniform_ellipse_and_what_has_none():
    img = np.zeros((200, 200))
    cv2.ellipse(img, (100, 90), (60, 25), 30.0, 0, 360, 1.0, -1)
    mo = cv2.moments(img)
    cx, cy, a, b, theta, roundness = M.moment_ellipse(mo["m00"], mo["m10"], mo["m01"], mo["mu20"], mo["mu11"], mo["mu02"], 0.0)
    assert (cx, cy) == pytest.approx((100, 90), abs=0.05) and (a, b) == pytest.approx((60.5, 25.5), abs=0.1)  # pixels drawn to the rim
    assert math.degrees(theta) == pytest.approx(30.0, abs=0.5) and roundness == pytest.approx(1.0, abs=0.02)
    assert all(math.isnan(v) for v in M.moment_ellipse(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert all(math.isnan(v) for v in M.moment_ellipse(1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 2.0))  # all blur, no ellipse


def test_contour_stats_are_opencvs_box_area_perimeter_and_moments():
    """``contour_stats`` of ``cv2.findContours``' contours (filled ellipses and boxes, their holes, single pixels
    and lines) against ``cv2.boundingRect``, ``contourArea``, ``arcLength(closed)`` and ``moments``."""
    from mavswarm.perception.measure import contour_stats

    rng = np.random.default_rng(8)
    n = 0
    for k in range(200):
        img = np.zeros((120, 120), np.uint8)
        c = (int(rng.integers(20, 100)), int(rng.integers(20, 100)))
        cv2.ellipse(img, c, (int(rng.integers(1, 40)), int(rng.integers(0, 30))), float(rng.uniform(0, 180)), 0, 360, 255, -1)
        cv2.circle(img, c, int(rng.integers(0, 8)), 0, -1)  # a hole (or a notch)
        img[int(rng.integers(0, 120)), int(rng.integers(0, 120))] = 255  # a lone pixel
        if k % 3 == 0:
            cv2.line(img, (2, 110), (int(rng.integers(3, 60)), 118), 255, 1)  # a line: no area
        contours, _ = cv2.findContours(img, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        for ct in contours:
            m = cv2.moments(ct)
            want = (*cv2.boundingRect(ct), cv2.contourArea(ct), cv2.arcLength(ct, True),
                    m["m00"], m["m10"], m["m01"], m["mu20"], m["mu11"], m["mu02"])
            got = contour_stats(ct.reshape(-1, 2))
            assert got[:4] == want[:4]
            np.testing.assert_allclose(got[4:], want[4:], rtol=1e-9, atol=1e-6)
            n += 1
    assert n > 400
