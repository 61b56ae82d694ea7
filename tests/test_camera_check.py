"""`mavswarm detect` on files a user has: a video written by OpenCV, a folder, single images, a calibration."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np

from mavswarm.camera import CameraModel
from mavswarm.world.render import CameraRenderer, Look, Panels
from tests.conftest import run_cli

RATIO = 50.0 / 122.0


def pattern_at(c) -> Panels:
    return Panels.sheet(c, [1, 0, 0], [0, -1, 0], 0.15, 0.1, RATIO)  # faces the camera


def write_video(path, cam: CameraModel, centres, blank: int = 0) -> None:
    r = CameraRenderer(cam, Look(), seed=1)
    rng = np.random.default_rng(2)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (cam.width, cam.height))
    assert vw.isOpened()
    for c in centres:
        vw.write(cv2.cvtColor(r.render(np.eye(3), np.zeros(3), [pattern_at(c)], rng=rng), cv2.COLOR_GRAY2BGR))
    for _ in range(blank):
        vw.write(cv2.cvtColor(r.render(np.eye(3), np.zeros(3), [], rng=rng), cv2.COLOR_GRAY2BGR))
    vw.release()


def test_detect_on_a_video_file_writes_every_detection_and_an_annotated_video(tmp_path):
    cam = CameraModel.from_fov(90.0, 480)
    centres = [np.array([0.4 - 0.02 * k, 0.1, 1.2 + 0.03 * k]) for k in range(40)]  # patterns of 20-40 px
    write_video(tmp_path / "flight.avi", cam, centres, blank=5)
    r = run_cli("detect", str(tmp_path / "flight.avi"), "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    assert "frames 45, detections 40" in r.stdout and "5 frames with none" in r.stdout and "ms per frame" in r.stdout
    rows = list(csv.DictReader((tmp_path / "out" / "detections.csv").open()))
    assert [int(row["frame"]) for row in rows] == list(range(40))
    for row, c in zip(rows, centres):
        p = np.array([float(row["x_m"]), float(row["y_m"]), float(row["z_m"])])
        assert np.linalg.norm(p - c) < 0.015 * np.linalg.norm(c)  # MJPG compression included
        assert abs(float(row["range_m"]) - np.linalg.norm(c)) < 0.015 * np.linalg.norm(c)
    cap = cv2.VideoCapture(str(tmp_path / "out" / "annotated.avi"))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 45


def test_detect_on_images_and_a_folder_with_a_calibration_file_and_json(tmp_path):
    cam = CameraModel(np.array([[300.0, 0, 319.5], [0, 300.0, 239.5], [0, 0, 1]]), np.zeros(5), 640, 480)
    cam.write(tmp_path / "cam.yaml")
    r = CameraRenderer(cam, Look(), seed=3)
    rng = np.random.default_rng(4)
    folder = tmp_path / "shots"
    folder.mkdir()
    truth = {}
    for k, c in enumerate([np.array([0.0, 0.0, 1.0]), np.array([0.5, -0.2, 2.0]), np.array([-0.8, 0.3, 2.5])]):
        name = f"shot{k}.png"
        cv2.imwrite(str(folder / name), r.render(np.eye(3), np.zeros(3), [pattern_at(c)], rng=rng))
        truth[name] = c
    res = run_cli("detect", str(folder), str(folder / "shot1.png"), "--calibration", str(tmp_path / "cam.yaml"),
                  "--format", "json", "--out", str(tmp_path / "out"))
    assert res.returncode == 0, res.stderr
    rows = json.loads((tmp_path / "out" / "detections.json").read_text())
    assert len(rows) == 4
    for row in rows:
        c = truth[row["source"]]
        assert abs(row["range_m"] - np.linalg.norm(c)) < 0.01 * np.linalg.norm(c)
    assert (tmp_path / "out" / "shot2.annotated.png").is_file()
    # the same image judged with the wrong field of view is not 640 x 480 calibrated: ranges differ
    res = run_cli("detect", str(folder / "shot1.png"), "--fov", "60", "--out", str(tmp_path / "out60"))
    assert res.returncode == 0
    z60 = float(list(csv.DictReader((tmp_path / "out60" / "detections.csv").open()))[0]["range_m"])
    assert abs(z60 - np.linalg.norm(truth["shot1.png"])) > 0.1


def test_detect_bad_input_is_one_line_and_exit_2(tmp_path):
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "empty").mkdir()
    (tmp_path / "bad.yaml").write_text("%YAML:1.0\ncamera_matrix: [1, 2]\n")
    img = tmp_path / "ok.png"
    cv2.imwrite(str(img), np.full((480, 480), 200, np.uint8))
    cases = [
        ([str(tmp_path / "broken.png")], "cannot read it as an image"),
        ([str(tmp_path / "missing.mp4")], "no such file"),
        ([str(tmp_path / "notes.txt")], "not an image"),
        ([str(tmp_path / "empty")], "folder holds no image"),
        (["57"], "cannot open camera device"),
        ([str(img), "--calibration", str(tmp_path / "bad.yaml")], "camera_matrix"),
        ([str(img), "--calibration", str(tmp_path / "none.yaml")], "no such calibration file"),
        ([str(img), "--pattern-diameter", "-1"], "--pattern-diameter"),
    ]
    for args, words in cases:
        r = run_cli("detect", *args, "--out", str(tmp_path / "o"))
        assert r.returncode == 2, (args, r.stderr)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and words in lines[0], (args, r.stderr)
    # a 640 x 480 calibration for a 480 x 480 image
    CameraModel.from_fov(90.0, 640, 480).write(tmp_path / "wide.yaml")
    r = run_cli("detect", str(img), "--calibration", str(tmp_path / "wide.yaml"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "calibration is for 640 x 480" in r.stderr
