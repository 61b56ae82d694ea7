"""``mavswarm detect``: the pattern detector on image files, a folder, a video file or a camera device.

How a user checks printed patterns and a camera before flying: every detection (frame, pixel centre, ellipse,
3D position in the camera frame, range) goes to ``detections.csv`` or ``.json``, annotated images (or an
annotated video) beside it, and a summary to stdout.
"""

from __future__ import annotations

import csv
import json
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mavswarm.camera import CalibrationError, CameraModel, open_video, quiet_opencv
from mavswarm.perception.detector import Detection, DetectorParams, PatternDetector

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg"}
FIELDS = ("source", "frame", "u_px", "v_px", "a_px", "b_px", "angle_deg", "x_m", "y_m", "z_m", "range_m", "inner_ratio",
          "quality")


class InputError(ValueError):
    """An input that cannot be read: the message names it."""


@dataclass(frozen=True)
class Frame:
    source: str  # file name, or the video / device
    index: int  # frame number within the source
    image: np.ndarray  # BGR or mono8
    sequence: bool  # part of a video or camera stream (the detector tracks across its frames); photographs are not
    stream: str = ""  # the input it belongs to


def _device(text: str) -> int | str | None:
    if text.isdigit():
        return int(text)
    if text.startswith("/dev/video"):
        return text
    return None


def frames(inputs: list[str], max_frames: int | None = None) -> Iterator[Frame]:
    """Every frame of ``inputs`` in order; raises :class:`InputError` naming what cannot be read."""
    quiet_opencv()
    for item in inputs:
        dev = _device(item)
        path = Path(item)
        if dev is None and path.is_dir():
            files = sorted(f for f in path.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise InputError(f"{item}: folder holds no image ({', '.join(sorted(IMAGE_SUFFIXES))})")
            for k, f in enumerate(files):
                yield Frame(f.name, k, _read_image(f), False, item)  # photographs: each searched on its own
            continue
        if dev is None and path.suffix.lower() in IMAGE_SUFFIXES:
            yield Frame(path.name, 0, _read_image(path), False, item)
            continue
        if dev is None and not path.exists():
            raise InputError(f"{item}: no such file, folder or camera device")
        if dev is None and path.suffix.lower() not in VIDEO_SUFFIXES:
            raise InputError(f"{item}: not an image ({', '.join(sorted(IMAGE_SUFFIXES))}) or video "
                             f"({', '.join(sorted(VIDEO_SUFFIXES))}) file")
        cap = open_video(item)
        if cap is None:
            raise InputError(f"{item}: cannot open {'camera device' if dev is not None else 'video file'}")
        try:
            k = 0
            while max_frames is None or k < max_frames:
                ok, img = cap.read()
                if not ok:
                    if k == 0:
                        raise InputError(f"{item}: no frame could be read")
                    break
                yield Frame(path.name if dev is None else f"camera {item}", k, img, True, item)
                k += 1
        finally:
            cap.release()


def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: cannot read it as an image")
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(float(img.max()), 1.0))
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def _rejections(fr: Frame, why: list, dets: list[Detection]) -> list[dict]:
    """One row per region and reason (a region is met at several thresholds), none where a pattern was taken."""
    merged: dict[tuple, dict] = {}
    for x, y, w, h, text in why:
        if any(abs(x + 0.5 * w - d.u) < 0.3 * d.a + 2 and abs(y + 0.5 * h - d.v) < 0.3 * d.a + 2 for d in dets):
            continue
        reason, _, thr = text.rpartition(" (threshold ")
        kind = re.split(r"[\d(]", reason, maxsplit=1)[0]  # the reason without its measured figures
        key = (round((x + 0.5 * w) / 4), round((y + 0.5 * h) / 4), round(max(w, h) / 8), kind)
        row = merged.setdefault(key, {"source": fr.source, "frame": fr.index, "x_px": x, "y_px": y, "w_px": w, "h_px": h,
                                      "reason": reason, "thresholds": []})
        row["thresholds"].append(thr.rstrip(")"))
    return [{**r, "thresholds": " ".join(r["thresholds"])} for r in merged.values()]


