"""The world process: runs WorldSim and talks Zenoh (DESIGN.md sections 3-5).

Lockstep: publish tick k's truth and sensor frames, wait until every live agent answered with a setpoint
stamped k (re-sending a frame an agent has not answered within ``resend_s``), integrate, repeat. An agent
whose liveliness token vanishes is no longer waited for and its vehicle enters failsafe after 0.5 s.
Realtime: advance with the wall clock and apply the newest setpoint each agent sent.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from scipy.spatial.transform import Rotation

from mavswarm.console import say
from mavswarm.scenario import Scenario
from mavswarm.wire import codec, keys, pb, viz, zconf
from mavswarm.wire.channel import Pump, drain, fifo
from mavswarm.world import kernel
from mavswarm.world.sim import AgentSensors, Contact, WorldSim

log = logging.getLogger("mavswarm.world")
WAKE_S = 0.05  # [s] lockstep: longest wait for a setpoint before liveliness and re-sends are looked at
MAX_LAG_S = 0.1  # [s] realtime: how far behind the wall clock the world catches up; beyond, the schedule slips


class LatencyHistogram:
    """Latencies in logarithmic bins (1 us .. 100 s, 1 % wide): quantiles to within 0.5 % in fixed memory,
    however long the flight (a list of every one grew the world by 45 MB in 30 minutes of sim1)."""

    LO, HI, RATIO = 1e-6, 100.0, 1.01

    def __init__(self) -> None:
        self.edges = self.LO * self.RATIO ** np.arange(int(np.ceil(np.log(self.HI / self.LO) / np.log(self.RATIO))) + 1)
        self.counts = np.zeros(len(self.edges) + 1, np.int64)  # [0]: below LO, [-1]: above HI
        self.count = 0

    def add(self, seconds: float) -> None:
        self.counts[int(np.searchsorted(self.edges, seconds, side="right"))] += 1
        self.count += 1

    def quantile(self, q: float) -> float:
        """The ``q`` quantile [s]: the geometric middle of the bin it falls in."""
        k = int(np.searchsorted(np.cumsum(self.counts), q * self.count, side="left"))
        if k == 0:
            return self.LO
        if k >= len(self.edges):
            return self.HI
        return float(np.sqrt(self.edges[k - 1] * self.edges[k]))


@dataclass
class WorldStats:
    ticks: int = 0
    rx_setpoints: int = 0
    rx_malformed: int = 0
    rx_stale: int = 0
    rx_late: int = 0  # realtime: setpoints refused as answers to frames older than [autopilot] setpoint_max_age
    resends: int = 0
    wall_s: float = 0.0
    publish_s: float = 0.0  # wall time spent sensing and publishing
    wait_s: float = 0.0  # wall time waiting for setpoints (lockstep)
    physics_s: float = 0.0  # wall time integrating
    publish_cpu_s: float = 0.0  # CPU time of the world's main thread in each phase
    wait_cpu_s: float = 0.0
    physics_cpu_s: float = 0.0
    # realtime: each setpoint's latency from its frame's put to its arrival here, and frames answered
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)
    frames_sent: int = 0
    frames_answered: int = 0  # setpoints answering a frame no earlier setpoint of that agent answered
    slips: int = 0  # realtime: times the world fell more than MAX_LAG_S behind and its schedule slipped
    slipped_s: float = 0.0  # the wall time given up so [s]

    def latency_line(self) -> str:
        if not self.latency.count:
            return ""
        p50, p99 = (1e3 * self.latency.quantile(q) for q in (0.50, 0.99))
        skipped = 100.0 * (1.0 - self.frames_answered / max(self.frames_sent, 1))
        return (f"; realtime: frame -> setpoint p50 {p50:.2f} ms, p99 {p99:.2f} ms, frames answered "
                f"{self.frames_answered} of {self.frames_sent} ({skipped:.2f} % unanswered)")


class FrameSchedule:
    """Realtime: when frame ``tick`` is due on the wall clock — ``start + tick * dt`` — where the world
    catches up a lag of at most ``max_lag`` by running frames back to back. A world that fell further
    behind (a stalled or starved process) does not: the schedule slips, the frame is due now, and the
    slip is counted. Catching up a long stall would run seconds of simulated time in a burst that the
    processes outside — agents, vehicle bridges, on the wall clock — cannot follow: an autopilot would see
    no setpoint for the length of the burst and trip its offboard-loss failsafe, a world-side hiccup
    passed on as a vehicle's. ``clock`` is injected for tests."""

    def __init__(self, dt: float, max_lag: float = MAX_LAG_S, clock=time.monotonic):
        self.dt, self.max_lag, self.clock = dt, max_lag, clock
        self.start = clock()
        self.slips, self.slipped_s = 0, 0.0

    def due(self, tick: int) -> float:
        """The wall time frame ``tick`` is due (now or later when the world is on time or catching up)."""
        due, now = self.start + tick * self.dt, self.clock()
        lag = now - due
        if lag > self.max_lag:
            self.start += lag
            self.slips += 1
            self.slipped_s += lag
            return now
        return due


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)


