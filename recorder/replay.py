"""``mavswarm replay``: republish a recording over Zenoh with its recorded spacing (the rosbag2 player's
conventions: ``--rate``, ``--start-offset``, ``--loop``, topic filters, ``--clock``).

Each message goes out on its recorded key with its recorded encoding (schema) and its recorded sequence
number and stamp in the attachment, so a subscriber cannot tell a replay from the run. Recorded
liveliness tokens are declared and undeclared again at their recorded times. Topic filters are Zenoh key
expressions (``mavswarm/agent/*/sensors``). Replaying one agent's sensor frames into a fresh ``mavswarm
agent`` (world absent) re-runs its localization open-loop on the recorded data.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from mavswarm.recorder.mcap_writer import LIVELINESS_SCHEMA
from mavswarm.recorder.reading import Recording, recording_paths
from mavswarm.wire import codec, keys, pb


class ReplayError(Exception):
    """A bad flag or file: printed as one line."""


def key_filter(patterns: list[str], flag: str) -> list[zenoh.KeyExpr]:
    out = []
    for p in patterns:
        try:
            out.append(zenoh.KeyExpr(p))
        except Exception as exc:  # zenoh raises its own error type for a malformed key expression
            raise ReplayError(f"{flag} {p!r} is not a Zenoh key expression ({exc})") from None
    return out


@dataclass
class Replayer:
    session: zenoh.Session
    recording: Recording
    rate: float = 1.0
    start_offset_s: float = 0.0
    loop: bool = False
    topics: list[zenoh.KeyExpr] = field(default_factory=list)
    exclude: list[zenoh.KeyExpr] = field(default_factory=list)
    clock_hz: float | None = None
    clock_ns: str = keys.DEFAULT_NAMESPACE
    stop: threading.Event = field(default_factory=threading.Event)
    sent: int = 0
    # the player's time, injectable so a test checks the schedule itself and not the machine's load
    now: Callable[[], float] = time.perf_counter
    sleep: Callable[[float], None] = time.sleep

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ReplayError(f"--rate {self.rate}: must be > 0 (1 = recorded speed)")
        if self.start_offset_s < 0:
            raise ReplayError(f"--start-offset {self.start_offset_s}: must be >= 0 seconds")
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._selected: dict[str, bool] = {}
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._clock = None
        if self.clock_hz is not None:
            self._clock = codec.declare(self.session, keys.replay_clock(self.clock_ns), pb.Clock)

    def selected(self, topic: str) -> bool:
        """Whether ``topic`` passes the filters (decided once per topic)."""
        ok = self._selected.get(topic)
        if ok is None:
            k = zenoh.KeyExpr(topic)
            ok = self._selected[topic] = (not self.topics or any(p.intersects(k) for p in self.topics)) and \
                not any(p.intersects(k) for p in self.exclude)
        return ok

    def _publisher(self, topic: str, schema: str) -> zenoh.Publisher:
        pub = self._pubs.get(topic)
        if pub is None:
            enc = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(schema) if schema else zenoh.Encoding.APPLICATION_OCTET_STREAM
            pub = self._pubs[topic] = self.session.declare_publisher(
                topic, encoding=enc, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        return pub

    def _send(self, schema, channel, message) -> None:
        topic = channel.topic
        if schema is not None and schema.name == LIVELINESS_SCHEMA:
            alive = b"true" in message.data
            if alive and topic not in self._tokens:
                self._tokens[topic] = self.session.liveliness().declare_token(topic)
            elif not alive and topic in self._tokens:
                self._tokens.pop(topic).undeclare()
            return
        name = channel.metadata.get("schema") or (schema.name if schema else "")
        att = codec.pack_seq(message.sequence, message.publish_time) if message.sequence else None
        self._publisher(topic, name).put(message.data, attachment=att)
        self.sent += 1

    def _tick_clock(self, log_ns: int, now: float) -> None:
        if self._clock is None or now < self._next_clock:
            return
        c = pb.Clock(mode=pb.CLOCK_MODE_REPLAY, rtf=self.rate)
        c.header.stamp_ns = log_ns
        c.duration_s = ((self.recording.end_ns or 0) - (self.recording.start_ns or 0)) * 1e-9
        self._clock.put(c)
        self._next_clock = now + 1.0 / self.clock_hz

    def run(self) -> int:
        """Play (and with ``loop`` play again) until done or stopped; returns the messages sent."""
        rec = self.recording
        if rec.start_ns is None:
            return 0
        begin = rec.start_ns + int(self.start_offset_s * 1e9)
        if begin > rec.end_ns:
            raise ReplayError(f"--start-offset {self.start_offset_s}: the recording lasts only "
                              f"{(rec.end_ns - rec.start_ns) * 1e-9:.3f} s")
        while not self.stop.is_set():
            t0 = self.now()
            self._next_clock = t0
            for schema, channel, message in rec.messages(start_ns=begin):
                if self.stop.is_set():
                    break
                if not self.selected(channel.topic):
                    continue
                target = t0 + (message.log_time - begin) * 1e-9 / self.rate
                while True:
                    now = self.now()
                    # the clock says where the playback is: running late it holds at this message's time,
                    # never ahead of what was played (nor past the recording's end)
                    self._tick_clock(min(begin + int((now - t0) * self.rate * 1e9), message.log_time), now)
                    wait = target - now
                    if wait <= 0 or self.stop.is_set():
                        break
                    nxt = wait if self._clock is None else min(wait, max(self._next_clock - now, 0.0))
                    self.sleep(min(nxt, 0.1))
                self._send(schema, channel, message)
            if not self.loop:
                break
        return self.sent

    def close(self) -> None:
        for t in self._tokens.values():
            t.undeclare()
        self._tokens.clear()
        for p in self._pubs.values():
            p.undeclare()
        if self._clock is not None:
            self._clock.undeclare()


def main(conf: zenoh.Config, files: list[Path], *, rate: float, start_offset: float, loop: bool,
         topics: list[str], exclude: list[str], clock_hz: float | None, namespace: str | None) -> int:
    inc, exc = key_filter(topics, "--topics"), key_filter(exclude, "--exclude-topics")
    paths = [p for f in files for p in recording_paths(f)]
    rec = Recording.open(paths)
    ns = namespace or rec.metadata.get("mavswarm.run", {}).get("namespace", keys.DEFAULT_NAMESPACE)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(conf) as session:
        player = Replayer(session, rec, rate, start_offset, loop, inc, exc, clock_hz, ns, stop)
        token = session.liveliness().declare_token(f"{ns}/alive/replay")
        print(f"mavswarm replay: {', '.join(map(str, paths))}: {rec.message_count} messages, "
              f"{((rec.end_ns or 0) - (rec.start_ns or 0)) * 1e-9:.2f} s, rate {rate}", file=sys.stderr, flush=True)
        try:
            sent = player.run()
        finally:
            player.close()
            token.undeclare()
    print(f"mavswarm replay: sent {sent} messages", flush=True)
    return 0
