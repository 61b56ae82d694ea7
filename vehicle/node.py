"""``mavswarm vehicle``: the vehicle bridge process, one per MAV (on its companion computer).

Takes the world's place for agent i (DESIGN.md section 8): publishes ``<ns>/agent/<i>/sensors`` and takes
``<ns>/agent/<i>/setpoint``, with a pymavlink link to the autopilot on the other side. The link is drained
by a thread of its own; Zenoh samples arrive through pump threads; both feed one queue that the main loop
works through, so nothing blocks in a callback and the loop wakes at once for what arrives.
"""

from __future__ import annotations

import logging
import math
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from vehicle.bridge import Bridge, BridgeConfig, BridgeError
from vehicle.mavlink import SigningKeyError, load_signing_key, mav2, mavutil, pymavlink_device
from wire import codec, keys, pb
from wire.channel import Pump, ring

log = logging.getLogger("mavswarm.vehicle")
STATUS_PERIOD_S = 0.5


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
    """Drains the MAVLink link in its own thread into the main loop's queue as ("mav", [msg, ...], t_rx).

    It parses with the link's ``MAVLink`` object directly rather than through ``mavfile.recv_msg``, whose
    per-message bookkeeping (mode strings, parameter tables, timestamps) cost the bridge more CPU than
    everything else it does; the bridge counts sequence gaps itself."""

    def __init__(self, conn, into: queue.SimpleQueue):
        self.conn = conn
        self.into = into
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._run, name="mavlink-reader", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        conn = self.conn
        while not self.stopped.is_set():
            try:
                data = conn.recv(4096)  # a datagram (UDP), or what a serial port or TCP stream has
                msgs = conn.mav.parse_buffer(data) if data else None
            except Exception as exc:  # noqa: BLE001 - a serial unplugged, a socket error: the watchdog reports it
                log.debug("link read: %s", exc)
                self.stopped.wait(0.05)
                continue
            if msgs:
                self.into.put(("mav", msgs, time.monotonic()))
            elif not data:
                try:
                    conn.select(0.2)
                except (OSError, ValueError):
                    self.stopped.wait(0.05)

    def stop(self) -> None:
        self.stopped.set()
        self.thread.join(timeout=1.0)


def main(conf: zenoh.Config, cfg: BridgeConfig, url: str, ns: str, signing_key: Path | None) -> int:
    try:
        conn = open_link(url, signing_key)
    except BridgeError as exc:
        print(f"mavswarm vehicle: error: vehicle {cfg.agent_id}: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    i = cfg.agent_id
    code = 0
    with zenoh.open(conf) as session:
        pub_frames = codec.declare(session, keys.sensors(ns, i), pb.SensorFrame, realtime=True)
        pub_status = codec.declare(session, keys.vehicle_status(ns, i), pb.VehicleStatus)
        Pump(session.declare_subscriber(keys.setpoint(ns, i), ring(16)), "sp", into=inbox)
        if cfg.camera == "world":
            Pump(session.declare_subscriber(keys.camera_detections(ns, i), ring(16)), "det", into=inbox)
        reader = LinkReader(conn, inbox)
        bridge = Bridge(cfg, conn, time.monotonic())
        token = None
        last_status = -math.inf
        cpu0, wall0 = time.process_time(), time.monotonic()
        log.info("vehicle %d: waiting for a heartbeat on %s", i, url)
        try:
            while not stop.is_set():
                try:
                    item = inbox.get(timeout=0.02)
                except queue.Empty:
                    item = None
                now = time.monotonic()
                if item is not None:
                    tag = item[0]
                    if tag == "mav":
                        for msg in item[1]:
                            bridge.on_mavlink(msg, item[2])
                    elif tag == "sp":
                        try:
                            sp = codec.decode_sample(pb.Setpoint, item[1])
                            if sp.agent_id != i:
                                raise codec.Malformed(f"setpoint for agent {sp.agent_id} on agent {i}'s key")
                        except codec.Malformed as exc:
                            bridge.counters.setpoints_rejected += 1
                            log.warning("vehicle %d: dropped a setpoint: %s", i, exc)
                        else:
                            bridge.on_setpoint(sp, now)
                    elif tag == "det":
                        try:
                            det = codec.decode_sample(pb.CameraDetections, item[1])
                        except codec.Malformed as exc:
                            log.warning("vehicle %d: dropped camera detections: %s", i, exc)
                            det = None
                        if det is not None and det.agent_id == i:
                            bridge.on_detections(det, time.monotonic())
                if cfg.camera == "none" and bridge.frame_due():
                    bridge.emit_frame(None, now)
                for frame in bridge.take_frames():
                    pub_frames.put(frame)
                bridge.poll(now)
                if token is None and bridge.phase != "connecting":
                    token = session.liveliness().declare_token(keys.alive_vehicle(ns, i))
                    cpu0, wall0 = time.process_time(), now  # the bridge's CPU is counted from the first heartbeat on
                if now - last_status >= STATUS_PERIOD_S:
                    st = bridge.status(now)
                    st.cpu_s, st.connected_s = time.process_time() - cpu0, now - wall0
                    pub_status.put(st)
                    last_status = now
        except BridgeError as exc:
            extra = ""
            rejected = conn.mav.signing.reject_count if conn.mav.signing.secret_key is not None else 0
            if rejected and bridge.phase == "connecting":
                extra = f"; {rejected} unsigned or wrongly signed messages refused: the autopilot must sign with the same key"
            print(f"mavswarm vehicle: error: {exc}{extra}", file=sys.stderr)
            code = 2
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):  # a second signal must not interrupt the cleanup
                signal.signal(sig, signal.SIG_IGN)
            try:
                bridge.stop(time.monotonic())
            except BridgeError:
                pass
            st = bridge.status(time.monotonic())
            st.cpu_s, st.connected_s = time.process_time() - cpu0, time.monotonic() - wall0
            pub_status.put(st)
            reader.stop()
            if token is not None:
                token.undeclare()
        c = bridge.counters
        print(f"vehicle {i}: phase {st.phase}, mode {st.autopilot_mode or '-'}; MAVLink in {c.rx}, out {c.tx}, "
              f"malformed {c.malformed}, other systems {c.foreign}, lost {st.mavlink_dropped}; frames {c.frames}, "
              f"setpoints sent {c.setpoints_sent}, rejected {c.setpoints_rejected}; frame age p50 "
              f"{st.frame_age_p50_ms:.2f} ms, p99 {st.frame_age_p99_ms:.2f} ms, unpaired {c.unpaired}; "
              f"cpu {st.cpu_s:.2f} s", file=sys.stderr)
    conn.close()
    return code
