"""A real camera on the MAV for the vehicle bridge (``mavswarm vehicle --camera SOURCE``).

Frames come from ``cv2.VideoCapture`` (a device index, ``/dev/videoN``, a video file, or any URL or
pipeline OpenCV opens), the same detector as ``mavswarm detect`` and image mode finds the patterns, and the
neighbours' centres (body frame, FLU) go to the bridge with the frame's capture time, which the bridge
turns into the autopilot's clock to pair the frame with the vehicle's state of that instant.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from mavswarm.camera import CameraModel, open_video, rig_bases
from mavswarm.perception.detector import DetectorParams
from mavswarm.perception.vision import RigDetector


class CameraError(ValueError):
    """A camera source that cannot be used: the message names it."""


@dataclass(frozen=True)
class CameraConfig:
    source: str  # device index, /dev/videoN, a video file or a URL
    camera: CameraModel
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)  # optical axis in the body frame (FLU): front
    diameter: float = 0.2  # [m] the patterns' outer diameter
    inner_ratio: float = 50.0 / 122.0
    body_side: float = 0.3  # [m] the MAVs' cube (a pattern on each face)
    rate_hz: float = 30.0  # a video file is played at this rate (a device sets its own)


def open_capture(source: str) -> cv2.VideoCapture:
    cap = open_video(source)
    if cap is None:
        raise CameraError(f"--camera {source}: cannot open it (a device index, /dev/videoN, a video file or a URL)")
    return cap


class CameraSource:
    """Reads frames in its own thread and hands ``(neighbours_body (M, 3), capture time [s, monotonic])`` to
    ``deliver``. ``run_once`` is the per-frame work, for tests that feed images directly."""

    def __init__(self, cfg: CameraConfig, deliver: Callable[[np.ndarray, float], None]):
        self.cfg = cfg
        self.deliver = deliver
        self.rig = RigDetector(cfg.camera, rig_bases((cfg.axis,)),
                               DetectorParams(diameter=cfg.diameter, inner_ratio=cfg.inner_ratio), cfg.body_side)
        self.frames = 0
        self.bad_frames = 0
        self.stopped = threading.Event()
        self.thread: threading.Thread | None = None
        self.error: CameraError | None = None

    def run_once(self, img: np.ndarray, t_capture: float) -> np.ndarray:
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        cam = self.cfg.camera
        if gray.shape != (cam.height, cam.width):
            self.bad_frames += 1
            raise CameraError(f"--camera {self.cfg.source}: frames are {gray.shape[1]} x {gray.shape[0]}, the "
                              f"calibration is for {cam.width} x {cam.height}")
        nb, _ = self.rig.neighbours({0: gray})
        self.frames += 1
        self.deliver(nb, t_capture)
        return nb

    def start(self) -> None:
        cap = open_capture(self.cfg.source)  # fails here, in the caller's thread, with one line
        self.thread = threading.Thread(target=self._run, args=(cap,), name="camera", daemon=True)
        self.thread.start()

    def _run(self, cap: cv2.VideoCapture) -> None:
        is_file = not self.cfg.source.isdigit() and not self.cfg.source.startswith("/dev/")
        period = 1.0 / self.cfg.rate_hz
        next_t = time.monotonic()
        try:
            while not self.stopped.is_set():
                ok, img = cap.read()
                t = time.monotonic()
                if not ok:
                    if is_file:
                        break  # the end of the video
                    self.bad_frames += 1
                    self.stopped.wait(0.01)
                    continue
                try:
                    self.run_once(img, t)
                except CameraError as exc:
                    self.error = exc
                    break
                if is_file:  # a file has no clock of its own: play it at the camera rate
                    next_t += period
                    self.stopped.wait(max(next_t - time.monotonic(), 0.0))
        finally:
            cap.release()

    def stop(self) -> None:
        self.stopped.set()
        if self.thread is not None:
            self.thread.join(timeout=2.0)