def keep_freed_memory(trim: int = 128 << 20, mmap: int = 32 << 20) -> bool:
    """glibc's malloc told to keep what the world frees for its next tick: blocks up to ``mmap`` bytes come from
    the heap (not a fresh mapping each), and the heap gives back its top only beyond ``trim`` free bytes. A
    tick's large arrays (at 100 MAVs the sensor model's (N, M, 3) pairs, ~240 kB each) were otherwise mapped
    and faulted in page by page every tick: 4 500 page faults a second in flight, 490 with this. Whether it took
    (False off glibc, where nothing is changed)."""
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return mallopt(M_TRIM_THRESHOLD, trim) == 1 and mallopt(M_MMAP_THRESHOLD, mmap) == 1


def _vec(v: pb.Vector3, a: np.ndarray) -> None:
    v.x, v.y, v.z = float(a[0]), float(a[1]), float(a[2])


def sensor_message(s: AgentSensors, frame_id: str) -> pb.SensorFrame:
    msg = pb.SensorFrame(agent_id=s.agent_id, tick=s.tick)
    msg.header.stamp_ns = s.stamp_ns
    msg.header.frame_id = frame_id
    q = msg.q_local_body
    q.x, q.y, q.z, q.w = (float(v) for v in s.q_local_body)
    _vec(msg.omega_body, s.omega_body)
    _vec(msg.v_local, s.v_local)
    _detections(msg, s)
    if s.target_body is not None:
        msg.has_target = True
        _vec(msg.target.p_body, s.target_body)
    return msg


def _detections(msg: pb.SensorFrame | pb.CameraDetections, s: AgentSensors) -> None:
    """The camera's detections, packed (the same fields in both messages)."""
    codec.extend_arrays(msg, neighbours_p_body=s.neighbours_body, obstacles_center_body=s.obstacles_body,
                        obstacles_radius=s.obstacle_radius)


def detections_message(s: AgentSensors, frame_id: str) -> pb.CameraDetections:
    """MAVLink mode: what the cameras see, without the MAV's own state (its bridge has that from MAVLink)."""
    msg = pb.CameraDetections(agent_id=s.agent_id, frame=s.tick)
    msg.header.stamp_ns = s.stamp_ns
    msg.header.frame_id = frame_id
    _detections(msg, s)
    return msg


@dataclass(frozen=True)
class MavlinkOptions:
    """``mavswarm world --mavlink``: every vehicle is also a MAVLink autopilot (world/sitl.py)."""

    flavour: str = "px4"
    host: str = "127.0.0.1"
    remote_base: int = 14540  # vehicle i sends to UDP remote_base + i (PX4's offboard API ports)
    signing_key: bytes | None = None


