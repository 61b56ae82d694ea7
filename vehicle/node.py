"""``mavswarm vehicle``: the vehicle bridge process, one per MAV (on its companion computer).

Takes the world's place for agent i (DESIGN.md section 8): publishes ``<ns>/agent/<i>/sensors`` and takes
``<ns>/agent/<i>/setpoint``, with a pymavlink link to the autopilot on the other side. The link is drained
by a thread of its own; Zenoh samples arrive through pump threads; both feed one queue that the main loop
works through, so nothing blocks in a callback and the loop wakes at once for what arrives.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import select
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from mavswarm.vehicle.bridge import Bridge, BridgeConfig, BridgeError
from mavswarm.vehicle.link import LinkInput, drain
from mavswarm.wire import codec, keys, pb
from mavswarm.wire.channel import Inbox
from mavswarm.wire.mavlink import SigningKeyError, load_signing_key, mav2, mavutil, pymavlink_device

log = logging.getLogger("mavswarm.vehicle")
STATUS_PERIOD_S = 0.5  # [s] VehicleStatus
TICK_S_MAX = 0.25  # [s] the timers sleep until the bridge's next deadline, at most this long


def open_link(url: str, signing_key: Path | None):
    """The pymavlink connection for ``url``; raises BridgeError with one line when it cannot be opened."""
    try:
        device, baud = pymavlink_device(url)
    except ValueError as exc:
        raise BridgeError(str(exc)) from None
    try:
        key = None if signing_key is None else load_signing_key(signing_key)
    except SigningKeyError as exc:
        raise BridgeError(str(exc)) from None
    try:
        conn = mavutil.mavlink_connection(device, baud=baud, source_system=1,
                                          source_component=mav2.MAV_COMP_ID_ONBOARD_COMPUTER, dialect="ardupilotmega")
    except (OSError, ValueError) as exc:
        raise BridgeError(f"--mavlink {url}: cannot open: {exc}") from None
    conn.mav.robust_parsing = True
    if key is not None:
        # sign everything we send, accept nothing unsigned (no allow_unsigned_callback)
        conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None)
    return conn


class LinkReader:
    """Drains the MAVLink link in its own thread through ``read(now)`` (vehicle.link.drain, under the bridge's
    lock) whenever the link is readable; the Zenoh samples of ``inbox`` (a wire.channel.Inbox) are handled in
    the same thread, woken by the same poll; between reads it runs ``timer(now)`` whenever that is due
    (``timer`` returns when it wants to run next, or None), so the bridge's timed work rides on the wake-ups
    the link makes anyway (30 Hz telemetry) instead of waking a thread of its own. ``deadline(now)`` says
    when the timer is due once messages were handled (they move its deadlines: a setpoint streamed puts the
    next forced stream 50 ms later), or None. The link must have a file descriptor (pymavlink's serial, UDP
    and TCP links do).

    The link is parsed with its ``MAVLink`` object directly rather than through ``mavfile.recv_msg``, whose
    per-message bookkeeping (mode strings, parameter tables, timestamps) cost the bridge more CPU than
    everything else it does; the bridge counts sequence gaps itself."""

    def __init__(self, conn, read, timer, inbox, deadline):
        self.conn = conn
        self.read = read
        self.timer = timer
        self.deadline = deadline
        self.inbox = inbox
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._run, name="mavlink-reader", daemon=True)
        self.thread.start()

    def _read(self, now: float) -> None:
        """Everything the link has now."""
        try:
            self.read(now)
        except Exception as exc:  # a serial unplugged, a socket error: the watchdog reports it
            log.debug("link read: %s", exc)
            self.stopped.wait(0.05)

    def _run(self) -> None:
        inbox = self.inbox
        poller = select.poll()
        poller.register(self.conn.fd, select.POLLIN | select.POLLERR | select.POLLHUP)
        poller.register(inbox.fd, select.POLLIN)
        due = -math.inf
        while not self.stopped.is_set():
            now = time.monotonic()
            if now >= due:
                due = self.timer(now) or now + TICK_S_MAX  # None: the timer is stopping
            wait = min(max(due - time.monotonic(), 0.001), TICK_S_MAX)
            try:
                ready = poller.poll(1e3 * wait)
            except OSError:
                self.stopped.wait(0.05)
                continue
            now = time.monotonic()
            for fd, _ in ready:
                if fd == inbox.fd:
                    inbox.drain()
                else:
                    self._read(now)
            if ready:
                due = self.deadline(now) or due

    def stop(self) -> None:
        self.stopped.set()
        self.thread.join(timeout=1.0)


class BridgeNode:
    """The bridge on Zenoh. The link, the agent's setpoints and the world's detections are all handled in
    the link reader's thread, woken by one poll (a thread per subscription measured twice the CPU, a
    shared queue and a main loop that took every item twice that again); the timers (heartbeat,
    streaming, watchdogs, status) run there too when due. A camera source (``--camera``) has its own
    thread; everything runs under one lock. The main thread waits for the end. A BridgeError in any
    thread ends the bridge with one line."""

    def __init__(self, session: zenoh.Session, cfg: BridgeConfig, conn, url: str, ns: str, camera=None):
        """``camera``: a vehicle.camera.CameraConfig for the MAV's own camera (``--camera SOURCE``)."""
        if not cfg.epoch:
            cfg = dataclasses.replace(cfg, epoch=keys.new_epoch())
        self.session, self.cfg, self.conn, self.url, self.ns = session, cfg, conn, url, ns
        self.epoch_token = session.liveliness().declare_token(keys.alive_epoch(ns, cfg.epoch))
        i = cfg.agent_id
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.error: BridgeError | None = None
        self.bridge = Bridge(cfg, conn, time.monotonic())
        self.pub_frames = codec.declare(session, keys.sensors(ns, i), pb.SensorFrame, realtime=True)
        self.pub_status = codec.declare(session, keys.vehicle_status(ns, i), pb.VehicleStatus)
        if conn.fd is None:
            raise BridgeError(f"--mavlink {url}: this kind of link has no file descriptor to wait on")
        # the setpoints and the world's detections are handled in the link reader's thread (see Inbox)
        self.inbox = Inbox(depth=16)
        self.subs = [session.declare_subscriber(keys.setpoint(ns, i), self.inbox.callback(self._guard(self.on_setpoint)))]
        if cfg.camera == "world":
            self.subs.append(session.declare_subscriber(keys.camera_detections(ns, i),
                                                        self.inbox.callback(self._guard(self.on_detections))))
        self.camera = None
        if camera is not None:
            from mavswarm.vehicle.camera import CameraSource

            self.camera = CameraSource(camera, self._guard(lambda nb, t: self.bridge.on_camera(nb, t, time.monotonic())))
            self.camera.start()  # a source that cannot be opened fails here, before the link is read
        self.token = None
        self.cpu0, self.wall0 = time.process_time(), time.monotonic()
        self.flight0: tuple[float, float] | None = None  # (CPU, wall) when the agent first flew
        self.last_status = -math.inf
        self.link = LinkInput(conn)
        self.reader = LinkReader(conn, self._guard(self.on_link), self._guard(self._timers), self.inbox, self._guard(self._deadline))

    def _guard(self, fn):
        """``fn`` under the lock, then the frames it made published; its result, or None when the bridge
        is stopping or ``fn`` raised a BridgeError (which stops it)."""
        def run(*args):
            if self.stop.is_set():
                return None
            try:
                with self.lock:
                    result = fn(*args)
                    for frame in self.bridge.take_frames():
                        self.pub_frames.put(frame)
                    return result
            except BridgeError as exc:
                self.error = self.error or exc
                self.stop.set()
                return None
        return run

    def on_link(self, t_rx: float) -> None:
        drain(self.link, self.bridge, t_rx)

    def on_setpoint(self, sample: zenoh.Sample) -> None:
        i = self.cfg.agent_id
        try:
            sp = codec.decode_sample(pb.Setpoint, sample)
            if sp.agent_id != i:
                raise codec.Malformed(f"setpoint for agent {sp.agent_id} on agent {i}'s key")
        except codec.Malformed as exc:
            self.bridge.counters.setpoints_rejected += 1
            log.warning("vehicle %d: dropped a setpoint: %s", i, exc)
            return
        self.bridge.on_setpoint(sp, time.monotonic())

    def on_detections(self, sample: zenoh.Sample) -> None:
        try:
            det = codec.decode_sample(pb.CameraDetections, sample)
        except codec.Malformed as exc:
            log.warning("vehicle %d: dropped camera detections: %s", self.cfg.agent_id, exc)
            return
        if det.agent_id == self.cfg.agent_id:
            self.bridge.on_detections(det, time.monotonic())

    def tick(self, now: float) -> None:
        b = self.bridge
        if self.cfg.camera == "none" and b.frame_due():
            b.emit_frame(None, now)
        b.poll(now)
        if self.token is None and b.phase != "connecting":
            self.token = self.session.liveliness().declare_token(keys.alive_vehicle(self.ns, self.cfg.agent_id))
            self.cpu0, self.wall0 = time.process_time(), now  # the bridge's CPU is counted from the first heartbeat on
        if self.flight0 is None and b.phase == "flying":
            self.flight0 = (time.process_time(), now)  # and from the hand-over on: the steady 30 Hz work alone

    def status(self, now: float) -> pb.VehicleStatus:
        st = self.bridge.status(now)
        cpu = time.process_time()
        st.cpu_s, st.connected_s = cpu - self.cpu0, now - self.wall0
        if self.flight0 is not None:
            st.flight_cpu_s, st.flight_s = cpu - self.flight0[0], now - self.flight0[1]
        return st

    def _timers(self, now: float) -> float:
        """The timed work (in the link reader's thread, guarded); returns when it is due next."""
        self.tick(now)
        if now - self.last_status >= STATUS_PERIOD_S:
            self.pub_status.put(self.status(now))
            self.last_status = now
        return self._deadline(now)

    def _deadline(self, now: float) -> float:
        return min(self.bridge.next_deadline(now), self.last_status + STATUS_PERIOD_S, now + TICK_S_MAX)

    def run(self) -> None:
        """Until a signal, an error or the end: the work happens in the link reader's thread (and a camera's)."""
        while not self.stop.wait(0.5):
            pass

    def close(self) -> pb.VehicleStatus:
        """Stop every thread's work, tell a vehicle being flown to hold, publish the final status."""
        self.stop.set()
        self.reader.stop()
        for sub in self.subs:
            sub.undeclare()
        self.inbox.close()
        if self.camera is not None:
            self.camera.stop()
        with self.lock:
            try:
                self.bridge.stop(time.monotonic())
            except BridgeError:
                pass
            st = self.status(time.monotonic())
            self.pub_status.put(st)
        if self.token is not None:
            self.token.undeclare()
        self.epoch_token.undeclare()
        return st


