"""The pattern detector on real photographs of printed WhyCon patterns (camera issue: "the detector on real
camera photographs").

The photographs are in ``../shared/data/whycon-real/`` (or ``$MAVSWARM_WHYCON_REAL``): printed patterns
photographed by other projects, through their lenses and under their light — nothing here was made by our
renderer. Each clean pattern's centre was read off by eye (pixels of the file). Beyond the photographs as
they are, each is resampled as a camera farther away, tilted, moved and unevenly lit would see it: still the
real print's ink, paper, blur and noise, at the sizes and tilts the goal names (ring >= 15 px on its short
axis, tilt to 60 deg). Our own renderer's images are tested in ``test_detector.py``.
"""

from __future__ import annotations

import csv
import itertools
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import run_cli

from mavswarm.camera import CameraModel
from mavswarm.perception.detector import DetectorParams, PatternDetector

ROOT = Path(__file__).resolve().parents[1]
# beside the checkout, or where this workplace keeps them (a CI clone elsewhere still finds them)
_CANDIDATES = [ROOT.parent / "shared" / "data" / "whycon-real", Path("/work/shared/data/whycon-real")]
DATA = Path(os.environ.get("MAVSWARM_WHYCON_REAL") or next((p for p in _CANDIDATES if p.is_dir()), _CANDIDATES[0]))

pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"no real photographs at {DATA} (set MAVSWARM_WHYCON_REAL)")

# file -> the centres [px] of its complete patterns, read off by eye
CLEAN = {
    "tiijeij8_colias_1marker.jpg": [(1231, 220)],  # blurred video still, tilted ~48 deg, 71 x 47 px
    "tiijeij8_colias_2markers.jpg": [(627, 98), (1019, 321)],  # the same arena, two robots
    "eyantra_swift_drone_whycon_closeup.jpg": [(2025, 1425)],  # phone photo, 1192 px, disc / ring 0.36
}
NEGATIVE = "bargavan_overhead_negative.jpg"  # the arena with no pattern: checkerboard, tape roll, people
OVERLAY = ("bargavan_overhead_frame0000_overlay.jpg", (785, 512))  # 13 px, its disc drawn over: no clean truth
GRAZING = ("uzgit_landing_pad_oblique.png", (433, 446))  # minor / major 0.25 (75 deg): beyond the goal
SMALLEST_AXIS_PX = 15.0
MAX_TILT_DEG = 60.0


def detector(w: int, h: int, **kw) -> PatternDetector:
    return PatternDetector(CameraModel.from_fov(90.0, w, h), DetectorParams(diameter=0.122, **kw))


def gray(name: str) -> np.ndarray:
    img = cv2.imread(str(DATA / name), cv2.IMREAD_GRAYSCALE)
    assert img is not None, name
    return img


def near(d, x: float, y: float) -> bool:
    return math.hypot(d.u - x, d.v - y) < max(10.0, 0.4 * d.a)


def test_every_clean_pattern_of_the_photographs_is_found_and_nothing_else():
    for name, centres in CLEAN.items():
        img = gray(name)
        dets = detector(img.shape[1], img.shape[0]).detect_still(img)
        for x, y in centres:
            assert sum(near(d, x, y) for d in dets) == 1, (name, (x, y), [(d.u, d.v) for d in dets])
        assert len(dets) == len(centres), (name, [(d.u, d.v) for d in dets])