class WorldNode:
    def __init__(self, session: zenoh.Session, scenario: Scenario, ns: str, mode: str, await_tokens: tuple[str, ...] = (),
                 mavlink: MavlinkOptions | None = None, shared_memory: bool = False):
        self.session = session
        self.sc = scenario
        self.ns = ns
        self.mode = "realtime" if mavlink else mode  # MAVLink vehicles fly on the wall clock
        self.await_tokens = await_tokens
        self.mavlink = mavlink
        self.fleet = None
        if scenario.sensors.mode == "images":
            import cv2

            # no OpenCV thread pool: with 2 workers on 2 cores a tick renders in the same wall time for twice the
            # CPU (exp4: 15.5 ms a tick, 30.9 ms of CPU against 15.8), and the workers' spin is taken from the agents
            cv2.setNumThreads(1)
        self.sim = WorldSim(scenario, ground=mavlink is not None)
        kernel.warm_up()  # compiled physics loaded before the token is declared
        self.n = self.sim.n
        self.stats = WorldStats()
        self.stop = threading.Event()
        self.alive: set[int] = set()
        self.others: set[str] = set()
        # On the wall clock a camera frame is never waited for: a frame a link cannot take now is dropped (the
        # next one replaces it 33 ms later), so one agent host cut off cannot stall the world and every other
        # MAV behind Zenoh's blocked queue. In lockstep every frame must arrive (BLOCK) and the world waits anyway.
        reliable = mode == "lockstep" and mavlink is None
        if mavlink is None:
            self.pub_sensors = [codec.declare(session, keys.sensors(ns, i), pb.SensorFrame, realtime=True, reliable=reliable)
                                for i in range(self.n)]
        else:
            # the bridges take each MAV's own state from its autopilot: the world gives them what the cameras see
            self.pub_sensors = [codec.declare(session, keys.camera_detections(ns, i), pb.CameraDetections, realtime=True,
                                              reliable=False) for i in range(self.n)]
        self.pub_images: list[list[codec.SeqPublisher]] = []
        self.pub_calib: list[list[codec.SeqPublisher]] = []
        self.sent_images: dict[int, list] = {}
        self.empty_encoded: list = []
        self.raw_buffers: list = []  # raw images: [tick % 1 or 2 (pipelined)][agent][camera] images.RawBuffer
        self.camera_q = None
        self.shm = None  # image mode, raw images over shared memory: the pool they are put from
        self.image_format = "jpeg"  # image mode: what the images are sent as (``[sensors] image_format``, "auto" resolved)
        if self.sim.images_mode:
            # each camera's optical frame in the body frame: columns = its axes, i.e. the rig basis transposed
            self.camera_q = Rotation.from_matrix(np.swapaxes(self.sim.rig.bases, 1, 2)).as_quat()
            from mavswarm.perception import images

            se = scenario.sensors
            ncam = len(se.camera_axes)
            self.image_format = images.wire_format(se.image_format, shared_memory)
            self.pub_images = [[codec.declare(session, keys.camera(ns, i, c), images.message_type(self.image_format),
                                              realtime=True, reliable=reliable) for c in range(ncam)] for i in range(self.n)]
            self.pub_calib = [[codec.declare(session, keys.camera_calibration(ns, i, c), images.CameraCalibration)
                               for c in range(ncam)] for i in range(self.n)]
            if shared_memory and self.image_format == "raw":
                self.shm = _image_pool(SHM_TICKS * self.n * ncam * (self.sim.rig.camera.width * self.sim.rig.camera.height + 256))
        self.pub_truth = codec.declare(session, keys.truth(ns), PosesInFrame)
        self.pub_scene = codec.declare(session, keys.scene(ns), SceneUpdate)  # 10 Hz: BLOCK, so recordings are whole
        self.pub_tf = codec.declare(session, keys.tf(ns), FrameTransforms)
        self.pub_events = codec.declare(session, keys.events(ns), pb.WorldEvent)
        self.pub_clock = codec.declare(session, keys.clock(ns), pb.Clock)
        self.setpoints = None  # MAVLink mode: setpoints reach the vehicles through their bridges, not here
        if mavlink is None:
            self.sub_sp = session.declare_subscriber(keys.setpoint_any(ns), fifo(65536))
            self.setpoints = Pump(self.sub_sp, "setpoints")  # waited on, not polled
        self.sub_alive = session.liveliness().declare_subscriber(keys.alive_any(ns), fifo(4096), history=True)
        # this session's epoch, announced before any frame carries it (see pb.SensorFrame.epoch)
        self.epoch = keys.new_epoch()
        self.epoch_token = session.liveliness().declare_token(keys.alive_epoch(ns, self.epoch))
        self.token = session.liveliness().declare_token(keys.alive_world(ns))
        self.sent_frames: dict[int, pb.SensorFrame] = {}
        self.awaited_tick = -1  # lockstep: the frame whose answers the next integration waits for
        self.early: dict[int, np.ndarray] = {}  # pipelined lockstep: answers to the newest frame, for the next tick
        # realtime: when each agent's frame of the last 64 ticks was put (a late answer is still matched)
        self.put_at: list[tuple[int, np.ndarray]] = [(-1, np.zeros(0))] * 64
        self.running = False
        self.scene_every = max(1, int(round(scenario.run.sensor_rate_hz / scenario.run.scene_rate_hz)))
        self.trail: deque[np.ndarray] = deque(maxlen=max(2, int(round(viz.TRAIL_S * scenario.run.scene_rate_hz))))
        self.t_wall0 = time.monotonic()

    # ---- inputs ------------------------------------------------------------------------------------

    def _poll(self, pending: set[int] | None) -> bool:
        """Handle every liveliness change and setpoint waiting; True when there was any."""
        alive = drain(self.sub_alive)
        for sample in alive:
            self._handle("alive", sample, pending)
        sps = self.setpoints.drain() if self.setpoints is not None else []
        for sample in sps:
            self._handle("sp", sample, pending)
        return bool(alive or sps)

    def _handle(self, tag: str, sample: zenoh.Sample, pending: set[int] | None) -> None:  # noqa: C901 - a branch per lockstep/realtime/MAVLink case of one tick
        key = str(sample.key_expr)
        if tag == "alive":
            i = keys.agent_id_from_key(key, self.ns)
            if i is None:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.others.add(key)
                else:
                    self.others.discard(key)
                return
            if not 0 <= i < self.n:
                log.warning("agent %d is not in this scenario (0..%d); ignored", i, self.n - 1)
                return
            # before the run starts nothing is published (a recorder may not be up yet): RUN_STARTED and
            # the AGENT_JOINED events that follow it describe who is there
            if sample.kind == zenoh.SampleKind.PUT and i not in self.alive:
                self.alive.add(i)
                if self.running:
                    self._event(pb.EVENT_KIND_AGENT_JOINED, [i], detail="liveliness token declared", frame_of=i)
            elif sample.kind == zenoh.SampleKind.DELETE and i in self.alive:
                self.alive.discard(i)
                if pending is not None:
                    pending.discard(i)
                if self.running:
                    self._event(pb.EVENT_KIND_AGENT_LEFT, [i], detail="liveliness token gone")
            return
        # a setpoint
        self.stats.rx_setpoints += 1
        i = keys.agent_id_from_key(key, self.ns)
        try:
            sp = codec.decode(pb.Setpoint, sample.payload.to_bytes(), codec.schema_of(sample.encoding), check_finite=False)
            acc = sp.accel
            if not all(math.isfinite(v) for v in (acc.x, acc.y, acc.z, sp.yaw)):  # every float of a Setpoint
                raise codec.Malformed("setpoint holds a non-finite number")
            if i is None or sp.agent_id != i or not 0 <= i < self.n:
                raise codec.Malformed(f"setpoint on {key} names agent {sp.agent_id}")
            if sp.frame not in (pb.SETPOINT_FRAME_LOCAL, pb.SETPOINT_FRAME_UNSPECIFIED):
                raise codec.Malformed(f"setpoint frame {sp.frame} is not supported")
        except codec.Malformed as exc:
            self.stats.rx_malformed += 1
            if self.stats.rx_malformed <= 3 or self.stats.rx_malformed % 100 == 0:
                log.warning("dropped malformed setpoint #%d on %s: %s", self.stats.rx_malformed, key, exc)
            return
        a = np.array([acc.x, acc.y, acc.z])
        if self.mode == "lockstep":
            if pending is not None and sp.tick == self.awaited_tick and i in pending:
                pending.discard(i)
            elif self.sc.run.pipeline and sp.tick == self.sim.tick and i in self.alive and i not in self.early:
                self.early[i] = a  # an answer to the frame just published: the next integration's
                return
            else:
                self.stats.rx_stale += 1
                return
        elif sp.tick < self.last_tick_applied.get(i, -1):
            self.stats.rx_stale += 1
            return
        elif self.sim.tick - sp.tick > self.max_age_ticks:
            self.stats.rx_late += 1  # answers a frame too old to steer by (a slow link): refused, as if lost
            self.sim.refuse_setpoint(i)
            return
        else:
            tick, put_at = self.put_at[sp.tick % len(self.put_at)]
            if tick == sp.tick and sp.tick > self.last_tick_applied.get(i, -1) and put_at[i] > 0:
                self.stats.latency.add(time.monotonic() - put_at[i])
                self.stats.frames_answered += 1
        self.last_tick_applied[i] = sp.tick
        self.sim.set_setpoint(i, a)

    # ---- outputs -----------------------------------------------------------------------------------

    def _event(self, kind: int, agents: list[int], *, obstacle: int = -1, distance: float = 0.0, detail: str = "",
               frame_of: int | None = None) -> None:
        ev = pb.WorldEvent(kind=kind, agents=agents, obstacle=obstacle, distance_m=distance, detail=detail)
        ev.header.stamp_ns = self.sim.stamp_ns
        ev.header.frame_id = viz.WORLD_FRAME
        if frame_of is not None:
            _vec(ev.local_origin_world, self.sim.local_origin[frame_of])
            ev.local_yaw_world = float(self.sim.local_yaw[frame_of])
        self.pub_events.put(ev)

    def _publish_state(self) -> None:
        sim = self.sim
        q = Rotation.from_matrix(sim.vs.R).as_quat()
        self.pub_truth.put(viz.truth(sim.stamp_ns, sim.vs.x, q), sim.stamp_ns)
        clock = pb.Clock(tick=sim.tick, mode=pb.CLOCK_MODE_LOCKSTEP if self.mode == "lockstep" else pb.CLOCK_MODE_REALTIME)
        clock.header.stamp_ns = sim.stamp_ns
        clock.rtf = sim.t / max(time.monotonic() - self.t_wall0, 1e-9)
        clock.duration_s = self.sc.run.duration_s
        clock.collisions = sim.collisions
        clock.rx_malformed = self.stats.rx_malformed
        clock.agents_alive = len(self.alive)
        clock.slipped_s = self.stats.slipped_s
        self.pub_clock.put(clock)
        if sim.tick % self.scene_every == 0:
            self.trail.append(sim.vs.x.copy())
            self.pub_tf.put(viz.tf(sim.stamp_ns, sim.vs.x, q, self.camera_q, sim.local_yaw), sim.stamp_ns)
            self.pub_scene.put(viz.scene(
                sim.stamp_ns, sim.vs.x, sim.vp.collision_radius, sim.ap.failsafe,
                sim.obstacles.centres(sim.t), sim.obstacles.radius, sim.goal, np.stack(self.trail)), sim.stamp_ns)

    def _publish_sensors(self, only: set[int] | None = None) -> None:
        """Sense and publish this tick's frames (for ``only`` those agents); keeps them for re-sending.
        MAVLink mode: every vehicle's camera detections first, then every vehicle's telemetry of the same
        instant: the detections take the longer way (through the router), and a bridge that has them when
        the telemetry lands publishes its frame at once instead of holding fresh telemetry for them."""
        active = np.zeros(self.n, bool)
        active[list(self.alive if only is None else only)] = True
        self.sent_frames = {}
        build = sensor_message if self.mavlink is None else detections_message
        put_at = np.zeros(self.n)
        self.put_at[self.sim.tick % len(self.put_at)] = (self.sim.tick, put_at)

        def put_frame(s) -> None:
            msg = build(s, f"{viz.mav_frame(s.agent_id)}/base_link")
            if self.mavlink is None:
                msg.clock = pb.CLOCK_MODE_LOCKSTEP if self.mode == "lockstep" else pb.CLOCK_MODE_REALTIME
                msg.epoch = self.epoch
            self.sent_frames[s.agent_id] = msg
            self.pub_sensors[s.agent_id].put(msg)
            put_at[s.agent_id] = time.monotonic()

        sensed = {s.agent_id: s for s in self.sim.sense(active)}
        if self.sim.images_mode:
            # each agent's images, then its frame, as soon as they are rendered: agent i measures its
            # patterns while the world renders agent i + 1's (the images' noise is drawn per agent and tick,
            # the frames' from the world's generator before any rendering: the order changes nothing)
            self._publish_images(active, lambda i: put_frame(sensed.pop(i)) if i in sensed else None)
        for s in sensed.values():
            put_frame(s)
        if self.fleet is not None:
            for i in self.sent_frames:
                self.fleet.telemetry_one(self.sim, i, self.sim.t)
        self.stats.frames_sent += len(self.sent_frames)

    def _publish_images(self, active: np.ndarray, then=None) -> dict[int, list]:
        """Image mode: render, encode and put every camera image of the active agents, agent by agent, each
        agent's followed by ``then(i)`` (its frame, which it answers once the images of the same stamp are in);
        calibrations once a second."""
        from mavswarm.perception import images

        sim, se = self.sim, self.sc.sensors
        stamp = sim.stamp_ns
        if sim.tick % max(1, int(round(self.sc.run.sensor_rate_hz))) == 0:
            cam = sim.rig.camera
            for i in range(self.n):
                for c, pub in enumerate(self.pub_calib[i]):
                    pub.put(images.calibration(cam, stamp, viz.camera_frame(i, c)), stamp)
        raw = self.image_format == "raw"
        if not self.empty_encoded and not raw:  # an empty camera's image is one of a few: compressed once
            self.empty_encoded = [images.encode(img, self.image_format, 0, "", se.jpeg_quality) for img in sim.rig.empty]
        into = None
        if raw:  # drawn straight into the messages; pipelined, two ticks' worth (a late agent is sent the previous tick's again)
            cam = sim.rig.camera
            if not self.raw_buffers:
                self.raw_buffers = [[[images.RawBuffer(cam.width, cam.height, viz.camera_frame(i, c)) for c in range(len(sim.rig.bases))]
                                     for i in range(self.n)] for _ in range(2 if self.sc.run.pipeline else 1)]
            buffers = self.raw_buffers[sim.tick % len(self.raw_buffers)]
            into = lambda i: [b.pixels(stamp) for b in buffers[i]]  # noqa: E731

        def encode(i: int, shots: list) -> list[bytes | bytearray]:
            out = []
            for c, shot in enumerate(shots):
                if raw:
                    out.append(buffers[i][c].message(shot, sim.rig.empty))
                elif isinstance(shot, int):
                    msg = type(self.empty_encoded[shot])()
                    msg.CopyFrom(self.empty_encoded[shot])
                    msg.frame_id = viz.camera_frame(i, c)
                    msg.timestamp.FromNanoseconds(stamp)
                    out.append(msg.SerializeToString())
                else:  # encoded at once: the image is the rig's buffer, drawn again for the next vehicle
                    out.append(images.serialized(shot, self.image_format, stamp, viz.camera_frame(i, c), se.jpeg_quality))
            for pub, m in zip(self.pub_images[i], out):
                pub.put(m, stamp, self.shm)
            if then is not None:
                then(i)
            return out

        self.sent_images = sim.render(active, encode, into)
        return self.sent_images

    def _resend(self, agents: set[int], frames: dict[int, pb.SensorFrame], images: dict[int, list], stamp_ns: int) -> None:
        """Put the same frames again (same bytes, same noise: a re-send never changes the run)."""
        for i in agents:
            for pub, m in zip(self.pub_images[i] if self.pub_images else (), images.get(i, ())):
                pub.put(m, stamp_ns, self.shm)
            if i in frames:
                self.pub_sensors[i].put(frames[i])

    def _after_advance(self, entered: list[int], exited: list[int], contacts: list[Contact]) -> None:
        for i in entered:
            self._event(pb.EVENT_KIND_FAILSAFE_ENTERED, [i], detail="setpoint lost: holding position")
        for i in exited:
            self._event(pb.EVENT_KIND_FAILSAFE_EXITED, [i], detail="setpoints resumed")
        for c in contacts:
            if c.kind == "pair":
                self._event(pb.EVENT_KIND_COLLISION, [c.a, c.b], distance=c.distance, detail="MAVs in contact")
            else:
                self._event(pb.EVENT_KIND_OBSTACLE_COLLISION, [c.a], obstacle=c.b, distance=c.distance, detail="MAV touches obstacle")
        self.stats.ticks += 1

    # ---- loops -------------------------------------------------------------------------------------

    def wait_ready(self, timeout: float | None) -> bool:
        """Wait for every agent of the scenario (and the awaited tokens) to be alive."""
        deadline = None if timeout is None else time.monotonic() + timeout
        want = {f"{self.ns}/alive/{t}" for t in self.await_tokens}
        while not self.stop.is_set():
            # MAVLink vehicles do not wait for their agents: their bridges connect once the autopilots are up
            have = self.others | {keys.alive_agent(self.ns, i) for i in self.alive}
            if (self.mavlink is not None or len(self.alive) == self.n) and want <= have:
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            if not self._poll(None):
                self.stop.wait(0.01)
        return False

    def run(self, resend_s: float = 1.0) -> WorldStats:
        self.last_tick_applied: dict[int, int] = {}
        self.max_age_ticks = self.sc.autopilot.setpoint_max_age / self.sim.dt_frame + 1e-9
        self.t_wall0 = time.monotonic()
        self.running = True
        self._event(pb.EVENT_KIND_RUN_STARTED, sorted(self.alive), detail=f"{self.sc.name} seed {self.sc.run.seed} {self.mode}")
        for i in range(self.n):
            # every agent's local frame (truth, for analysis): origin and yaw in the world
            self._event(pb.EVENT_KIND_AGENT_JOINED, [i], detail="local frame", frame_of=i)
        n_ticks = self.sc.n_ticks
        if self.mavlink is not None:
            self._mavlink_loop(n_ticks)
        elif self.mode == "lockstep":
            self._lockstep(n_ticks, resend_s)
        else:
            self._realtime(n_ticks)
        self._publish_state()
        self.stats.wall_s = time.monotonic() - self.t_wall0
        self._event(pb.EVENT_KIND_RUN_FINISHED, sorted(self.alive), detail=f"ticks {self.stats.ticks} wall {self.stats.wall_s:.2f} s")
        return self.stats

    def _lockstep(self, n_ticks: int, resend_s: float) -> None:
        """Each tick: publish the frames of the state x_k, wait for the answers the next integration uses,
        integrate. Plain: the answers to frame k (the world waits while the agents work). Pipelined
        (``[run] pipeline``): the answers to frame k-1, which the agents computed while the world
        integrated and published — answers to frame k that come meanwhile are kept for the next tick."""
        st = self.stats
        pipelined = self.sc.run.pipeline
        self.early = {}
        prev: tuple[dict, dict, int] | None = None  # the previous tick's frames, images and stamp
        while self.sim.tick < n_ticks and not self.stop.is_set():
            t0, c0 = time.monotonic(), time.thread_time()
            self._publish_state()
            published = set(self.alive)
            if pipelined:
                # what the previous tick published is what is waited on now (nothing before the first frame)
                pending = set(prev[0]) & self.alive if prev is not None else set()
                self.awaited_tick = self.sim.tick - 1
                self._take_early(pending)
            else:
                pending = published
                self.awaited_tick = self.sim.tick
            self._publish_sensors(published)
            current = (self.sent_frames, self.sent_images, self.sim.stamp_ns)
            waited = prev if pipelined else current  # what a late agent is sent again
            t1, c1 = time.monotonic(), time.thread_time()
            self._await(pending, waited, resend_s)
            prev = current
            t2, c2 = time.monotonic(), time.thread_time()
            self._after_advance(*self.sim.advance())
            st.publish_s += t1 - t0
            st.wait_s += t2 - t1
            st.physics_s += time.monotonic() - t2
            st.publish_cpu_s += c1 - c0
            st.wait_cpu_s += c2 - c1
            st.physics_cpu_s += time.thread_time() - c2
        if pipelined and prev is not None:
            # the last frame's answers steer nothing more, but the run is over only when every agent has
            # answered it (and the recorder has its setpoints), as in plain lockstep; a late agent is sent
            # it again
            self.awaited_tick = self.sim.tick - 1
            pending = set(prev[0]) & self.alive
            self._take_early(pending)
            t1, c1 = time.monotonic(), time.thread_time()
            self._await(pending, prev, resend_s)
            st.wait_s += time.monotonic() - t1
            st.wait_cpu_s += time.thread_time() - c1

    def _take_early(self, pending: set[int]) -> None:
        """Pipelined: the answers to frame ``awaited_tick`` that came while it was not yet waited on, taken as if
        they came now (``pending`` loses their agents)."""
        early, self.early = self.early, {}
        for i, a in early.items():
            if i in pending:
                pending.discard(i)
                self.last_tick_applied[i] = self.awaited_tick
                self.sim.set_setpoint(i, a)

    def _await(self, pending: set[int], waited: tuple[dict, dict, int], resend_s: float) -> None:
        """Take setpoints and liveliness changes until every agent in ``pending`` has answered the frame
        ``awaited_tick`` (or left); one that has not within ``resend_s`` is sent ``waited`` again."""
        sent = time.monotonic()
        while pending and not self.stop.is_set():
            if self._poll(pending):
                continue
            sample = self.setpoints.get(WAKE_S)
            if sample is not None:
                self._handle("sp", sample, pending)
                continue
            if time.monotonic() - sent > resend_s:
                # an agent has not answered: send its frame again (it answers a repeat from its cache)
                self.stats.resends += len(pending)
                self._resend(pending, *waited)
                sent = time.monotonic()

    def _realtime(self, n_ticks: int) -> None:
        schedule = FrameSchedule(self.sim.dt_frame)
        while self.sim.tick < n_ticks and not self.stop.is_set():
            self._poll(None)
            self._publish_state()
            self._publish_sensors()
            self._after_advance(*self.sim.advance())
            # until the next frame is due, take each setpoint as it arrives (it acts from the next
            # integration on, as before): its arrival time is the latency an agent's answer took
            deadline = schedule.due(self.sim.tick)
            self.stats.slips, self.stats.slipped_s = schedule.slips, schedule.slipped_s
            while not self.stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                sample = self.setpoints.get(min(left, WAKE_S))
                if sample is not None:
                    self._handle("sp", sample, None)

    def _mavlink_loop(self, n_ticks: int) -> None:
        """Realtime with the fleet's MAVLink: commands in, the firmwares' control, physics, telemetry out
        (before the camera detections of the same instant, so a bridge has the state they belong to)."""
        from mavswarm.wire.flavours import flavour
        from mavswarm.world.sitl import MavlinkFleet

        opt = self.mavlink
        fleet = self.fleet = MavlinkFleet(self.sc, flavour(opt.flavour), opt.host, opt.remote_base, opt.signing_key)
        log.info("MAVLink fleet (%s): vehicle i sends to %s:%d + i", opt.flavour, opt.host, opt.remote_base)
        schedule = FrameSchedule(self.sim.dt_frame)
        all_agents = set(range(self.n))
        try:
            fleet.telemetry(self.sim, self.sim.t)
            while self.sim.tick < n_ticks and not self.stop.is_set():
                self._poll(None)
                fleet.receive(self.sim.t)
                fleet.control(self.sim, self.sim.t)
                self._after_advance(*self.sim.advance())
                self._publish_sensors(all_agents)  # with each vehicle's telemetry
                self._publish_state()
                for v in fleet.vehicles:
                    for text in v.events:
                        self._event(pb.EVENT_KIND_AUTOPILOT, [v.index], detail=text)
                    v.events.clear()
                delay = schedule.due(self.sim.tick) - time.monotonic()
                self.stats.slips, self.stats.slipped_s = schedule.slips, schedule.slipped_s
                if delay > 0:
                    self.stop.wait(delay)
        finally:
            fleet.close()

    def close(self) -> None:
        self.token.undeclare()
        self.epoch_token.undeclare()
        self.sub_alive.undeclare()  # sub_sp is pumped: the session's close undeclares it