def main(conf: zenoh.Config, cfg: BridgeConfig, url: str, ns: str, signing_key: Path | None, camera=None) -> int:
    from mavswarm.vehicle.camera import CameraError, open_capture

    if camera is not None:
        try:  # before anything else is opened: a camera that cannot be read is the first thing to say
            open_capture(camera.source).release()
        except CameraError as exc:
            print(f"mavswarm vehicle: error: vehicle {cfg.agent_id}: {exc}", file=sys.stderr)
            return 2
    try:
        conn = open_link(url, signing_key)
    except BridgeError as exc:
        print(f"mavswarm vehicle: error: vehicle {cfg.agent_id}: {exc}", file=sys.stderr)
        return 2
    code = 0
    with zenoh.open(conf) as session:
        try:
            node = BridgeNode(session, cfg, conn, url, ns, camera)
        except (CameraError, BridgeError) as exc:
            print(f"mavswarm vehicle: error: vehicle {cfg.agent_id}: {exc}", file=sys.stderr)
            conn.close()
            return 2
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: node.stop.set())
        log.info("vehicle %d: waiting for a heartbeat on %s", cfg.agent_id, url)
        node.run()
        for sig in (signal.SIGINT, signal.SIGTERM):  # a second signal must not interrupt the cleanup
            signal.signal(sig, signal.SIG_IGN)
        st = node.close()
        if node.error is not None:
            extra = ""
            # with a key, pymavlink turns every unsigned or wrongly signed message into BAD_DATA
            rejected = node.bridge.counters.malformed if conn.mav.signing.secret_key is not None else 0
            if rejected and not st.system_id:
                extra = f"; {rejected} unsigned or wrongly signed messages refused: the autopilot must sign with the same key"
            print(f"mavswarm vehicle: error: {node.error}{extra}", file=sys.stderr)
            code = 2
        c = node.bridge.counters
        print(f"vehicle {cfg.agent_id}: phase {st.phase}, mode {st.autopilot_mode or '-'}; MAVLink in {c.rx}, out {c.tx}, "
              f"malformed {c.malformed}, other systems {c.foreign}, lost {st.mavlink_dropped}; frames {c.frames}, "
              f"setpoints sent {c.setpoints_sent}, rejected {c.setpoints_rejected}, holds {c.holds}; frame age p50 "
              f"{st.frame_age_p50_ms:.2f} ms, p99 {st.frame_age_p99_ms:.2f} ms, unpaired {c.unpaired}; "
              f"cpu {st.cpu_s:.2f} s in {st.connected_s:.1f} s (in flight {st.flight_cpu_s:.2f} s in {st.flight_s:.1f} s)",
              file=sys.stderr)
    conn.close()
    return code
