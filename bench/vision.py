"""Benchmark: image mode. The detector's time per 480 x 480 frame, the renderer's and the codec's time and
size per image, and whole runs on rendered images (real-time factor, bytes on the wire, recording size).

    .venv/bin/python bench/vision.py [--repeat 200] [--runs exp4:10 sim1:5 exp4:10:realtime] [--no-runs]

Detector: a "full search" is a first frame (no previous patterns: the whole image is segmented and every
candidate measured); a "tracked frame" is the steady state, where each pattern is looked for in a window
around where it was and the whole image is scanned only every ``full_every`` frames (3). Medians over
``--repeat`` frames, one OpenCV thread, as in an agent.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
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

from mavswarm.agent.node import make_agent  # noqa: E402
from mavswarm.camera import CameraModel  # noqa: E402
from mavswarm.deploy.harness import sensor_input  # noqa: E402
from mavswarm.perception import images  # noqa: E402
from mavswarm.perception.detector import DetectorParams, PatternDetector  # noqa: E402
from mavswarm.perception.vision import RigDetector  # noqa: E402
from mavswarm.scenario import load, with_settings  # noqa: E402
from mavswarm.wire import codec  # noqa: E402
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
                key=lambda im: len(PatternDetector(cam, params).detect(im)))  # the busiest camera of exp4's start block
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


class Flown:
    """exp4 flown in this process by its agents (the same rules, on the detections model: an image-mode flight's
    states differ from it only by the detector's noise), and an image-mode world that renders the states it reaches.
    Without agents the MAVs would hover where they start, in one block, for ever."""

    def __init__(self, name: str = "exp4"):
        sc = load(name)
        self.fly, self.sim = WorldSim(sc), WorldSim(sc.with_overrides(sensors="images"))
        self.agents = [make_agent(sc) for _ in range(self.fly.n)]

    def advance(self) -> None:
        """One tick of the flight; the image-mode world at its new state."""
        for s in self.fly.sense():
            self.fly.set_setpoint(s.agent_id, self.agents[s.agent_id].step(sensor_input(s)).accel)
        self.fly.advance()
        self.sim.vs, self.sim.tick = self.fly.vs, self.fly.tick


def codec_rows(n: int) -> tuple[float, list[tuple[str, float, float, float]]]:
    """The rig image mode flies (120 deg, 640 x 640)."""
    sc = load("exp4").with_overrides(sensors="images")
    flight = Flown()
    for _ in range(60):
        flight.advance()
    sim = flight.sim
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


WHYCON_REAL = Path(os.environ.get("MAVSWARM_WHYCON_REAL") or ROOT.parent / "shared" / "data" / "whycon-real")


def crowd_photo(n: int = 48, size: tuple[int, int] = (1280, 720)) -> tuple[np.ndarray, list[tuple[float, float]]] | None:
    """A 1280 x 720 photograph of ``n`` patterns, made of real ones: the e-Yantra print (a phone photograph of a
    printed pattern, ring 1195 px, disc 0.36 of it) resampled ``n`` times at rings of 20-80 px and tilts to 50
    deg, with its paper, onto the pattern-free overhead frame of a real arena (checkerboard, tape roll,
    people). None without the photographs. Returns the image and the patterns' centres."""
    bg = cv2.imread(str(WHYCON_REAL / "bargavan_overhead_negative.jpg"), cv2.IMREAD_GRAYSCALE)
    src = cv2.imread(str(WHYCON_REAL / "eyantra_swift_drone_whycon_closeup.jpg"), cv2.IMREAD_GRAYSCALE)
    if bg is None or src is None:
        return None
    w, h = size
    out = cv2.resize(bg, (w, h), interpolation=cv2.INTER_AREA)
    centre, ring = np.array([2023.0, 1439.0]), 1195.0
    mask = np.zeros(src.shape, np.uint8)
    cv2.circle(mask, (int(centre[0]), int(centre[1])), int(0.62 * ring), 255, -1)  # the print's paper
    cols = 8
    rows = math.ceil(n / cols)
    centres = []
    for k in range(n):
        px = (20, 30, 45, 60, 80)[k % 5]
        tilt, az = math.radians((0, 30, 45, 50)[k % 4]), 0.7 * k
        ca, sa = math.cos(az), math.sin(az)
        R = np.array([[ca, -sa], [sa, ca]])
        F = R @ np.diag([1.0, math.cos(tilt)]) @ R.T * (px / ring)
        c = np.array([(k % cols + 0.5) * w / cols, (k // cols + 0.5) * h / rows])
        A = np.eye(3)
        A[:2, :2] = F
        A[:2, 2] = c - F @ centre
        view = cv2.warpPerspective(src, A, (w, h), flags=cv2.INTER_AREA)
        m = cv2.warpPerspective(mask, A, (w, h), flags=cv2.INTER_AREA)
        out = ((out.astype(np.uint16) * (255 - m) + view.astype(np.uint16) * m) // 255).astype(np.uint8)
        centres.append((float(c[0]), float(c[1])))
    return out, centres


def photo_row(n: int) -> tuple[float, int, int] | None:
    """``mavswarm detect``'s work on one photograph (``detect_still``: every threshold of the ladder):
    median ms, patterns found near their centres, detections elsewhere."""
    made = crowd_photo()
    if made is None:
        return None
    img, centres = made
    det = PatternDetector(CameraModel.from_fov(90.0, img.shape[1], img.shape[0]), DetectorParams(diameter=0.122))
    found = det.detect_still(img)
    hit = sum(any(abs(d.u - x) < 8 and abs(d.v - y) < 8 for d in found) for x, y in centres)
    false = sum(not any(abs(d.u - x) < 8 and abs(d.v - y) < 8 for x, y in centres) for d in found)
    return median_ms(lambda: det.detect_still(img), n), hit, false


def flight_rows(fmt: str, ticks: int = 60) -> dict[str, float]:
    """exp4 in image mode, flown in this process (``Flown``) from 2 s on: the world's render + encode in ``fmt`` per camera
    image (empty cameras included: their image is encoded once), and the busiest MAV's frame as its agent
    handles it (six images parsed and decoded, the detector on each, patterns to MAVs), with the detector's
    time per pattern it measured. Raw is what flies on one host (through shared memory), JPEG what goes to
    other hosts."""
    sc = load("exp4").with_overrides(sensors="images")
    se = sc.sensors
    flight = Flown()
    for _ in range(60):
        flight.advance()
    sim = flight.sim
    world_ms, frames = [], []
    empty = [images.serialized(im, fmt, 0, "", se.jpeg_quality) for im in sim.rig.empty]  # compressed once (world)
    cam = se.camera_model()
    raw = [[images.RawBuffer(cam.width, cam.height, "f") for _ in sim.rig.bases] for _ in range(sim.n)]

    def encode(i: int, shots: list) -> list[bytes | bytearray]:  # as the world: raw drawn in the messages, else encoded at once
        if fmt == "raw":
            return [b.message(s, sim.rig.empty) for b, s in zip(raw[i], shots)]
        return [empty[s] if isinstance(s, int) else images.serialized(s, fmt, 0, "f", se.jpeg_quality) for s in shots]

    for _ in range(ticks):
        flight.advance()
        t0 = time.perf_counter()
        msgs = sim.render(None, encode, (lambda i: [b.pixels(sim.stamp_ns) for b in raw[i]]) if fmt == "raw" else None)
        world_ms.append(1e3 * (time.perf_counter() - t0) / sum(len(v) for v in msgs.values()))
        frames.append({i: [bytes(m) for m in v] for i, v in msgs.items()})  # kept for the agents' side, not timed
    rigs = {i: RigDetector.for_sensors(se) for i in frames[0]}
    per: dict[int, list[float]] = {i: [] for i in rigs}
    det_ms: dict[int, list[float]] = {i: [] for i in rigs}
    patterns: dict[int, int] = {i: 0 for i in rigs}
    for fr in frames:
        for i, blobs in fr.items():
            t0 = time.perf_counter()
            imgs = {c: images.decode(codec.decode(images.message_type(fmt), b, None, check_finite=False), cam)
                    for c, b in enumerate(blobs)}
            t1 = time.perf_counter()
            _, seen = rigs[i].neighbours(imgs)
            t2 = time.perf_counter()
            per[i].append(1e3 * (t2 - t0))
            det_ms[i].append(1e3 * (t2 - t1))
            patterns[i] += len(seen)
    busiest = max(patterns, key=patterns.get)
    k = patterns[busiest] / len(frames)
    return {"world_ms_per_image": statistics.median(world_ms), "agent_ms_per_frame": statistics.median(per[busiest]),
            "busiest_patterns_per_frame": k, "detector_ms_per_pattern": sum(det_ms[busiest]) / max(patterns[busiest], 1),
            "busiest": busiest}


LINE = re.compile(r"frames answered (\d+) of (\d+)")


def run(spec: str) -> dict:
    """One recorded image-mode run, ``SCENARIO[:SECONDS[:MODE]]`` (lockstep unless MODE is realtime)."""
    parts = spec.split(":")
    name, dur, mode = parts[0], (parts[1:2] or ["10"])[0], (parts[2:3] or ["lockstep"])[0]
    before = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        r = subprocess.run([sys.executable, "-m", "mavswarm", "run", "--scenario", name, "--sensors", "images",
                            "--duration", dur or "10", "--mode", mode or "lockstep", "--out", str(out), "--quiet"],
                           cwd=ROOT, capture_output=True, text=True)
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
        got = LINE.search((out / "logs" / "world.err.log").read_text())
        m["unanswered_pct"] = 100.0 * (1 - int(got[1]) / max(int(got[2]), 1)) if got else None
        m["steal"] = steal_percent(before, cpu_times())
        sc = load(name)
        m["sensor_rate_hz"], m["cameras"] = sc.run.sensor_rate_hz, len(sc.sensors.camera_axes)
        return m


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=200)
    ap.add_argument("--runs", nargs="*", default=["exp4:10", "sim1:5", "exp4:10:realtime"], metavar="SCENARIO:SECONDS[:MODE]")
    ap.add_argument("--no-runs", action="store_true")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    before = cpu_times()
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
    flights = {fmt: flight_rows(fmt) for fmt in ("raw", "jpeg")}
    photo = photo_row(min(a.repeat, 20))
    print("\n| offline figure (issue 21's goals) | raw (one host: shared memory) | JPEG (to other hosts) | goal |\n"
          "|---|---:|---:|---:|")
    r, j = flights["raw"], flights["jpeg"]
    print(f"| world: render + encode per camera image (exp4 from 2 s, 60 ticks, median of ticks) | "
          f"{r['world_ms_per_image']:.2f} ms | {j['world_ms_per_image']:.2f} ms | <= 0.25 ms |\n"
          f"| agent: images parsed and decoded, detected, patterns to MAVs, per frame of six cameras, exp4's busiest MAV "
          f"({r['busiest_patterns_per_frame']:.1f} patterns a frame) | {r['agent_ms_per_frame']:.2f} ms | "
          f"{j['agent_ms_per_frame']:.2f} ms | <= 3 ms |\n"
          f"| detector per measured pattern (that MAV: detector time / patterns) | {r['detector_ms_per_pattern']:.3f} ms "
          f"| {j['detector_ms_per_pattern']:.3f} ms | <= 0.05 ms |")
    if photo is None:
        print(f"| mavswarm detect, 1280 x 720 photograph of 48 patterns | — (no photographs at {WHYCON_REAL}) | | <= 10 ms |")
    else:
        print(f"| mavswarm detect, 1280 x 720 photograph of 48 real prints resampled onto a real arena (found "
              f"{photo[1]} of 48, {photo[2]} elsewhere) | {photo[0]:.1f} ms | | <= 10 ms |")
    print(f"(host steal {steal_percent(before, cpu_times()):.1f} %)", flush=True)
    if a.no_runs:
        return
    print("\n| run (image mode, recorded) | rtf | collisions | frames unanswered [%] | RMSE <= 2 m [m] | detector range "
          "error p50 / p95 [%] | CPU per sim s: world / agents (max) / recorder / total | world CPU per image [ms] "
          "| busiest agent's CPU per frame [ms] | agent PSS mean / max [MB] | camera MB/s on the wire | recording MB per sim minute "
          "| host steal [%] |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for spec in a.runs:
        m = run(spec)
        sim_s, wall = m["sim_duration_s"], m["wall_s"]
        c = m.get("cpu_s_per_sim_s") or {}
        hz, cams = m["sensor_rate_hz"], m["cameras"] * m["agents"]
        cpu = (f"{c.get('world', 0):.2f} / {c.get('agents_sum', 0):.2f} ({c.get('agents_max', 0):.3f}) / "
               f"{c.get('recorder', 0):.2f} / {c.get('total', 0):.2f}") if c else "—"
        un = "—" if m.get("unanswered_pct") is None else f"{m['unanswered_pct']:.2f}"
        print(f"| {spec} ({m['agents']} MAVs) | {m['rtf']:.3f} | {m['collisions']} | {un} | {m['localization_rmse_2m_m']} | "
              f"{m.get('detector_range_error_p50_pct')} / {m.get('detector_range_error_p95_pct')} | {cpu} | "
              f"{1e3 * c.get('world', 0) / (hz * cams):.2f} | {1e3 * c.get('agents_max', 0) / hz:.1f} | "
              f"{m.get('agent_pss_mb_mean')} / {m.get('agent_pss_mb_max')} | "
              f"{m['camera_MB'] / wall:.1f} | {m['file_MB'] * 60.0 / sim_s:.0f} | {m['steal']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