SHM_TICKS = 4  # raw images over shared memory: the world's pool holds this many ticks of every camera's images
SHM_DIR = Path("/dev/shm")


def _image_pool(size: int):
    """A Zenoh shared-memory pool of ``size`` bytes for raw images (a buffer is free again once each receiver has
    let go of it; when none is, the image goes by socket), or None where /dev/shm has not room for it: a
    POSIX segment larger than its file system (a container's default is 64 MB) kills its writer with SIGBUS."""
    try:
        st = os.statvfs(SHM_DIR)
        free = st.f_bavail * st.f_frsize
    except OSError:
        free = 0
    if free < 1.5 * size:
        say(f"world: {SHM_DIR} has {free / 2**20:.0f} MB free, the raw images' pool needs {size / 2**20:.0f} MB (x 1.5): "
            "images go by socket (a container: --shm-size)")
        return None
    from zenoh import shm

    return shm.ShmProvider.default_backend(size)


ZENOH_REAL_TIME_QUEUE = 2  # Zenoh's own number of real-time batches a link queues
DROP_WAIT_US = 50_000  # realtime: how long a frame may wait for room in the world's own link before it is dropped


def session_config(conf: zenoh.Config, mode: str, mavlink: MavlinkOptions | None = None) -> zenoh.Config:
    """The world's Zenoh ``conf`` with what its links need where ``conf`` leaves Zenoh's defaults (a value set
    otherwise, e.g. by a config file, stays): room for a tick's burst of express frames and images
    (``wire.zconf.REAL_TIME_QUEUE`` real-time batches; in image mode exp4 x1.03 and x1.05 in two runs of
    bench/ab_rtf.py, 8 pairs of 8), and in realtime or MAVLink mode up to 1.5 frames of wait before a full link
    drops one."""
    key = "transport/link/tx/queue/size/real_time"
    if json.loads(conf.get_json(key)) == ZENOH_REAL_TIME_QUEUE:
        conf.insert_json5(key, str(zconf.REAL_TIME_QUEUE))
    key = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
    if (mode == "realtime" or mavlink is not None) and json.loads(conf.get_json(key)) == 1000:
        # Zenoh waits 1 ms by default: on a loaded machine the link to the local router is briefly full often
        # enough to lose 6-7 % of sim1's frames (measured). Up to 1.5 frames of wait keeps them; a dead remote
        # host is the routers' business (their queues drop at Zenoh's default), never this link's.
        conf.insert_json5(key, str(DROP_WAIT_US))
    return conf


