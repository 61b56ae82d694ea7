"""Camera models shared by the image renderer (world) and the detector (agent): OpenCV's pinhole model with
its plumb-bob distortion (k1, k2, p1, p2, k3), the rig's camera frames, and calibration files.

Camera frame: OpenCV's, x right, y down, z along the optical axis; pixel (0, 0) is the centre of the
top-left pixel. A rig camera's frame is given by its rows in the MAV's body frame (FLU).

Calibration files are what ``cv2.FileStorage`` reads and what OpenCV's calibration tools write (YAML, JSON
or XML): ``camera_matrix`` (3 x 3), ``distortion_coefficients`` (4, 5, 8, 12 or 14 numbers), and
``image_width``, ``image_height``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class CameraModel:
    K: np.ndarray  # (3, 3) intrinsics [px]
    dist: np.ndarray  # (k,) OpenCV distortion coefficients, k in (4, 5, 8, 12, 14); zeros: none
    width: int  # [px]
    height: int  # [px]
    distorted: bool = field(init=False)  # any non-zero distortion coefficient

    @classmethod
    def from_fov(cls, fov_deg: float, width: int, height: int | None = None, dist: tuple[float, ...] = ()) -> CameraModel:
        """A centred pinhole camera of horizontal field of view ``fov_deg`` with square pixels."""
        height = width if height is None else height
        f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        d = np.zeros(5) if not any(dist) else np.asarray(dist, float)
        return cls(K, d, int(width), int(height))

    @classmethod
    def from_file(cls, path: str | Path) -> CameraModel:
        """Read an OpenCV calibration file; raises :class:`CalibrationError` naming the field."""
        import cv2

        path = str(path)
        if not Path(path).is_file():
            raise CalibrationError(f"{path}: no such calibration file")
        try:
            fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
        except cv2.error as exc:
            raise CalibrationError(f"{path}: not a calibration file OpenCV can read (YAML, JSON or XML): "
                                   f"{str(exc).strip().splitlines()[-1]}") from None
        try:
            return cls._read(fs, path)
        except cv2.error as exc:
            raise CalibrationError(f"{path}: camera_matrix, distortion_coefficients, image_width, image_height: "
                                   f"not as OpenCV writes them ({str(exc).strip().splitlines()[-1]})") from None
        finally:
            fs.release()

    @classmethod
    def _read(cls, fs, path: str) -> CameraModel:
        if not fs.isOpened():
            raise CalibrationError(f"{path}: not a calibration file OpenCV can read (YAML, JSON or XML)")
        K = fs.getNode("camera_matrix").mat()
        if K is None or K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(f"{path}: camera_matrix: expected a 3 x 3 matrix with positive focal lengths")
        d = fs.getNode("distortion_coefficients").mat()
        d = np.zeros(5) if d is None else d.ravel().astype(float)
        if d.size not in (4, 5, 8, 12, 14) or not np.isfinite(d).all():
            raise CalibrationError(f"{path}: distortion_coefficients: expected 4, 5, 8, 12 or 14 finite numbers, got {d.size}")
        w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
        if not (w >= 1 and h >= 1 and w == int(w) and h == int(h)):
            raise CalibrationError(f"{path}: image_width, image_height: expected positive integers")
        return cls(K.astype(float), d, int(w), int(h))

    def write(self, path: str | Path) -> None:
        """Write this camera as an OpenCV calibration file (the format of ``from_file``)."""
        import cv2

        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("image_width", self.width)
            fs.write("image_height", self.height)
            fs.write("camera_matrix", self.K)
            fs.write("distortion_coefficients", self.dist.reshape(1, -1))
        finally:
            fs.release()

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    def __post_init__(self) -> None:
        object.__setattr__(self, "distorted", bool(np.any(np.asarray(self.dist) != 0.0)))

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """(M, 2) pixel coordinates of camera-frame points (M, 3) with z > 0 (OpenCV's model: k1, k2, p1, p2, k3)."""
        x = p_cam[:, 0] / p_cam[:, 2]
        y = p_cam[:, 1] / p_cam[:, 2]
        if self.distorted:
            d = np.zeros(5)
            d[: min(5, self.dist.size)] = self.dist[:5]
            k1, k2, p1, p2, k3 = d
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                    y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
        K = self.K
        return np.column_stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]])

    def normalize(self, uv: np.ndarray) -> np.ndarray:
        """(M, 2) normalized image coordinates (x/z, y/z) of pixels (M, 2), lens distortion removed."""
        import cv2

        if not self.distorted:
            K = self.K
            y = (uv[:, 1] - K[1, 2]) / K[1, 1]
            return np.column_stack([(uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0], y])
        pts = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), self.K, self.dist, None, None, None,
                                  (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10))
        return pts.reshape(-1, 2)


def quiet_opencv() -> None:
    """OpenCV logs its own warnings for what it cannot open or read; our callers say it in one line."""
    import cv2

    try:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    except AttributeError:  # pragma: no cover - older builds
        pass


def open_video(source: str):
    """A ``cv2.VideoCapture`` of a device index ("0"), /dev/videoN, a video file or a URL; None when OpenCV
    cannot open it (the caller names it)."""
    import cv2

    quiet_opencv()
    cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
    if cap.isOpened():
        return cap
    cap.release()
    return None


def rig_bases(axes: tuple[tuple[float, float, float], ...]) -> np.ndarray:
    """(C, 3, 3): each camera's frame as rows (x right, y down, z optical axis) in the body frame (FLU).

    A camera on the horizon has its image's "up" pointing to the body's up; one looking up or down has it
    pointing to the body's front or back."""
    out = []
    for a in axes:
        z = np.asarray(a, float)
        z = z / np.linalg.norm(z)
        helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(z, helper)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        out.append(np.stack([x, y, z]))
    return np.asarray(out)
