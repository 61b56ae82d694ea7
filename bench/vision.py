"""Benchmark: image mode. The detector's time per 480 x 480 frame, the renderer's and the codec's time and
size per image, and whole runs on rendered images (real-time factor, bytes on the wire, recording size).

    .venv/bin/python bench/vision.py [--repeat 200] [--runs exp4:10 sim1:5] [--no-runs]

Detector: a "full search" is a first frame (no previous patterns: the whole image is segmented and every
candidate measured); a "tracked frame" is the steady state, where each pattern is looked for in a window
around where it was and the whole image is scanned only every ``full_every`` frames (3). Medians over
``--repeat`` frames, one OpenCV thread, as in an agent.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from lockstep_rtf import cpu_model, cpu_times, steal_percent  # noqa: E402

from mavswarm.perception import images  # noqa: E402
from mavswarm.perception.detector import DetectorParams, PatternDetector  # noqa: E402
from mavswarm.scenario import load, with_settings  # noqa: E402
from mavswarm.world.render import CameraRenderer, Look, Panels  # noqa: E402
from mavswarm.world.sim import WorldSim  # noqa: E402


def median_ms(f, n: int) -> float:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        out.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(out)


def detector_rows(n: int) -> list[tuple[str, float, float, int]]:
    """480 x 480 frames (90 deg, f = 240 px), the size the camera issue's goals are stated for."""
    sc = with_settings(load("exp4"), [("sensors", "mode", "images"), ("sensors", "fov_deg", 90.0), ("sensors", "image_px", 480)])
    cam = sc.sensors.camera_model()
    params = DetectorParams(diameter=0.2, blur_px=sc.sensors.blur_px)
    sheet = Panels.sheet([0.2, 0.1, 1.8], [1, 0, 0], [0, -1, 0], 0.15, 0.1, 50 / 122)
    one = CameraRenderer(cam, Look(), 1).render(np.eye(3), np.zeros(3), [sheet],
                                              rng=np.random.default_rng(0))
    empty = CameraRenderer(cam, Look(), 1).render(np.eye(3), np.zeros(3), [], rng=np.random.default_rng(0))
    sim = WorldSim(sc)
    for _ in range(60):
        sim.advance()
    crowd = max((im for ims in sim.render().values() for im in ims),
                key=lambda im: len(PatternDetector(cam, params).detect(im)))  # the busiest camera of exp4
    rows = []
    for name, img in (("one pattern", one), ("busiest exp4 camera", crowd), ("no pattern", empty)):
        det = PatternDetector(cam, params)
        k = len(det.detect(img))

        def full(det=det, img=img) -> None:
            det.reset()
            det.detect(img)

        t_full = median_ms(full, n)
        det.reset()
        det.detect(img)
        t_tracked = median_ms(lambda det=det, img=img: det.detect(img), n)
        rows.append((name, t_full, t_tracked, k))
    return rows


def codec_rows(n: int) -> tuple[float, list[tuple[str, float, float, float]]]:
    """The rig image mode flies (120 deg, 640 x 640)."""
    sc = load("exp4").with_overrides(sensors="images")
    sim = WorldSim(sc)
    for _ in range(60):
        sim.advance()
    t0 = time.perf_counter()
    shots = sim.render()
    render_ms = 1e3 * (time.perf_counter() - t0) / sum(len(v) for v in shots.values())
    imgs = [im for ims in shots.values() for im in ims]
    cam = sc.sensors.camera_model()
    rows = []
    for fmt in ("jpeg", "png", "raw"):
        msgs = [images.encode(im, fmt, 0, "f", sc.sensors.jpeg_quality) for im in imgs]
        enc = median_ms(lambda fmt=fmt: images.encode(imgs[7], fmt, 0, "f", sc.sensors.jpeg_quality), min(n, 100))
        dec = median_ms(lambda msgs=msgs: images.decode(msgs[7], cam), min(n, 100))
        rows.append((fmt, enc, dec, float(np.mean([m.ByteSize() for m in msgs])) / 1e3))
    return render_ms, rows


def run(spec: str) -> dict:
    name, _, dur = spec.partition(":")
    before = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        r = subprocess.run([sys.executable, "-m", "mavswarm", "run", "--scenario", name, "--sensors", "images",
                            "--duration", dur or "10", "--out", str(out), "--quiet"], cwd=ROOT, capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"run {spec} failed: {r.stderr[-1500:]}")
        m = json.loads((out / "metrics.json").read_text())
        from mcap.reader import make_reader

        cam_bytes = total = 0
        with open(out / "run.mcap", "rb") as f:
            reader = make_reader(f)
            for _, channel, message in reader.iter_messages():
                total += len(message.data)
                if "/camera/" in channel.topic:
                    cam_bytes += len(message.data)
        m["camera_MB"] = cam_bytes / 1e6
        m["file_MB"] = (out / "run.mcap").stat().st_size / 1e6
        m["steal"] = steal_percent(before, cpu_times())
        return m


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=200)
    ap.add_argument("--runs", nargs="*", default=["exp4:10", "sim1:5"], metavar="SCENARIO:SECONDS")
    ap.add_argument("--no-runs", action="store_true")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"# image mode, {cpu_model()}; detector on 480 x 480 mono8 frames (90 deg)")
    print("| detector frame | patterns | full search [ms] | tracked frame [ms] |")
    print("|---|---:|---:|---:|")
    for name, full, tracked, k in detector_rows(a.repeat):
        print(f"| {name} | {k} | {full:.3f} | {tracked:.3f} |", flush=True)
    render_ms, rows = codec_rows(a.repeat)
    print(f"\nrender (image mode's rig, 640 x 640, 120 deg): {render_ms:.2f} ms per camera image (exp4 at 2 s, all 60 "
          f"cameras, empty ones included)")
    print("| wire format | encode [ms] | decode [ms] | mean size [kB] |")
    print("|---|---:|---:|---:|")
    for fmt, enc, dec, kb in rows:
        print(f"| {fmt} | {enc:.2f} | {dec:.2f} | {kb:.1f} |", flush=True)
    if a.no_runs:
        return
    print("\n| run (image mode, recorded) | rtf | collisions | RMSE <= 2 m [m] | RMSE [m] | detector range error p50 / p95 [%] "
          "| camera MB/s on the wire | recording MB per sim minute | host steal [%] |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for spec in a.runs:
        m = run(spec)
        sim_s, wall = m["sim_duration_s"], m["wall_s"]
        print(f"| {spec} ({m['agents']} MAVs) | {m['rtf']:.3f} | {m['collisions']} | {m['localization_rmse_2m_m']} | "
              f"{m['localization_rmse_m']} | {m.get('detector_range_error_p50_pct')} / {m.get('detector_range_error_p95_pct')} | "
              f"{m['camera_MB'] / wall:.1f} | {m['file_MB'] * 60.0 / sim_s:.0f} | {m['steal']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