def crowd(n: int = 24, size: tuple[int, int] = (1280, 720)) -> np.ndarray:
    """``n`` copies of the e-Yantra print (rings of 20-80 px, tilts to 50 deg, with its paper) on the pattern-free
    arena: a photograph of many real prints (as ``bench/vision.py``'s)."""
    bg, src = gray(NEGATIVE), gray("eyantra_swift_drone_whycon_closeup.jpg")
    w, h = size
    out = cv2.resize(bg, (w, h), interpolation=cv2.INTER_AREA)
    centre, ring = np.array([2023.0, 1439.0]), 1195.0
    mask = np.zeros(src.shape, np.uint8)
    cv2.circle(mask, (int(centre[0]), int(centre[1])), int(0.62 * ring), 255, -1)
    for k in range(n):
        px, tilt, az = (20, 30, 45, 60, 80)[k % 5], math.radians((0, 30, 45, 50)[k % 4]), 0.7 * k
        R = np.array([[math.cos(az), -math.sin(az)], [math.sin(az), math.cos(az)]])
        F = R @ np.diag([1.0, math.cos(tilt)]) @ R.T * (px / ring)
        A = np.eye(3)
        A[:2, :2] = F
        A[:2, 2] = np.array([(k % 6 + 0.5) * w / 6, (k // 6 + 0.5) * h / math.ceil(n / 6)]) - F @ centre
        view = cv2.warpPerspective(src, A, (w, h), flags=cv2.INTER_AREA)
        m = cv2.warpPerspective(mask, A, (w, h), flags=cv2.INTER_AREA)
        out = ((out.astype(np.uint16) * (255 - m) + view.astype(np.uint16) * m) // 255).astype(np.uint8)
    return out


def test_a_stills_compiled_measurement_is_the_loops_to_the_last_bit():
    """Through a pinhole camera ``detect_still`` measures a photograph's places in compiled code, side by side
    (``checks.still_measure``); a lens takes the loop over them (``_still_each``: ``_measure_once`` a place). On
    the real photographs and on a crowd of real prints both give the same patterns to the last bit."""
    def same(d):
        return (d.u, d.v, d.a, d.b, d.angle_deg, d.p_cam.tobytes(), np.array(d.normals).tobytes(),
                np.array(d.centres).tobytes(), d.quality, d.threshold, d.box, d.margin_px, d.inner_ratio)

    total = 0
    for img in [gray(name) for name in CLEAN] + [gray(OVERLAY[0]), crowd()]:
        det = detector(img.shape[1], img.shape[0])
        fast = det.detect_still(img)
        loop = det._still_each(img, *det._still_places(img))
        assert [same(d) for d in fast] == [same(d) for d in loop]
        total += len(fast)
    assert total >= 24, total

def test_no_pattern_in_real_clutter():
    """The arena without a pattern (checkerboard, a tape roll, people, lights), the overlay frame away from its
    drawn-over pattern, the field away from its pad, and the clean photographs' backgrounds (above)."""
    img = gray(NEGATIVE)
    assert detector(img.shape[1], img.shape[0]).detect_still(img) == []
    for name, (x, y) in (OVERLAY, GRAZING):
        img = gray(name)
        dets = detector(img.shape[1], img.shape[0]).detect_still(img)
        assert all(near(d, x, y) for d in dets), (name, [(d.u, d.v) for d in dets])


def test_the_measured_inner_ratio_is_reported_and_the_expected_one_is_an_option():
    """The e-Yantra print's disc is 0.36 of its ring (WhyCon's is 0.41): found with the defaults, its ratio
    measured; told to expect 0.41 within 0.02, it is refused, and found again when told 0.36."""
    img = gray("eyantra_swift_drone_whycon_closeup.jpg")
    small = cv2.resize(img, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
    (d,) = detector(small.shape[1], small.shape[0]).detect_still(small)
    assert abs(d.inner_ratio - 0.36) < 0.01
    assert detector(small.shape[1], small.shape[0], ratio_tolerance=0.02).detect_still(small) == []
    (d2,) = detector(small.shape[1], small.shape[0], inner_ratio=0.36, ratio_tolerance=0.02).detect_still(small)
    assert abs(d2.u - d.u) < 0.5 and abs(d2.inner_ratio - d.inner_ratio) < 1e-6


def test_a_pattern_filling_the_frame_with_its_margin_cut_by_the_border():
    img = gray("eyantra_swift_drone_whycon_closeup.jpg")
    cx, cy, ring_r = 2023, 1439, 597  # the ring's outer radius; the paper's is ~765
    for half, scale in ((640, 1.0), (640, 0.3), (620, 0.3), (700, 0.1)):
        crop = img[cy - half:cy + half, cx - half:cx + half]
        crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale != 1.0 else crop
        dets = detector(crop.shape[1], crop.shape[0]).detect_still(crop)
        assert len(dets) == 1, (half, scale)
        c = 0.5 * (crop.shape[1] - 1)
        assert abs(dets[0].u - c) < 2 and abs(dets[0].v - c) < 2
        assert abs(dets[0].a - ring_r * scale) < 0.02 * ring_r * scale + 1.0


def seen_as(img: np.ndarray, centre: tuple[float, float], ring_px: float, axis_px: float, tilt_deg: float,
            az: float, blur_px: int, uneven: bool, size=(640, 480)) -> tuple[np.ndarray, np.ndarray]:
    """The photograph as a camera farther away sees it: scaled so the ring spans ``axis_px``, foreshortened
    by ``tilt_deg`` across direction ``az`` (a print facing the camera tilted away), put at the centre of a
    ``size`` frame on grey, blurred by a ``blur_px`` streak (motion) and lit from 50 % to 110 % across."""
    w, h = size
    s = axis_px / ring_px
    ca, sa = math.cos(az), math.sin(az)
    R = np.array([[ca, -sa], [sa, ca]])
    F = R @ np.diag([1.0, math.cos(math.radians(tilt_deg))]) @ R.T * s
    A = np.eye(3)
    A[:2, :2] = F
    A[:2, 2] = np.array([w / 2, h / 2]) - F @ np.asarray(centre, float)
    out = cv2.warpPerspective(img, A, (w, h), flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=128)
    if blur_px:
        k = np.zeros((blur_px, blur_px), np.float32)
        k[blur_px // 2, :] = 1.0
        k = cv2.warpAffine(k, cv2.getRotationMatrix2D(((blur_px - 1) / 2, (blur_px - 1) / 2), 30, 1.0), (blur_px, blur_px))
        out = cv2.filter2D(out, -1, k / k.sum())
    if uneven:
        out = np.clip(out.astype(np.float32) * np.linspace(0.5, 1.1, w, dtype=np.float32)[None, :], 0, 255).astype(np.uint8)
    return out, A


def test_real_prints_resampled_small_tilted_blurred_and_unevenly_lit():
    """>= 95 % of the complete patterns found whose ring spans >= 15 px on its short axis at tilts to 60 deg
    (the face-on e-Yantra print is tilted; the Colias prints, already tilted ~40-50 deg, are only scaled),
    with motion blur and a light gradient, and no false positive (the other Colias robot is a pattern)."""
    sources = [("eyantra_swift_drone_whycon_closeup.jpg", (2023, 1439), 1195.0, True),
               ("tiijeij8_colias_2markers.jpg", (626, 102), 50.0, False),
               ("tiijeij8_colias_2markers.jpg", (1025, 317), 60.0, False)]
    cases = found = false = 0
    missed = []
    for name, centre, ring, tiltable in sources:
        img = gray(name)
        others = [c for n, c, _, _ in sources if n == name and c != centre]
        for px, tilt, az, blur, uneven in itertools.product((15, 20, 30, 45, 60, 150), (0, 30, 45, MAX_TILT_DEG),
                                                            (0.3, 1.2), (0, 5), (False, True)):
            if px >= ring or px * math.cos(math.radians(tilt)) < SMALLEST_AXIS_PX or (tilt and not tiltable):
                continue
            view, A = seen_as(img, centre, ring, px, tilt, az, blur, uneven)
            dets = detector(view.shape[1], view.shape[0]).detect_still(view)
            tol = max(4.0, 0.3 * px)
            hit = [d for d in dets if abs(d.u - 320) < tol and abs(d.v - 240) < tol]
            elsewhere = [(A @ [x, y, 1.0])[:2] for x, y in others]
            false += sum(1 for d in dets if d not in hit and not any(abs(d.u - x) < tol and abs(d.v - y) < tol for x, y in elsewhere))
            cases += 1
            found += bool(hit)
            if not hit:
                missed.append((name[:12], px, tilt, az, blur, uneven))
    assert cases > 150
    assert found >= 0.95 * cases, (found, cases, missed)
    assert false == 0


def test_detect_reports_each_photograph_and_its_measured_ratio(tmp_path):
    """``mavswarm detect`` on the folder as a user runs it: each photograph searched on its own."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for name in (*CLEAN, NEGATIVE):
        (folder / name).symlink_to(DATA / name)
    r = run_cli("detect", str(folder), "--fov", "90", "--pattern-diameter", "0.122", "--out", str(tmp_path / "out"),
                "--no-annotate")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((tmp_path / "out" / "detections.csv").open()))
    assert sorted(row["source"] for row in rows) == sorted(n for n, cs in CLEAN.items() for _ in cs)
    for row in rows:
        assert 0.3 < float(row["inner_ratio"]) < 0.5 and float(row["range_m"]) > 0
    bad = run_cli("detect", str(folder), "--ratio-tolerance", "0.7", "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2 and "--ratio-tolerance" in bad.stderr


def test_detect_explains_what_it_did_not_take(tmp_path):
    """WhyCode ID patterns (whycon-orig's test sheet: a notched disc) are not WhyCon patterns: ``--explain``
    lists each of the six with the reason, at the thresholds that gave it."""
    sheet = DATA / "synthetic_not_real" / "whycon-orig_hamming1_00000001.png"
    r = run_cli("detect", str(sheet), "--explain", "--no-annotate", "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    assert "detections 0" in r.stdout
    rows = list(csv.DictReader((tmp_path / "out" / "rejected.csv").open()))
    big = [row for row in rows if int(row["w_px"]) > 80]
    centres = {((int(row["x_px"]) + 46) // 128, (int(row["y_px"]) + 46) // 126) for row in big}
    assert len(centres) == 6
    assert all(row["reason"] and row["thresholds"] for row in big)
