"""The agent process: one MAV's companion computer on Zenoh.

Subscribes only to its own sensor key, publishes only its own setpoint and status. A frame it already
answered (the world re-sends unanswered frames) is answered again from a cache, so lockstep never
double-steps the filters. Malformed sensor messages are counted (in every AgentStatus) and dropped.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from mavswarm.agent import kernel
from mavswarm.agent.core import AgentOutput, SensorInput, SwarmAgent
from mavswarm.scenario import Scenario
from mavswarm.wire import codec, keys, pb, tracks
from mavswarm.wire.channel import Pump, drain, fifo, ring

log = logging.getLogger("mavswarm.agent")
IMAGE_WAIT_S = 2.0  # [s] lockstep, image mode: longest wait for a frame's camera images


def make_agent(sc: Scenario) -> SwarmAgent:
    return SwarmAgent(rules=sc.rules, camera=sc.sensors, tracker_params=sc.tracker, lead_s=lead_s(sc))


def lead_s(sc: Scenario, lockstep: bool = True) -> float:
    """[s] how far ahead the agent evaluates its rules: ``[rules] lead_s`` (a delay of its own, e.g. a real
    camera pipeline's) plus, in pipelined lockstep, the frame by which every setpoint acts late (on the
    wall clock a setpoint acts when it arrives: only ``lead_s``)."""
    return sc.rules.lead_s + (sc.dt if lockstep and sc.run.pipeline else 0.0)


def sensor_input(msg: pb.SensorFrame) -> SensorInput:
    """Decode a SensorFrame into arrays; raises codec.Malformed on non-finite or degenerate content.

    Every number goes into one array (one conversion: a frame is decoded 30 times a second by every agent); the
    fields are views of it. The numbers are finite when their sum is (a NaN or an infinity makes it so; so
    would numbers near 1e308, which no frame holds): Python's sum of the list before it becomes an array,
    instead of numpy's isfinite and a count (in flight, where every call runs cold: 115 -> 95 us a frame of
    60 neighbours)."""
    nb, oc, orad = msg.neighbours_p_body, msg.obstacles_center_body, msg.obstacles_radius
    n_nb, n_oc, n_or = len(nb), len(oc), len(orad)
    if n_nb % 3 or n_oc != 3 * n_or:
        raise codec.Malformed(f"sensor frame packs {n_nb} neighbour and {n_oc} obstacle coordinates for "
                              f"{n_or} radii (3 per detection, one radius per obstacle)")
    q, v, t = msg.q_local_body, msg.v_local, msg.target.p_body
    qx, qy, qz, qw = q.x, q.y, q.z, q.w
    values = [qx, qy, qz, qw, v.x, v.y, v.z, t.x, t.y, t.z, *orad, *oc, *nb]
    if not math.isfinite(sum(values)):
        raise codec.Malformed("sensor frame holds a non-finite number")
    flat = np.array(values, float)
    qn = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(qn - 1.0) > 1e-3:
        raise codec.Malformed(f"attitude quaternion has norm {qn:.3f}, not 1")
    if n_or and min(orad) <= 0.0:
        raise codec.Malformed("obstacle with a non-positive radius")
    k = 10 + n_or
    return SensorInput(msg.header.stamp_ns * 1e-9, msg.tick, flat[:4], flat[4:7], flat[k + n_oc:].reshape(-1, 3),
                       flat[k:k + n_oc].reshape(-1, 3), flat[10:k], flat[7:10] if msg.has_target else None)


def _vec(v: pb.Vector3, a: np.ndarray) -> None:
    v.x, v.y, v.z = float(a[0]), float(a[1]), float(a[2])


class Shutdown(BaseException):
    """Raised by the SIGINT/SIGTERM handler to leave the blocking receive."""


_SHUTTING_DOWN = []  # the first signal is taken: a second one (the launcher's SIGTERM after a Ctrl-C, say) arriving
# while the cleanup sets the handlers aside must not raise into it


def _raise_shutdown(*_: object) -> None:
    if not _SHUTTING_DOWN:
        _SHUTTING_DOWN.append(True)
        raise Shutdown


@dataclass
class Counters:
    frames: int = 0
    malformed: int = 0
    duplicates: int = 0
    skipped: int = 0  # valid frames superseded by a newer one before they were processed (realtime)
    bad_images: int = 0  # image mode: camera messages that did not decode as the rig's camera image
    missing_images: int = 0  # image mode: cameras whose image had not come when the frame was answered
    stale: int = 0  # frames of another world session than the agent's, or older than its newest: not answered


class AgentNode:
    def __init__(self, session: zenoh.Session, agent_id: int, scenario: Scenario, ns: str, status_every: int = 3,
                 every_frame: bool = False, null: bool = False):
        """``null``: a benchmark's null agent — every frame answered at once with a zero acceleration (hover),
        no localization and no rules: what is left of a lockstep tick is the transport (the floor)."""
        self.session = session
        self.null = null
        self.every_frame = every_frame
        self.status_every = status_every
        self.id = agent_id
        self.sc = scenario
        self.ns = ns
        self.agent = make_agent(scenario)
        kernel.warm_up_all()  # compiled code loaded before the token is declared, not on the first frame
        self.counters = Counters()
        self.last_tick: int | None = None
        # the world session followed (pb.SensorFrame.epoch): the first one heard, then one announced by its
        # liveliness token; the callback only adds and removes (set operations hold under the GIL)
        self.epoch: int | None = None
        self.announced: set[int] = set()
        self.epoch_watch = session.liveliness().declare_subscriber(keys.alive_epochs(ns), self._on_epoch, history=True)
        self.cached: pb.Setpoint | None = None
        self.pub_sp = codec.declare(session, keys.setpoint(ns, agent_id), pb.Setpoint, realtime=True)
        self.pub_status = codec.declare(session, keys.status(ns, agent_id), pb.AgentStatus)
        self.rig = None
        if scenario.sensors.mode == "images":
            import cv2

            from mavswarm.perception.vision import RigDetector

            cv2.setNumThreads(1)  # one MAV per process, many processes per machine: no OpenCV thread pool
            self.rig = RigDetector.for_sensors(scenario.sensors)
            self.images: dict[int, dict[int, np.ndarray]] = {}  # stamp -> camera -> image
            self.patterns = np.zeros((0, 3))
            self.image_sub = session.declare_subscriber(keys.camera_any(ns, agent_id), fifo(1024))
            self.image_pump = Pump(self.image_sub, "camera")
        # newest-wins for flight; every frame (a deep FIFO) for re-running a recording
        self.sub = session.declare_subscriber(keys.sensors(ns, agent_id), fifo(65536) if every_frame else ring(16))
        # declared last: whoever sees the token can rely on the subscriber being there
        self.token = session.liveliness().declare_token(keys.alive_agent(ns, agent_id))

    def decode(self, sample: zenoh.Sample) -> tuple[pb.SensorFrame, SensorInput] | None:
        """The frame in ``sample``, or None (counted) when it is malformed or not addressed to this agent."""
        try:
            msg = codec.decode(pb.SensorFrame, sample.payload.to_bytes(), codec.schema_of(sample.encoding), check_finite=False)
            if msg.agent_id != self.id:
                raise codec.Malformed(f"frame for agent {msg.agent_id} on agent {self.id}'s key")
            return msg, (None if self.null else sensor_input(msg))
        except codec.Malformed as exc:
            self.counters.malformed += 1
            if self.counters.malformed <= 3 or self.counters.malformed % 100 == 0:
                log.warning("agent %d dropped malformed sensor message #%d: %s", self.id, self.counters.malformed, exc)
            return None

    def handle(self, samples: list[zenoh.Sample]) -> None:
        """Answer the newest valid frame among ``samples`` (everything that arrived since the last step), or
        each of them in order with ``every_frame`` (re-running localization on a replayed recording) and for
        lockstep frames (the world waits for each answer; pipelined, two frames may be waiting)."""
        newest = None
        for sample in samples:
            got = self.decode(sample)
            if got is None:
                continue
            if self.every_frame or got[0].clock == pb.CLOCK_MODE_LOCKSTEP:
                self.answer(*got)
                continue
            if newest is not None:
                self.counters.skipped += 1
            newest = got
        if newest is not None:
            self.answer(*newest)

    def _on_epoch(self, sample: zenoh.Sample) -> None:
        e = keys.epoch_of(self.ns, str(sample.key_expr))
        if e is not None:
            (self.announced.add if sample.kind == zenoh.SampleKind.PUT else self.announced.discard)(e)

    def current(self, msg: pb.SensorFrame) -> bool:
        """Whether ``msg`` is to be answered: a frame of the followed world session not older than its newest
        (a repeat of the newest is answered from the cache), or the first frame of a session announced by its
        token (a restarted world: the agent starts afresh). Anything else — a frame recorded earlier and sent
        again, an old session's late frames — is counted as stale and not answered."""
        e = msg.epoch
        if e == self.epoch:
            if self.last_tick is not None and msg.tick < self.last_tick:
                self.counters.stale += 1
                return False
            return True
        if self.epoch is not None and e not in self.announced:
            self.counters.stale += 1
            if self.counters.stale <= 3 or self.counters.stale % 100 == 0:
                log.warning("agent %d: frame of world session %016x, not the one followed (%016x) nor announced: "
                            "not answered (#%d)", self.id, e, self.epoch, self.counters.stale)
            return False
        if self.epoch is not None:
            log.info("agent %d: world session %016x follows %016x (a restarted world): starting afresh", self.id, e, self.epoch)
            self.agent = make_agent(self.sc)
        self.epoch, self.last_tick, self.cached = e, None, None
        return True

    def setpoint(self, msg: pb.SensorFrame, accel: np.ndarray) -> pb.Setpoint:
        """The answer to frame ``msg``: acceleration ``accel`` in the local frame, stamped as the frame."""
        sp = pb.Setpoint(agent_id=self.id, tick=msg.tick, frame=pb.SETPOINT_FRAME_LOCAL)
        sp.header.stamp_ns = msg.header.stamp_ns
        sp.header.frame_id = f"mav{self.id}/local"
        _vec(sp.accel, accel)
        return sp

    def answer(self, msg: pb.SensorFrame, frame: SensorInput | None) -> None:
        if not self.current(msg):
            return
        if self.null:
            self.counters.frames += 1
            self.pub_sp.put(self.setpoint(msg, np.zeros(3)))
            return
        if self.last_tick is not None and frame.tick == self.last_tick and self.cached is not None:
            self.counters.duplicates += 1
            self.pub_sp.put(self.cached)
            return
        self.counters.frames += 1
        imgs = None
        if self.rig is not None:
            imgs = self.collect_images(msg.header.stamp_ns, msg.clock == pb.CLOCK_MODE_LOCKSTEP)
        self.agent.lead_s = lead_s(self.sc, msg.clock == pb.CLOCK_MODE_LOCKSTEP)  # the world's clock says
        t0 = time.perf_counter()  # the step: detection (image mode), localization and rules
        if imgs is not None:
            nb, self.patterns = self.rig.neighbours(imgs)  # the neighbours and the patterns seen, body frame
            frame = dataclasses.replace(frame, neighbours_body=nb)
        out = self.agent.step(frame)
        step_us = (time.perf_counter() - t0) * 1e6
        sp = self.setpoint(msg, out.accel)
        self.pub_sp.put(sp)
        self.cached = sp
        self.last_tick = frame.tick
        if frame.tick % self.status_every == 0:
            self.pub_status.put(self.status(msg.header.stamp_ns, frame.tick, out, step_us))

    def _stash(self, sample: zenoh.Sample) -> None:
        """Keep one camera image by its stamp (or count it and drop it)."""
        from mavswarm.perception import images

        try:
            c = keys.camera_index(str(sample.key_expr))
            if c is None or c >= len(self.rig.detectors):
                raise codec.Malformed(f"{sample.key_expr} is no camera of this rig")
            schema = codec.schema_of(sample.encoding)
            if schema == images.RawImage.DESCRIPTOR.full_name:  # the pixels stay in the received bytes
                img, stamp = images.decode_raw(sample.payload.to_bytes(), self.rig.camera)
            else:
                msg = codec.decode(images.CompressedImage, sample.payload.to_bytes(), schema, check_finite=False)
                img = images.decode(msg, self.rig.camera)
                stamp = images.stamp_ns(msg.timestamp)
        except codec.Malformed as exc:
            self.counters.bad_images += 1
            if self.counters.bad_images <= 3 or self.counters.bad_images % 100 == 0:
                log.warning("agent %d dropped camera message #%d: %s", self.id, self.counters.bad_images, exc)
            return
        self.images.setdefault(stamp, {})[c] = img

    def collect_images(self, stamp_ns: int, wait: bool) -> dict[int, np.ndarray]:
        """The rig's images of the frame stamped ``stamp_ns``: with ``wait`` (lockstep) until every camera's
        is in, else what came within a few ms (they were put before the frame); older ones are dropped."""
        want = len(self.rig.detectors)
        deadline = time.monotonic() + (IMAGE_WAIT_S if wait else 0.005)
        while True:
            for sample in self.image_pump.drain():
                self._stash(sample)
            if len(self.images.get(stamp_ns, {})) >= want:
                break
            left = deadline - time.monotonic()
            if left <= 0:
                break
            sample = self.image_pump.get(left)
            if sample is not None:
                self._stash(sample)
        got = self.images.pop(stamp_ns, {})
        for s in [s for s in self.images if s < stamp_ns]:
            del self.images[s]
        self.counters.missing_images += want - len(got)
        return got

    def status(self, stamp_ns: int, tick: int, out: AgentOutput, step_us: float) -> pb.AgentStatus:
        st = pb.AgentStatus(agent_id=self.id, tick=tick, step_time_us=step_us, tentative_tracks=out.tentative)
        st.header.stamp_ns = stamp_ns
        st.header.frame_id = f"mav{self.id}/local"
        tv = out.tracks
        tracks.put(st, tv.ids, tv.hits, tv.rel, tv.vrel)
        f = out.forces
        _vec(st.f_ind, f.f_ind)
        _vec(st.f_goal, f.f_goal)
        _vec(st.f_obs, f.f_obs)
        _vec(st.f_swarm, f.f_swarm)
        _vec(st.accel_cmd, f.accel)
        st.rx_frames = self.counters.frames
        st.rx_malformed = self.counters.malformed
        st.rx_duplicates = self.counters.duplicates
        st.rx_stale = self.counters.stale
        if self.rig is not None:
            st.rx_bad_images = self.counters.bad_images
            st.missing_images = self.counters.missing_images
            codec.extend_arrays(st, patterns_p_body=self.patterns)
        return st

    def spin(self) -> None:
        """Answer frames until a signal raises :class:`Shutdown` (the blocking recv is interruptible)."""
        try:
            while True:
                first = self.sub.recv()
                self.handle([first, *drain(self.sub)])
        except Shutdown:
            pass

    def close(self) -> None:
        self.token.undeclare()
        self.epoch_watch.undeclare()
        self.sub.undeclare()


