"""``mavswarm view``: the swarm live in Foxglove.

A process of its own that subscribes as the recorder does — every key under ``<ns>/**`` and every liveliness
token, with its own Zenoh identity in a secured deployment — and serves each key as a channel of a Foxglove
WebSocket server (``foxglove-sdk``): the bytes as they came, with the protobuf schema the recording embeds
(``recorder.mcap_writer.schema_data``), so the channels are a recording's and the layout of docs/foxglove
works live as it does on a file: the world's truth as ``foxglove.SceneUpdate`` and ``/tf`` frames, each
statuses, events, camera images. Each agent's confirmed tracks go out as well on ``<ns>/live/agent/<i>/tracks``
(``foxglove.SceneUpdate``: a sphere where the agent believes each neighbour is, in its own frame
``mav<i>/local``, which the world's ``/tf`` places), to be seen against the truth. With the run's scenario it
also serves ``<ns>/live/metrics``: the run's metrics as the recorder's observer computes them from the truth,
as JSON, twice a second.

A slow viewer never slows the run: Zenoh hands samples to a ring on the Rust side (the oldest are dropped
when the viewer lags, never the swarm's publishers held up), and the server keeps at most ``BACKLOG``
messages per client (a slow client loses its oldest, the others are not held up either).
"""

from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import dataclass, field

import foxglove
import zenoh

from mavswarm.console import say
from mavswarm.recorder.mcap_writer import LIVELINESS_SCHEMA, message_encoding, schema_data
from mavswarm.scenario import Scenario
from mavswarm.wire import codec, keys, pb, tracks, viz
from mavswarm.wire.channel import drain, observing, ring

BACKLOG = 1024  # messages buffered per client before its oldest are dropped
METRICS_S = 0.5  # [s] between two metrics messages
IDLE_S = 0.002  # [s] the loop sleeps when Zenoh had nothing
ALIVE = b'{"alive": true}', b'{"alive": false}'
STATUS = pb.AgentStatus.DESCRIPTOR.full_name
SCENE = "foxglove.SceneUpdate"
TRACK_DIAMETER = 0.25  # [m] a track's sphere


@dataclass
class LiveView:
    """Zenoh samples -> Foxglove channels, one per key, made when a key is first seen."""

    ns: str
    context: foxglove.Context
    scenario: Scenario | None = None
    channels: dict[str, foxglove.Channel] = field(default_factory=dict)
    forwarded: int = 0
    malformed: int = 0
    observer: object | None = None

    def __post_init__(self) -> None:
        self._decoded: tuple | None = None  # the status the observer has just decoded, and its tracks
        if self.scenario is not None:
            from mavswarm.recorder.observer import RunObserver

            self.observer = RunObserver(self.scenario, self.ns, on_status=self._took)
        self.metrics = foxglove.Channel(f"{self.ns}/live/metrics", message_encoding="json", context=self.context)

    def _took(self, st, tr: tuple) -> None:
        self._decoded = (st, tr)

    def channel(self, key: str, schema: str) -> foxglove.Channel:
        ch = self.channels.get(key)
        if ch is None:
            found = schema_data(schema)
            fx = foxglove.Schema(name=schema, encoding=found[0], data=found[1]) if found else None
            ch = self.channels[key] = foxglove.Channel(key, schema=fx, message_encoding=message_encoding(schema) or "unknown",
                                                       context=self.context)
        return ch

    def sample(self, key: str, payload: bytes, schema: str, t_ns: int) -> None:
        self.channel(key, schema).log(payload, log_time=t_ns)
        self.forwarded += 1
        self._decoded = None
        if self.observer is not None:
            self.observer.feed(key, payload, schema)
        if schema == STATUS:
            self._tracks(key, payload, t_ns)

    def _tracks(self, key: str, payload: bytes, t_ns: int) -> None:
        """The agent's confirmed tracks as spheres, for a client subscribed to them: the status decoded once (by
        the observer, where the view computes metrics); one that does not parse is counted, not drawn."""
        i = keys.agent_id_from_key(key, self.ns)
        if i is None:
            return
        ch = self.channel(f"{self.ns}/live/agent/{i}/tracks", SCENE)
        if not ch.has_sinks():  # nobody subscribed: drawing them was 45 % of the view's CPU (sim1, 27 agents)
            return
        if self._decoded is not None:
            st, tr = self._decoded
        else:
            try:
                st = pb.AgentStatus.FromString(payload)
                tr = tracks.of(st)
            except Exception:  # (protobuf's DecodeError and friends, codec.Malformed) counted, not drawn
                self.malformed += 1
                return
        msg = viz.tracks(st.header.stamp_ns, i, tr[2].tolist(), TRACK_DIAMETER)
        ch.log(msg.SerializeToString(), log_time=t_ns)

    def token(self, key: str, alive: bool, t_ns: int) -> None:
        self.channel(key, LIVELINESS_SCHEMA).log(ALIVE[0] if alive else ALIVE[1], log_time=t_ns)

    def publish_metrics(self, wall_s: float, t_ns: int) -> None:
        # from the run's start, or from the first truth a view sees that joined later (or missed the start event)
        if self.observer is not None and (self.observer.started or self.observer.truth_seen):
            m = self.observer.report(wall_s)
            self.metrics.log(json.dumps(m, default=_plain).encode(), log_time=t_ns)


def _plain(x):
    """numpy scalars and arrays, sets, as JSON takes them."""
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, (set, frozenset)):
        return sorted(x)
    return str(x)


def main(conf: zenoh.Config, ns: str, host: str, port: int, scenario: Scenario | None = None,
         ready: threading.Event | None = None) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    context = foxglove.Context()
    # the channels known from the start exist before a client can connect: foxglove-sdk 0.30 can advertise a
    # channel made while a client connects and then refuse that client's subscription to it ("unknown channel";
    # one channel in about six connections when a channel is made every 3 ms). The metrics channel was made
    # after the server started, behind the observer's set-up, and a client connecting then never got metrics.
    view = LiveView(ns, context, scenario)
    try:
        server = foxglove.start_server(name=f"mavswarm {ns}", host=host, port=port, context=context,
                                       message_backlog_size=BACKLOG)
    except Exception as exc:  # (foxglove-sdk raises its own error types: a port in use, an address not here)
        say(f"mavswarm view: error: cannot serve on {host}:{port}: {exc}")
        return 2
    t0 = time.monotonic()
    try:
        with zenoh.open(conf) as session, observing(session, ns, "viewer", ring(1 << 14), ring(4096)) as (sub, live):
            say(f"mavswarm view ready: ws://{host}:{server.port} (namespace {ns}); open it in Foxglove")
            if ready is not None:
                ready.set()
            next_metrics = 0.0
            while not stop.is_set():
                got = False
                for s in drain(live):
                    got = True
                    view.token(str(s.key_expr), s.kind == zenoh.SampleKind.PUT, time.time_ns())
                for s in drain(sub, 4096):
                    got = True
                    view.sample(str(s.key_expr), s.payload.to_bytes(), codec.schema_of(s.encoding), time.time_ns())
                now = time.monotonic()
                if now >= next_metrics:
                    view.publish_metrics(now - t0, time.time_ns())
                    next_metrics = now + METRICS_S
                if not got:
                    time.sleep(IDLE_S)
    finally:
        server.stop()
    say(f"mavswarm view: {view.forwarded} messages forwarded on {len(view.channels)} channels"
        + (f"; {view.malformed} malformed statuses dropped" if view.malformed else ""))
    return 0
