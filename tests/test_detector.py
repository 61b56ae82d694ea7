"""The pattern detector against rendered images of known truth (DESIGN.md section 6, camera issue)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from mavswarm.camera import CalibrationError, CameraModel
from mavswarm.perception.circle import circle_pose
from mavswarm.perception.detector import DetectorParams, PatternDetector, conic_from_ellipse
from mavswarm.world.render import CameraRenderer, Look, Panels, body_panels

CAM = CameraModel.from_fov(90.0, 480)
D = 0.2
RATIO = 50.0 / 122.0
LOOK = Look()  # blur 0.6 px, noise 2 grey levels: the simulation's defaults
PARAMS = DetectorParams(diameter=D, blur_px=LOOK.blur_px)


def sheet(c: np.ndarray, tilt_deg: float, az: float, spin: float = 0.3) -> Panels:
    """A printed pattern centred at ``c`` (camera frame), its normal ``tilt_deg`` away from facing the camera."""
    d = c / np.linalg.norm(c)
    a = np.cross(d, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(d, a)
    t = math.radians(tilt_deg)
    n = -(math.cos(t) * d + math.sin(t) * (math.cos(az) * a + math.sin(az) * b))
    e1 = np.cross(n, [math.cos(spin), math.sin(spin), 0.7])
    e1 /= np.linalg.norm(e1)
    return Panels.sheet(c, e1, np.cross(n, e1), 0.15, D / 2, RATIO)


def rim_inside(cam: CameraModel, p: Panels, margin: float = 2.0) -> bool:
    t = np.linspace(0, 2 * math.pi, 64, endpoint=False)
    rim = p.centre[0] + p.radius * (np.cos(t)[:, None] * p.e1[0] + np.sin(t)[:, None] * p.e2[0])
    uv = cam.project(rim)
    return bool((uv >= margin).all() and (uv[:, 0] <= cam.width - 1 - margin).all() and (uv[:, 1] <= cam.height - 1 - margin).all())


def random_cases(n: int, seed: int, cam: CameraModel = CAM):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        z = rng.uniform(0.5, cam.focal_px * D / 20.0)  # patterns of >= 20 px
        c = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), 1.0])
        c = c / np.linalg.norm(c) * z
        yield sheet(c, rng.uniform(0.0, 60.0), rng.uniform(0, 2 * math.pi), rng.uniform(0, 6)), rng


def test_circle_pose_recovers_centre_and_normal_from_the_exact_conic():
    rng = np.random.default_rng(1)
    for _ in range(50):
        c = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1, 4)])
        p = sheet(c, rng.uniform(0, 70), rng.uniform(0, 6))
        t = np.linspace(0, 2 * math.pi, 200, endpoint=False)
        rim = c + 0.1 * (np.cos(t)[:, None] * p.e1[0] + np.sin(t)[:, None] * p.e2[0])
        (u, v), (w, h), ang = cv2.fitEllipse(CAM.project(rim).astype(np.float32))
        Q = CAM.K.T @ conic_from_ellipse(u, v, w / 2, h / 2, math.radians(ang)) @ CAM.K
        centres, normals = np.empty((2, 3)), np.empty((2, 3))
        assert circle_pose(Q, 0.1, centres, normals)
        # the oracle is the geometry the conic was made from: one solution is the true centre and normal
        err = min(np.linalg.norm(cc - c) for cc in centres)
        nerr = min(math.degrees(math.acos(min(1.0, abs(nn @ p.normal[0])))) for nn in normals)
        assert err < 2e-3 * np.linalg.norm(c) and nerr < 1.0
        assert all(nn @ cc < 0 for nn, cc in zip(normals, centres))  # the normals face the camera
    assert not circle_pose(np.diag([1.0, 1.0, 1.0]), 0.1, centres, normals)  # no real cone: refused


def test_range_and_bearing_accuracy_and_recall_on_tilted_patterns():
    """>= 20 px, tilt up to 60 deg, blur and noise: range error <= 1 %, bearing <= 0.2 deg, recall >= 99 %."""
    r = CameraRenderer(CAM, LOOK, seed=3)
    range_err, bearing_err, visible, found = [], [], 0, 0
    for p, rng in random_cases(300, seed=4):
        if not rim_inside(CAM, p):
            continue
        visible += 1
        dets = PatternDetector(CAM, PARAMS).detect(r.render(np.eye(3), np.zeros(3), [p], rng=rng))
        assert len(dets) <= 1
        if dets:
            found += 1
            c, e = p.centre[0], dets[0].p_cam
            range_err.append(abs(np.linalg.norm(e) / np.linalg.norm(c) - 1.0))
            bearing_err.append(math.degrees(math.acos(min(1.0, e @ c / np.linalg.norm(e) / np.linalg.norm(c)))))
    assert visible > 200
    assert found / visible >= 0.99
    assert np.percentile(range_err, 99) <= 0.01 and np.median(range_err) < 0.003
    assert np.percentile(bearing_err, 99) <= 0.2


def test_lens_distortion_is_undone_with_the_calibration():
    cam = CameraModel(CAM.K, np.array([-0.28, 0.09, 0.001, -0.0005, -0.012]), 480, 480)
    r = CameraRenderer(cam, LOOK, seed=5)
    errs, naive = [], []
    for p, rng in random_cases(80, seed=6, cam=cam):
        if not rim_inside(cam, p, 4.0):
            continue
        img = r.render(np.eye(3), np.zeros(3), [p], rng=rng)
        dets = PatternDetector(cam, PARAMS).detect(img)
        assert len(dets) == 1
        c = p.centre[0]
        errs.append(np.linalg.norm(dets[0].p_cam - c) / np.linalg.norm(c))
        wrong = PatternDetector(CAM, PARAMS).detect(img)  # ignoring the distortion
        if wrong:
            naive.append(np.linalg.norm(wrong[0].p_cam - c) / np.linalg.norm(c))
    assert len(errs) > 40
    assert np.percentile(errs, 95) < 0.012
    assert np.median(naive) > 3 * np.median(errs)


def test_several_patterns_a_mav_body_and_occlusion():
    r = CameraRenderer(CAM, LOOK, seed=7)
    rng = np.random.default_rng(8)
    # three MAV cubes side by side: each shows one to three faces
    yaw = [0.0, 0.6, -0.4]
    xs = [np.array([-0.9, 0.1, 2.4]), np.array([0.0, -0.2, 2.0]), np.array([0.8, 0.3, 1.6])]
    objs = []
    for x, ps in zip(xs, yaw):
        R = np.array([[math.cos(ps), 0, math.sin(ps)], [0, 1, 0], [-math.sin(ps), 0, math.cos(ps)]])
        objs.append(body_panels(x, R, 0.3, D, RATIO))
    img = r.render(np.eye(3), np.zeros(3), objs, rng=rng)
    dets = PatternDetector(CAM, PARAMS).detect(img)
    faces = np.concatenate([o.centre[np.einsum("ij,ij->i", o.normal, o.centre) < -0.5 * np.linalg.norm(o.centre, axis=1)] for o in objs])
    assert len(dets) >= 3
    for d in dets:  # every detection is a face centre (no phantom), within 1.5 %
        err = np.min(np.linalg.norm(faces - d.p_cam, axis=1))
        assert err < 0.015 * np.linalg.norm(d.p_cam)
    # a sphere in front of the middle MAV hides it: none of its faces is reported
    hidden = r.render(np.eye(3), np.zeros(3), objs, (np.array([[0.0, -0.2, 1.2]]), np.array([0.3])), rng=rng)
    for d in PatternDetector(CAM, PARAMS).detect(hidden):
        assert np.linalg.norm(d.p_cam - xs[1]) > 0.3
    # the nearest MAV in front of a farther one: the farther one's covered faces are not reported, nor half-faces
    front = body_panels(np.array([0.0, -0.2, 1.2]), np.eye(3), 0.3, D, RATIO)
    partly = r.render(np.eye(3), np.zeros(3), [objs[1], front], rng=rng)
    for d in PatternDetector(CAM, PARAMS).detect(partly):
        assert min(np.linalg.norm(front.centre - d.p_cam, axis=1).min(),
                   np.linalg.norm(objs[1].centre - d.p_cam, axis=1).min()) < 0.03


def test_pattern_cut_by_the_image_border_is_rejected():
    r = CameraRenderer(CAM, LOOK, seed=9)
    rng = np.random.default_rng(10)
    for u_frac in (0.0, 1.0):
        # the centre on the border column: half the ring outside
        x = (u_frac * (CAM.width - 1) - CAM.K[0, 2]) / CAM.focal_px * 1.5
        p = Panels.sheet([x, 0.0, 1.5], [1, 0, 0], [0, -1, 0], 0.15, D / 2, RATIO)
        assert PatternDetector(CAM, PARAMS).detect(r.render(np.eye(3), np.zeros(3), [p], rng=rng)) == []


def textured_background(rng: np.random.Generator, h: int = 480, w: int = 480) -> np.ndarray:
    """Clutter: smooth noise, blobs, discs, wrong rings, bars, checkerboards, lines and text."""
    img = cv2.resize(rng.uniform(0, 1, (h // 16, w // 16)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    img = (0.2 + 0.6 * np.clip(img, 0, 1) + rng.normal(0, 0.03, (h, w))).astype(np.float32)
    for _ in range(int(rng.integers(5, 25))):
        kind = rng.integers(0, 6)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        s = int(rng.integers(4, 80))
        g = float(rng.uniform(0, 1))
        if kind == 0:
            cv2.circle(img, (x, y), s, g, -1, cv2.LINE_AA)
        elif kind == 1:  # a ring whose hole is far from the pattern's ratio
            ratio = float(rng.choice([rng.uniform(0.05, 0.22), rng.uniform(0.7, 0.9)]))
            cv2.circle(img, (x, y), s, 0.05, -1, cv2.LINE_AA)
            cv2.circle(img, (x, y), max(1, int(s * ratio)), 0.9, -1, cv2.LINE_AA)
        elif kind == 2:
            cv2.rectangle(img, (x, y), (x + s, y + int(rng.integers(2, 60))), g, -1)
        elif kind == 3:
            sq = int(rng.integers(4, 20))
            for i in range(4):
                for j in range(4):
                    cv2.rectangle(img, (x + i * sq, y + j * sq), (x + (i + 1) * sq, y + (j + 1) * sq), float((i + j) % 2), -1)
        elif kind == 4:
            cv2.line(img, (x, y), (int(rng.integers(0, w)), int(rng.integers(0, h))), g, int(rng.integers(1, 8)), cv2.LINE_AA)
        else:
            text = np.zeros((h, w), np.uint8)
            cv2.putText(text, "WhyCon 0O8", (x, y), cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.4, 2.0)), 255, 2, cv2.LINE_AA)
            a = text.astype(np.float32) / 255.0
            img = img * (1 - a) + g * a
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def test_no_false_positives_on_pattern_free_clutter():
    rng = np.random.default_rng(11)
    det = PatternDetector(CAM, PARAMS)
    false = 0
    for _ in range(1000):
        det.reset()
        false += len(det.detect(textured_background(rng)))
    assert false == 0


def test_every_rejection_is_said_in_its_own_sentence():
    """The compiled tests (``perception.checks``) give each failure a code; ``--explain`` says it in words with its
    figures. Every code reads as a sentence, and clutter and a cut pattern, explained, give sentences of those codes
    only, of several kinds, each at the threshold that gave it."""
    import re
    from dataclasses import fields

    from mavswarm.perception import checks as C

    assert set(C.PARAMS) <= {f.name for f in fields(DetectorParams)}
    det = PatternDetector(CAM, PARAMS)
    assert det._P.tolist() == [float(getattr(PARAMS, n)) for n in C.PARAMS]
    det.params = DetectorParams(diameter=D, min_contrast=200.0)  # replaced: the compiled tests read the new ones
    assert det._P[C.MIN_CONTRAST] == 200.0 and det._P[C.DIAMETER] == D
    for code in C.REASONS:
        text = C.reason(code, 1.25, 2.5, PARAMS)
        assert text and "{" not in text
    pattern = re.compile("|".join("^" + re.sub(r"\\{[^}]*\\}", ".+", re.escape(t)) + r" \(threshold \d+\)$"
                                  for t in C.REASONS.values()))
    rng = np.random.default_rng(31)
    why: list = []
    det = PatternDetector(CAM, PARAMS)
    for _ in range(20):
        det.detect_still(textured_background(rng), why)
    x = (-CAM.K[0, 2]) / CAM.focal_px * 1.5  # a pattern's centre on the image's first column
    cut = CameraRenderer(CAM, LOOK, seed=9).render(np.eye(3), np.zeros(3), [Panels.sheet(
        [x, 0.0, 1.5], [1, 0, 0], [0, -1, 0], 0.15, D / 2, RATIO)], rng=np.random.default_rng(10))
    det.detect_still(cut, why)
    texts = [w[4] for w in why]
    assert all(pattern.match(t) for t in texts), [t for t in texts if not pattern.match(t)][:3]
    kinds = {t.split(" (threshold")[0].split(" (")[0].split(":")[0][:20] for t in texts}
    assert len(kinds) >= 6 and any(t.startswith("cut by the image border") for t in texts)
    assert all(isinstance(v, int) for w in why for v in w[:4])


def test_found_in_clutter_and_uneven_light():
    """A pattern on a cluttered background, lit unevenly (a gradient from 45 % to 120 % across the image)."""
    rng = np.random.default_rng(12)
    r = CameraRenderer(CAM, Look(), seed=13)
    gain = np.linspace(0.45, 1.2, CAM.width, dtype=np.float32)[None, :]
    ok = 0
    for _ in range(40):
        bg = textured_background(rng).astype(np.float32) / 255.0
        c = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(1.0, 2.2)])
        p = sheet(c, rng.uniform(0, 50), rng.uniform(0, 6))
        img = r.render(np.eye(3), np.zeros(3), [p], rng=rng, background=bg)
        img = np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        dets = PatternDetector(CAM, PARAMS).detect(img)
        near = [d for d in dets if np.linalg.norm(d.p_cam - c) < 0.02 * np.linalg.norm(c)]
        ok += len(near) == 1
        assert len(dets) == len(near)  # nothing else
    assert ok >= 38


def test_tracking_searches_near_the_last_patterns_and_scans_the_image_now_and_then():
    r = CameraRenderer(CAM, LOOK, seed=14)
    rng = np.random.default_rng(15)
    det = PatternDetector(CAM, DetectorParams(diameter=D, blur_px=LOOK.blur_px, full_every=5))
    for k in range(30):
        p = Panels.sheet([0.4 - 0.02 * k, 0.1, 1.5 + 0.02 * k], [1, 0, 0], [0, -1, 0], 0.15, D / 2, RATIO)
        dets = det.detect(r.render(np.eye(3), np.zeros(3), [p], rng=rng))
        assert len(dets) == 1 and np.linalg.norm(dets[0].p_cam - p.centre[0]) < 0.01 * np.linalg.norm(p.centre[0])
    assert det.full_scans == 1 + 30 // 5  # the first frame, then every fifth
    # it jumps farther than its window reaches (a fast turn, a dropped frame): lost there, found by the whole-image
    # scan of the same frame
    jump = Panels.sheet([0.4 - 0.02 * 29 + 0.3, 0.1, 1.5 + 0.02 * 29], [1, 0, 0], [0, -1, 0], 0.15, D / 2, RATIO)
    scans = det.full_scans
    dets = det.detect(r.render(np.eye(3), np.zeros(3), [jump], rng=rng))
    assert len(dets) == 1 and np.linalg.norm(dets[0].p_cam - jump.centre[0]) < 0.01 * np.linalg.norm(jump.centre[0])
    assert det.full_scans == scans + 1
    # a second pattern appears: found at the next whole-image scan at the latest
    q = Panels.sheet([-0.5, -0.2, 2.0], [1, 0, 0], [0, -1, 0], 0.15, D / 2, RATIO)
    seen = [len(det.detect(r.render(np.eye(3), np.zeros(3), [p, q], rng=rng))) for _ in range(5)]
    assert seen[-1] == 2


def test_searching_skips_thresholds_on_the_backgrounds_level():
    """While nothing is found each frame tries another threshold of the ladder (WhyCon), but only one that cuts
    the image's grey levels and none on a peak of its histogram: a camera that sees sky or a wall is not cut into
    thousands of specks of its own noise. An image whose grey levels span less than a pattern's black to white
    (``min_contrast``) is not segmented at all. Then a pattern that comes into view is still found."""
    from mavswarm.perception.checks import LADDER, SEARCH_BAND

    _THRESHOLDS = LADDER.tolist()
    r = CameraRenderer(CAM, Look(background=160 / 255, noise_px=2.0), seed=21)
    rng = np.random.default_rng(22)
    det = PatternDetector(CAM, PARAMS)
    tried = []  # the whole-image scans' thresholds

    def detect(img):
        found = det.detect(img)
        if det.scan_threshold is not None:
            tried.append(det.scan_threshold)
        return found

    flat = r.render(np.eye(3), np.zeros(3), [], rng=rng)
    assert int(flat.max()) - int(flat.min()) < PARAMS.min_contrast
    for _ in range(len(_THRESHOLDS)):
        assert detect(flat) == []
    assert tried == [] and det.full_scans == 0  # nothing to segment: no pattern has so little contrast
    clutter = flat.copy()
    clutter[100:140, 50:300] = 40  # a dark bar, not a pattern: the image now spans 40 .. ~168
    lo, hi, level = int(clutter.min()), int(clutter.max()), float(np.median(clutter))
    for _ in range(2 * len(_THRESHOLDS)):
        assert detect(clutter) == []
    cutting = [t for t in _THRESHOLDS if lo <= t < hi and abs(t - level) > SEARCH_BAND]
    assert 160 in _THRESHOLDS and lo <= 160 < hi and 160.0 not in tried
    assert len(cutting) >= 5 and set(tried) == set(map(float, cutting))  # every one that cuts, none that cannot
    assert tried[:len(cutting)] == [float(t) for t in _THRESHOLDS if t in cutting]  # in the ladder's order, in turn
    assert len(tried) == 2 * len(_THRESHOLDS)  # one each frame
    p = Panels.sheet([0.1, 0.0, 1.5], [1, 0, 0], [0, -1, 0], 0.15, D / 2, RATIO)
    found = [len(det.detect(r.render(np.eye(3), np.zeros(3), [p], rng=rng))) for _ in range(len(_THRESHOLDS))]
    assert found[-1] == 1


def test_bgr_input_and_bad_dtype():
    r = CameraRenderer(CAM, LOOK, seed=16)
    p = Panels.sheet([0.1, 0.0, 1.5], [1, 0, 0], [0, -1, 0], 0.15, D / 2, RATIO)
    img = r.render(np.eye(3), np.zeros(3), [p], rng=np.random.default_rng(0))
    assert len(PatternDetector(CAM, PARAMS).detect(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))) == 1
    with pytest.raises(ValueError, match="uint8"):
        PatternDetector(CAM, PARAMS).detect(img.astype(np.float32))


def test_calibration_file_round_trip_and_errors(tmp_path):
    cam = CameraModel(np.array([[250.0, 0, 240.5], [0, 251.0, 238.0], [0, 0, 1]]), np.array([-0.2, 0.05, 0.0, 0.001, 0.0]), 480, 480)
    for name in ("cam.yaml", "cam.json", "cam.xml"):
        cam.write(tmp_path / name)
        back = CameraModel.from_file(tmp_path / name)
        assert np.allclose(back.K, cam.K) and np.allclose(back.dist, cam.dist) and (back.width, back.height) == (480, 480)
    (tmp_path / "bad.yaml").write_text("%YAML:1.0\ncamera_matrix: 3\n")
    with pytest.raises(CalibrationError, match="camera_matrix"):
        CameraModel.from_file(tmp_path / "bad.yaml")
    (tmp_path / "nok.yaml").write_text("%YAML:1.0\nimage_width: 4\n")
    with pytest.raises(CalibrationError, match="camera_matrix"):
        CameraModel.from_file(tmp_path / "nok.yaml")
    with pytest.raises(CalibrationError, match="no such"):
        CameraModel.from_file(tmp_path / "missing.yaml")


def photographed(cam: CameraModel, c: np.ndarray, n: np.ndarray, rng: np.random.Generator, bg: np.ndarray) -> np.ndarray:
    """A printed pattern 'photographed' without our renderer: a 1200 px bitmap of the sheet (ring, disc, white
    margin) mapped into the image by the homography of its pose (cv2.warpPerspective), over clutter, then
    vignetting, gamma, motion blur, sensor noise and JPEG."""
    S = 1200
    sheet_img = np.full((S, S), 235, np.uint8)
    cv2.circle(sheet_img, (S // 2, S // 2), int(S * 0.5 * D / 0.3), 18, -1, cv2.LINE_AA)  # sheet 0.3 m wide
    cv2.circle(sheet_img, (S // 2, S // 2), int(S * 0.5 * D * RATIO / 0.3), 235, -1, cv2.LINE_AA)
    e1 = np.cross(n, [0.3, 0.5, 0.8])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    corners = np.array([c + 0.15 * (sx * e1 + sy * e2) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    src = np.float32([[0, 0], [S - 1, 0], [S - 1, S - 1], [0, S - 1]])
    Hm = cv2.getPerspectiveTransform(src, cam.project(corners).astype(np.float32))
    warped = cv2.warpPerspective(sheet_img, Hm, (cam.width, cam.height), flags=cv2.INTER_AREA)
    mask = cv2.warpPerspective(np.full((S, S), 255, np.uint8), Hm, (cam.width, cam.height), flags=cv2.INTER_AREA)
    a = mask.astype(np.float32) / 255.0
    img = bg.astype(np.float32) * (1 - a) + warped.astype(np.float32) * a
    yy, xx = np.mgrid[0:cam.height, 0:cam.width]
    r2 = ((xx - cam.width / 2) ** 2 + (yy - cam.height / 2) ** 2) / (cam.width / 2) ** 2
    img = 255.0 * ((img / 255.0) * (1.0 - 0.25 * r2)) ** 1.1  # vignetting and a camera's gamma
    k = np.zeros((5, 5), np.float32)
    k[2, 1:4] = 1.0 / 3.0  # 3 px of horizontal motion
    img = cv2.filter2D(img, -1, k) + rng.normal(0, 2.5, img.shape)
    img = np.clip(img, 0, 255).astype(np.uint8)
    return cv2.imdecode(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1], cv2.IMREAD_GRAYSCALE)


def test_photographed_patterns_independent_of_our_renderer():
    """The detector on images made another way (a warped bitmap, vignetting, gamma, motion blur, JPEG): range
    within 1.5 %, bearing within 0.3 deg, found every time the ring is whole in the image."""
    rng = np.random.default_rng(21)
    det_params = DetectorParams(diameter=D, blur_px=0.8)
    errs, found, whole = [], 0, 0
    for _ in range(60):
        z = rng.uniform(0.6, 2.2)
        c = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
        c = c / np.linalg.norm(c) * z
        p = sheet(c, rng.uniform(0, 55), rng.uniform(0, 6))
        if not rim_inside(CAM, p, 3.0):
            continue
        whole += 1
        img = photographed(CAM, c, p.normal[0], rng, textured_background(rng))
        dets = [d for d in PatternDetector(CAM, det_params).detect(img) if np.linalg.norm(d.p_cam - c) < 0.1 * z]
        if dets:
            found += 1
            e = dets[0].p_cam
            errs.append((abs(np.linalg.norm(e) / z - 1.0), math.degrees(math.acos(min(1.0, e @ c / np.linalg.norm(e) / z)))))
    errs = np.array(errs)
    assert whole >= 40 and found == whole
    assert np.percentile(errs[:, 0], 95) <= 0.015 and np.percentile(errs[:, 1], 95) <= 0.3


def test_rig_detector_places_every_mav_at_its_centre():
    """Cubes around a MAV, seen by the six cameras of the image-mode rig (overlapping: a face may be seen
    twice): one neighbour each, at its centre within 2 cm (0.5-2 m away)."""
    from scipy.spatial.transform import Rotation

    from mavswarm.perception.vision import RigDetector
    from mavswarm.scenario import load
    from mavswarm.world.render import RigRenderer

    se = load("exp4").with_overrides(sensors="images").sensors
    rig_r, rig_d = RigRenderer(se, 0), RigDetector.for_sensors(se)
    rng = np.random.default_rng(22)
    for _ in range(6):
        rig_d.reset()
        x = [np.zeros(3)]
        while len(x) < 7:
            d = rng.normal(size=3)
            p = d / np.linalg.norm(d) * rng.uniform(0.5, 2.0)
            if min(np.linalg.norm(p - q) for q in x) > 0.5:
                x.append(p)
        x = np.array(x)
        R = Rotation.from_euler("xyz", np.column_stack([rng.normal(0, 0.1, 7), rng.normal(0, 0.1, 7), rng.uniform(0, 6, 7)])).as_matrix()
        shots = rig_r.images(0, x, R, np.arange(1, 7), (np.zeros((0, 3)), np.zeros(0)), rng)
        nb, _ = rig_d.neighbours({c: rig_r.image(s) for c, s in enumerate(shots)})
        true = (x[1:] - x[0]) @ R[0]  # body frame of MAV 0
        hidden = 0
        for t in true:
            d = np.linalg.norm(nb - t, axis=1) if len(nb) else np.array([np.inf])
            hidden += d.min() > 0.02
        assert len(nb) <= 6 and hidden <= 1  # a neighbour may hide behind another
        for p in nb:
            assert np.linalg.norm(true - p, axis=1).min() < 0.02


def test_patterns_to_mavs_overrules_a_wrong_normal_merges_a_face_seen_twice_and_splits_two_mavs():
    """``mav_centres`` on patterns of known cubes: three faces of one MAV, the detector preferring the wrong
    normal for one of them by a small margin (the faces agree only with their true normals: overruled), one face
    seen again by an overlapping camera 3 cm off (one face), a second MAV 1 m away (its own centre), and a MAV
    seen by one pattern whose ranking is not clear (placed between its two candidates)."""
    from mavswarm.perception.vision import mav_centres

    side, h = 0.3, 0.15

    def face(c, n_true, n_wrong, prefer_true=True, margin=2.0):
        p = c + h * n_true
        true_c, wrong_c = p - h * n_true, p - h * n_wrong
        return p, (np.array([true_c, wrong_c]) if prefer_true else np.array([wrong_c, true_c])), margin

    c1, c2, c3 = np.array([2.0, 0.4, 0.2]), np.array([2.0, 1.6, 0.2]), np.array([-1.5, 0.0, 0.5])
    ex, ey, ez = np.eye(3)
    tilt = lambda n: n / np.linalg.norm(n)  # noqa: E731 - the circle pose's other normal: mirrored about the view
    faces = [face(c1, -ex, tilt(-ex + 0.8 * ey)), face(c1, -ey, tilt(-ey + 0.8 * ez), prefer_true=False, margin=0.1),
             face(c1, ez, tilt(ez - 0.8 * ex)), face(c2, -ex, tilt(-ex - 0.8 * ez)), face(c2, -ey, tilt(-ey + 0.8 * ex))]
    p_dup, cand_dup, _ = faces[0]
    faces.append((p_dup + [0.0, 0.03, 0.0], cand_dup + [0.0, 0.03, 0.0], 1.0))  # the first face, by another camera
    faces.append(face(c3, ex, tilt(ex + 0.8 * ey), margin=0.05))  # alone, unclear
    order = [0, 3, 1, 6, 5, 2, 4]  # mixed; the first face before its second sighting (the first stands for it)
    P = np.array([faces[i][0] for i in order])
    cand = np.array([faces[i][1] for i in order])
    margin = np.array([faces[i][2] for i in order])
    got = mav_centres(cand, P, margin, side, 0.15, 0.3)
    assert got.shape == (3, 3)
    mid = 0.5 * (c3 + (c3 + h * ex - h * tilt(ex + 0.8 * ey)))
    for want in (c1, c2, mid):
        assert np.linalg.norm(got - want, axis=1).min() < 0.005
    assert mav_centres(np.zeros((0, 2, 3)), np.zeros((0, 3)), np.zeros(0), side, 0.15, 0.3).shape == (0, 3)


def test_the_detectors_mean_threshold_is_numpys_to_the_last_bit():
    """The compiled mean of the patterns' thresholds is numpy's pairwise sum, also where numpy halves a long run."""
    from mavswarm.perception.checks import mean

    rng = np.random.default_rng(11)
    for n in [*range(1, 140), 255, 256, 257, 300, 1031]:
        for _ in range(40):
            values = rng.uniform(20, 240, n) * rng.choice([1.0, 1e-3, 1e3], n) + rng.normal(0, 1e-9, n)
            assert mean(values) == np.mean(values), n


def test_a_stills_candidates_are_grouped_as_a_walk_through_every_group_would():
    """``detect_still`` groups its candidates by place (``checks.places``): each joins the first group it is near (both
    axes within max(2, 0.3 r) of the group's first member), else starts one, as a walk through all of them finds."""
    from mavswarm.perception.checks import places

    rng = np.random.default_rng(3)
    for trial in range(20):
        boxes = np.column_stack([rng.integers(-5, 300, 400), rng.integers(-5, 200, 400),
                                 rng.integers(1, 120 if trial % 2 else 12, (400, 2))]).astype(np.int64)
        walk: list[list] = []  # each group: its members' (u, v)
        want = []
        for gx, gy, bw, bh in boxes.tolist():
            u, v, r = gx + 0.5 * bw, gy + 0.5 * bh, 0.5 * max(bw, bh)
            g = next((k for k, g in enumerate(walk) if abs(g[0][0] - u) < max(2.0, 0.3 * r) and abs(g[0][1] - v) < max(2.0, 0.3 * r)), None)
            if g is None:
                g = len(walk)
                walk.append([])
            walk[g].append((u, v))
            want.append(g)
        group, n = places(boxes)
        assert group.tolist() == want and n == len(walk)
        assert any(len(g) > 1 for g in walk) and len(walk) > 10


def _same(d):
    """A detection's every figure, to the last bit."""
    return (d.u, d.v, d.a, d.b, d.angle_deg, d.p_cam.tobytes(), np.array(d.normals).tobytes(), np.array(d.centres).tobytes(),
            d.quality, d.threshold, d.box, d.margin_px, d.inner_ratio)


def _state(det):
    return (det.frames, det._thr_index, det.threshold, det.full_scans, det.scan_threshold, det._boxes.tobytes(),
            det._thrs.tobytes())


def _compiled_track(det, img):
    """The tracked windows of ``det`` in ``img`` by ``checks.track_image`` alone (no scan, the state left)."""
    from mavswarm.perception import checks as C
    from mavswarm.perception import contours as CT
    from mavswarm.perception.detector import _detections

    n = len(det._thrs)
    res, cs, ns = np.empty((n, C.N_RES)), np.empty((n, 2, 3)), np.empty((n, 2, 3))
    errs, boxes = np.zeros((n, 2)), np.empty((n, 4), np.int64)
    got = C.track_image(img, det._boxes, det._thrs, det._P, det.camera.K, *CT.scratch(*img.shape), res, cs, ns, errs, boxes)
    return _detections(res, cs, ns, errs, boxes, np.flatnonzero(got))


def test_the_compiled_frame_finds_what_the_loop_over_windows_finds():
    """Through a pinhole camera a frame is one compiled call (``checks.camera_frame``: the tracked windows made,
    segmented, tested, measured and chosen, the whole-image scan when it is due, the threshold search, the tracking
    state); a lens takes the loop (``_detect_each``: each window and candidate by Python). On exp4's flight images
    (ten MAVs, neighbours' patterns side by side, faces seen twice, patterns coming into and out of view) a
    detector of each kind on every camera, fed the same frames, gives the same patterns to the last bit and keeps
    the same state; the rig's arrays (``poses``) are its ``Detection``s' figures."""
    from mavswarm.perception.vision import RigDetector
    from mavswarm.scenario import load
    from mavswarm.world.sim import WorldSim

    sc = load("exp4").with_overrides(sensors="images")
    sim = WorldSim(sc)
    for _ in range(40):
        sim.advance()
    rigs = None
    compared = most = scans_known = searched = 0
    for _ in range(12):
        sim.advance()
        shots = sim.render()
        rigs = rigs or {i: (RigDetector.for_sensors(sc.sensors), RigDetector.for_sensors(sc.sensors),
                            RigDetector.for_sensors(sc.sensors)) for i in shots}
        for i, ims in shots.items():
            for fast, loop, arrays, img in zip(*(r.detectors for r in rigs[i]), ims):
                assert not fast.camera.distorted
                tracked = len(fast._thrs)
                a, b = fast.detect(img), loop._detect_each(img)
                assert [_same(d) for d in a] == [_same(d) for d in b]
                assert _state(fast) == _state(loop)
                X, margin = arrays.poses(img)
                assert X.tobytes() == np.array([(d.p_cam, *d.normals) for d in a]).reshape(-1, 3, 3).tobytes()
                assert margin.tobytes() == np.array([d.margin_px for d in a], float).tobytes()
                compared += len(a)
                most = max(most, len(a))
                scans_known += fast.scan_threshold is not None and tracked > 0 and len(a) > 0
                searched += fast.scan_threshold is not None and tracked == 0
    assert compared > 900 and most >= 4 and scans_known > 100 and searched > 100, (compared, most, scans_known, searched)


def test_a_tracked_window_takes_its_nearest_pattern_not_found_already():
    """Two patterns side by side, looked for with windows that hold both: a window takes the pattern whose box
    corner lies nearest its track's, skipping one an earlier window found; the compiled path and the loop over
    windows alike."""
    from mavswarm.perception.detector import _Track

    r = CameraRenderer(CAM, LOOK, seed=3)
    left = Panels.sheet([-0.14, 0.0, 1.5], [1, 0, 0], [0, -1, 0], 0.12, D / 2, RATIO)
    right = Panels.sheet([0.14, 0.0, 1.5], [1, 0, 0], [0, -1, 0], 0.12, D / 2, RATIO)
    img = r.render(np.eye(3), np.zeros(3), [left, right], rng=np.random.default_rng(4))
    det = PatternDetector(CAM, PARAMS)
    L, R = sorted(det.detect(img), key=lambda d: d.u)
    both = (L.box[0], L.box[1], R.box[0] + R.box[2] - L.box[0], max(L.box[3], R.box[3]))  # a box over the two
    cases = {  # tracks: the patterns each finds
        "each its own": ([L.box, R.box], "LR"),
        "both in one window, the nearest": ([both], "L"),
        "the nearest found already: the other": ([L.box, both], "LR"),
        "both found already: none": ([L.box, R.box, both], "LR"),
    }
    for name, (boxes, want) in cases.items():
        det.tracks = [_Track(b, L.threshold) for b in boxes]
        compiled, loop = _compiled_track(det, img), det._track_each(img)
        assert "".join("L" if abs(d.u - L.u) < 2 else "R" for d in compiled) == want, name
        assert [(d.u, d.v, d.box, d.p_cam.tobytes()) for d in compiled] == [(d.u, d.v, d.box, d.p_cam.tobytes()) for d in loop], name


def test_warm_up_compiles_what_an_image_mode_agent_runs():
    """After the agent's warm_up() its image frames need no further compilation: the images come read-only out of
    Zenoh, and the detector hands a writable one over read-only too (one type for Numba). Compiled at the first
    image, in every agent apart, the image detector cost each agent 5-8 MB of memory of its own (exp4: 46 -> 54 MB)
    besides the time, instead of code loaded once before the agents were forked and shared."""
    from mavswarm.agent import kernel
    from mavswarm.perception import checks, contours, measure, vision
    from mavswarm.scenario import load
    from mavswarm.world.sim import WorldSim

    kernel.warm_up()
    fns = {"windows_contours": contours.windows_contours, "track_windows": checks.track_windows, "examine": checks.examine,
           "ring_candidates": checks.ring_candidates, "camera_frame": checks.camera_frame,
           "search_threshold": checks.search_threshold, "track_image": checks.track_image, "scan_image": checks.scan_image,
           "measure_region": measure.measure_region, "grey_histogram": measure.grey_histogram,
           "mav_centres": vision.mav_centres}
    before = {n: len(f.signatures) for n, f in fns.items()}
    sc = load("exp4").with_overrides(sensors="images")
    sim = WorldSim(sc)
    for _ in range(30):
        sim.advance()
    rig = vision.RigDetector.for_sensors(sc.sensors)
    seen = 0
    for _ in range(4):
        sim.advance()
        shots = sim.render()
        for i in (0, 3):
            frozen = {c: np.frombuffer(im.tobytes(), np.uint8).reshape(im.shape) for c, im in enumerate(shots[i])}
            assert not frozen[0].flags.writeable  # as an agent gets them
            seen += len(rig.neighbours(frozen)[1])
            seen += len(rig.neighbours(dict(enumerate(shots[i])))[1])  # writable (a vehicle bridge's camera): handed over read-only
    assert seen > 0
    assert {n: len(f.signatures) for n, f in fns.items()} == before