def main(conf: zenoh.Config, agent_id: int, scenario: Scenario, ns: str, exit_with_world: bool = False,
         status_every: int = 3, every_frame: bool = False, world_grace_s: float = 0.0, null: bool = False) -> int:
    with zenoh.open(conf) as session:
        node = AgentNode(session, agent_id, scenario, ns, status_every, every_frame, null)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _raise_shutdown)
        watcher = None
        if exit_with_world:
            seen, present = threading.Event(), threading.Event()

            def leave_unless_back() -> None:
                if not present.is_set():
                    os.kill(os.getpid(), signal.SIGTERM)  # wakes the main thread out of its receive

            def on_world(sample: zenoh.Sample) -> None:
                if sample.kind == zenoh.SampleKind.PUT:
                    seen.set()
                    present.set()
                elif seen.is_set():
                    present.clear()
                    # across machines the token also goes when a link does: wait that long for it to come back
                    timer = threading.Timer(world_grace_s, leave_unless_back)
                    timer.daemon = True
                    timer.start()

            watcher = session.liveliness().declare_subscriber(keys.alive_world(ns), on_world, history=True)
        log.info("agent %d up on %s", agent_id, keys.sensors(ns, agent_id))
        cpu0, wall0 = time.process_time(), time.monotonic()
        node.spin()
        for sig in (signal.SIGINT, signal.SIGTERM):  # a second signal must not interrupt the cleanup
            signal.signal(sig, signal.SIG_IGN)
        c = node.counters
        cpu = time.process_time() - cpu0
        print(f"agent {agent_id}: frames {c.frames}, malformed {c.malformed}, duplicates {c.duplicates}, "
              f"skipped {c.skipped}; cpu {cpu:.2f} s in {time.monotonic() - wall0:.1f} s "
              f"({1e3 * cpu / max(c.frames, 1):.2f} ms per frame, startup excluded)", file=sys.stderr)
        if watcher is not None:
            watcher.undeclare()
        node.close()
    return 0