def annotate(img: np.ndarray, dets: list[Detection]) -> np.ndarray:
    """A BGR copy of ``img`` with each detection's ellipse, centre and range drawn on it."""
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    for d in dets:
        centre = (int(round(d.u * 16)), int(round(d.v * 16)))
        axes = (int(round(d.a * 16)), int(round(d.b * 16)))
        cv2.ellipse(out, centre, axes, d.angle_deg, 0, 360, (0, 200, 0), 1, cv2.LINE_AA, 4)
        cv2.drawMarker(out, (int(round(d.u)), int(round(d.v))), (0, 0, 255), cv2.MARKER_CROSS, 7, 1)
        cv2.putText(out, f"{d.range:.2f} m", (int(d.u + d.a + 3), int(d.v)), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 255), 1, cv2.LINE_AA)
    return out


def run(inputs: list[str], out: Path, *, calibration: Path | None = None, fov_deg: float | None = None,  # noqa: C901 - one pass over every frame of every input (decode, detect, annotate, tally)
        diameter: float = 0.2, inner_ratio: float | None = None, ratio_tolerance: float | None = None, fmt: str = "csv",
        max_frames: int | None = None, annotated: bool = True, explain: bool = False) -> dict:
    """Detect in every frame, write ``out``/detections.<fmt> and the annotated frames; returns the summary.
    ``explain``: also ``out``/rejected.csv, every ring-like region of a photograph that was not taken for a
    pattern, with the reasons and the thresholds at which each was given."""
    camera = None
    if calibration is not None:
        try:
            camera = CameraModel.from_file(calibration)
        except CalibrationError as exc:
            raise InputError(str(exc)) from None
    kw = {} if inner_ratio is None else {"inner_ratio": inner_ratio}
    if ratio_tolerance is not None:
        kw["ratio_tolerance"] = ratio_tolerance
    params = DetectorParams(diameter=diameter, **kw)
    out.mkdir(parents=True, exist_ok=True)
    rows, times, per_frame, rejected = [], [], [], []
    detector: PatternDetector | None = None
    writer = None
    current = None
    try:
        for fr in frames(inputs, max_frames):
            h, w = fr.image.shape[:2]
            if calibration is None and (camera is None or (w, h) != (camera.width, camera.height)):
                camera = CameraModel.from_fov(fov_deg or 90.0, w, h)  # an ideal pinhole of each photograph's size
                detector = None
            if (w, h) != (camera.width, camera.height):
                raise InputError(f"{fr.source}: frame is {w} x {h}, the calibration is for {camera.width} x {camera.height}")
            if detector is None or fr.stream != current or not fr.sequence:
                detector = PatternDetector(camera, params)  # tracking only within one video, camera or folder
                current = fr.stream
            t0 = time.perf_counter()
            why = [] if explain and not fr.sequence else None
            dets = detector.detect(fr.image) if fr.sequence else detector.detect_still(fr.image, why)  # BGR converted there
            times.append(time.perf_counter() - t0)
            if why:
                rejected.extend(_rejections(fr, why, dets))
            per_frame.append(len(dets))
            for d in dets:
                rows.append({"source": fr.source, "frame": fr.index, "u_px": d.u, "v_px": d.v, "a_px": d.a, "b_px": d.b,
                             "angle_deg": d.angle_deg, "x_m": float(d.p_cam[0]), "y_m": float(d.p_cam[1]),
                             "z_m": float(d.p_cam[2]), "range_m": d.range, "inner_ratio": d.inner_ratio, "quality": d.quality})
            if annotated:
                pic = annotate(fr.image, dets)
                if fr.sequence and Path(fr.source).suffix.lower() not in IMAGE_SUFFIXES:
                    if writer is None:
                        writer = cv2.VideoWriter(str(out / "annotated.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (w, h))
                    writer.write(pic)
                else:
                    cv2.imwrite(str(out / f"{Path(fr.source).stem}.annotated.png"), pic)
    finally:
        if writer is not None:
            writer.release()
    if not per_frame:
        raise InputError("no frame to look at")
    path = out / f"detections.{fmt}"
    if fmt == "json":
        path.write_text(json.dumps(rows, indent=1))
    else:
        with path.open("w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=FIELDS)
            wr.writeheader()
            wr.writerows(rows)
    if explain:
        with (out / "rejected.csv").open("w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=("source", "frame", "x_px", "y_px", "w_px", "h_px", "reason", "thresholds"))
            wr.writeheader()
            wr.writerows(rejected)
    ms = np.asarray(times) * 1e3
    return {"frames": len(per_frame), "detections": len(rows), "per_frame_mean": float(np.mean(per_frame)),
            "frames_with_none": int(sum(1 for n in per_frame if n == 0)), "ms_per_frame_p50": float(np.median(ms)),
            "ms_per_frame_p99": float(np.percentile(ms, 99)), "out": str(path)}