def main(conf: zenoh.Config, scenario: Scenario, ns: str, mode: str, wait_s: float | None, await_tokens: tuple[str, ...],
         mavlink: MavlinkOptions | None = None) -> int:
    conf = session_config(conf, mode, mavlink)
    shared_memory = json.loads(conf.get_json("transport/shared_memory/enabled")) is True
    with zenoh.open(conf) as session:
        node = WorldNode(session, scenario, ns, mode, await_tokens, mavlink, shared_memory)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: node.stop.set())
        log.info("world up: %s, %d agents, %s; waiting for agents", scenario.name, node.n, node.mode)
        if not node.wait_ready(wait_s):
            if node.stop.is_set():
                node.close()
                return 130
            print(f"mavswarm world: error: only {len(node.alive)} of {node.n} agents came up within {wait_s} s", file=sys.stderr)
            node.close()
            return 3
        # every object made so far (numpy, scipy, Numba, Zenoh, the scene: ~120 000) out of the collector's sight:
        # a full collection of them stalled the tick it came in by ~40 ms (once per ~20 s of sim1 offline), a
        # slipped frame in realtime and a pause of the whole swarm in lockstep; with them frozen none came in 600 ticks
        gc.collect()
        gc.freeze()
        keep_freed_memory()
        stats = node.run()
        node.close()
        if node.fleet is not None:
            c = node.fleet.counters
            say(f"world: MAVLink: {c.rx} messages in, {c.tx} out, malformed {c.malformed}, for other systems "
                f"{c.foreign}, unsupported commands {c.unsupported}")
        # the run is flown: a line that cannot be written (a full disk under the log) does not change that
        say(
            f"world: {stats.ticks} ticks in {stats.wall_s:.2f} s, setpoints {stats.rx_setpoints}, "
            f"malformed {stats.rx_malformed}, stale {stats.rx_stale}, late {stats.rx_late}, resends {stats.resends}, "
            f"collisions {node.sim.collisions}; "
            f"per tick: publish {1e3 * stats.publish_s / max(stats.ticks, 1):.2f} ms, "
            f"wait {1e3 * stats.wait_s / max(stats.ticks, 1):.2f} ms, "
            f"physics {1e3 * stats.physics_s / max(stats.ticks, 1):.2f} ms; "
            f"cpu per tick: publish {1e3 * stats.publish_cpu_s / max(stats.ticks, 1):.2f} ms, "
            f"wait {1e3 * stats.wait_cpu_s / max(stats.ticks, 1):.2f} ms, physics {1e3 * stats.physics_cpu_s / max(stats.ticks, 1):.2f} ms"
            + (stats.latency_line() if node.mode == "realtime" else "")
            + (f"; behind the wall clock: slipped {stats.slipped_s:.2f} s in {stats.slips} slips" if node.mode == "realtime" else "")
            + (f"; images in shared memory, {sum(p.shm_misses for row in node.pub_images for p in row)} put by socket "
               "(no room in the pool)" if node.shm is not None else ""),
        )
        return 130 if node.stop.is_set() else 0
