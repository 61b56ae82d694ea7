"""Turns the run's messages (live from Zenoh, or read back from a recording) into metrics and progress."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mavswarm import __version__
from mavswarm.recorder.mcap_writer import message_class
from mavswarm.recorder.metrics import MetricsAccumulator
from mavswarm.scenario import Scenario
from mavswarm.wire import codec, pb, tracks
from mavswarm.wire.viz import truth_attitudes, truth_positions


def accumulator_for(sc: Scenario) -> MetricsAccumulator:
    m = sc.metrics
    return MetricsAccumulator(
        agents=sc.swarm.agents,
        collision_radius=sc.vehicle.collision_radius,
        sensing_range=sc.sensors.max_range,
        obstacles=sc.obstacle_set(),
        goal=None if sc.target is None else np.asarray(sc.target.position, float),
        settled_window_s=m.settled_window_s,
        band=m.equilibrium_band,
        hold_s=m.equilibrium_hold_s,
        goal_radius_m=m.goal_radius_m,
        body_side=sc.sensors.body_side if sc.sensors.mode == "images" else 0.0,
    )


FLYING_PHASES = ("flying", "holding")  # a bridge still commanding its vehicle in the air


@dataclass
class RunObserver:
    """Feed it (key, payload, schema) of every message; it keeps metrics, progress and the world's events.

    ``types`` resolves a schema name to the class that decodes it: mavswarm's generated classes for a live
    run, classes built from the recording's own schemas for ``mavswarm analyze``.
    """

    scenario: Scenario
    ns: str
    types: Callable[[str], type | None] = message_class
    metrics: MetricsAccumulator = field(init=False)
    clock: object | None = None
    started: bool = False
    finished: bool = False
    truth_seen: int = 0  # truth messages fed: a view that joined after RUN_STARTED still sees a flying run
    events: list = field(default_factory=list)
    malformed: int = 0
    step_us: list[float] = field(default_factory=list)
    agent_malformed: dict[int, int] = field(default_factory=dict)
    agent_bad_images: dict[int, int] = field(default_factory=dict)
    agent_missing_images: dict[int, int] = field(default_factory=dict)
    vehicles: dict[int, object] = field(default_factory=dict)  # newest VehicleStatus of each vehicle bridge
    vehicle_phase: dict[int, str] = field(default_factory=dict)  # each bridge's last phase before "stopped"
    vehicles_flew: set = field(default_factory=set)  # bridges that handed their vehicle to the agent at some time
    on_status: Callable[[object, tuple], None] | None = None  # each decoded AgentStatus and its tracks (wire.tracks.of)

    def __post_init__(self) -> None:
        self.metrics = accumulator_for(self.scenario)

    def _decode(self, name: str, payload: bytes, schema: str | None, check_finite: bool = True):
        cls = self.types(name)
        if cls is None:
            raise codec.Malformed(f"no schema {name}")
        return codec.decode(cls, payload, schema, check_finite=check_finite)

    def feed(self, key: str, payload: bytes, schema: str | None) -> None:  # noqa: C901 - a branch per kind of key, in one pass over the run's messages
        ns = self.ns
        try:
            if key == f"{ns}/world/truth":
                msg = self._decode("foxglove.PosesInFrame", payload, schema, check_finite=False)
                stamp = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
                x = truth_positions(msg)
                if not np.isfinite(x).all():
                    raise codec.Malformed("truth with a non-finite position")
                self.metrics.add_truth(stamp, x)
                self.truth_seen += 1
                if self.metrics.body_side:
                    self.metrics.add_attitudes(stamp, truth_attitudes(msg))
            elif key.startswith(f"{ns}/agent/") and key.endswith("/status"):
                st = self._decode("mavswarm.v1.AgentStatus", payload, schema, check_finite=False)
                tr = tracks.of(st)  # (ids, hits, positions, velocities)
                self.metrics.add_status(st.agent_id, st.header.stamp_ns, tr[2])
                if self.on_status is not None:
                    self.on_status(st, tr)
                self.step_us.append(st.step_time_us)
                self.agent_malformed[st.agent_id] = st.rx_malformed
                self.agent_bad_images[st.agent_id] = st.rx_bad_images
                self.agent_missing_images[st.agent_id] = st.missing_images
                if st.patterns_p_body:
                    pts = np.asarray(st.patterns_p_body, float)
                    if pts.size % 3 or not np.isfinite(pts).all():
                        raise codec.Malformed("status patterns: not finite x, y, z triples")
                    self.metrics.add_patterns(st.agent_id, st.header.stamp_ns, pts.reshape(-1, 3))
            elif key == f"{ns}/world/events":
                ev = self._decode("mavswarm.v1.WorldEvent", payload, schema)
                self.events.append(ev)
                if ev.kind == pb.EVENT_KIND_RUN_STARTED:
                    self.started = True
                elif ev.kind == pb.EVENT_KIND_RUN_FINISHED:
                    self.finished = True
                elif ev.kind == pb.EVENT_KIND_AGENT_JOINED and ev.HasField("local_origin_world") and ev.agents:
                    self.metrics.add_local_frame(ev.agents[0], ev.local_yaw_world)
            elif key.startswith(f"{ns}/vehicle/") and key.endswith("/status"):
                vs = self._decode("mavswarm.v1.VehicleStatus", payload, schema)
                self.vehicles[vs.agent_id] = vs
                if vs.phase != "stopped":  # how the flight stood before the bridge left at the end
                    self.vehicle_phase[vs.agent_id] = vs.phase
                if vs.phase == "flying":
                    self.vehicles_flew.add(vs.agent_id)
            elif key == f"{ns}/world/clock":
                self.clock = self._decode("mavswarm.v1.Clock", payload, schema)
        except codec.Malformed:
            self.malformed += 1

    def count(self, kind: int) -> int:
        return sum(1 for e in self.events if e.kind == kind)

    def report(self, wall_s: float | None) -> dict:
        """metrics.json: the truth metrics plus the run's counters (the same for a live run and a recording)."""
        m = self.metrics.result(wall_s)
        step = np.asarray(self.step_us)
        mode = None
        if self.clock is not None:
            mode = "lockstep" if self.clock.mode == pb.CLOCK_MODE_LOCKSTEP else "realtime"
        m.update({
            "scenario": self.scenario.name,
            "seed": self.scenario.run.seed,
            "mode": mode,
            "world_collision_events": self.count(pb.EVENT_KIND_COLLISION),
            "world_obstacle_collision_events": self.count(pb.EVENT_KIND_OBSTACLE_COLLISION),
            "failsafe_events": self.count(pb.EVENT_KIND_FAILSAFE_ENTERED),
            "agent_left_events": self.count(pb.EVENT_KIND_AGENT_LEFT),
            "agent_step_us_p50": None if not step.size else round(float(np.percentile(step, 50)), 1),
            "agent_step_us_p99": None if not step.size else round(float(np.percentile(step, 99)), 1),
            "mavswarm_version": __version__,
            "world_malformed_setpoints": None if self.clock is None else int(self.clock.rx_malformed),
            # realtime: how much wall time the world fell behind and gave up (0 on a host that kept up)
            "realtime_slipped_s": None if mode != "realtime" else round(self.clock.slipped_s, 3),
            "agent_malformed_frames": int(sum(self.agent_malformed.values())),
        })
        if self.scenario.sensors.mode == "images":
            m.update({"sensors": "images", "agent_bad_images": int(sum(self.agent_bad_images.values())),
                      "agent_missing_images": int(sum(self.agent_missing_images.values())), **self.metrics.detector_result()})
        if self.vehicles:
            m.update(self.vehicle_report())
        return m

    def vehicle_report(self) -> dict:
        """MAVLink mode: the bridges' counters, summed, and each bridge's own (from its last VehicleStatus)."""
        vs = [self.vehicles[i] for i in sorted(self.vehicles)]
        fields = ("mavlink_rx", "mavlink_tx", "mavlink_dropped", "mavlink_malformed", "mavlink_foreign",
                  "frames_published", "frames_unpaired", "setpoints_sent", "setpoints_rejected", "holds",
                  "failsafes")
        out: dict = {f"vehicle_{f}" if not f.startswith("mavlink") else f: int(sum(getattr(v, f) for v in vs)) for f in fields}
        out["vehicle_frame_age_p99_ms"] = round(max(v.frame_age_p99_ms for v in vs), 2)
        # how each flight ended: flying (or holding for a silent agent) when the run ended, or not
        end = {v.agent_id: self.vehicle_phase.get(v.agent_id, v.phase) for v in vs}
        out["vehicles_flying_at_end"] = sum(1 for p in end.values() if p in FLYING_PHASES)
        out["vehicles_never_flew"] = sorted(i for i in end if i not in self.vehicles_flew)
        out["vehicles"] = {str(v.agent_id): {"system_id": v.system_id, "flavour": v.flavour, "phase": v.phase,
                                             "mode": v.autopilot_mode, "detail": v.detail,
                                             "frame_age_p50_ms": round(v.frame_age_p50_ms, 2),
                                             "frame_age_p99_ms": round(v.frame_age_p99_ms, 2),
                                             "cpu_s": round(v.cpu_s, 3), "connected_s": round(v.connected_s, 3),
                                             "flight_cpu_s": round(v.flight_cpu_s, 3), "flight_s": round(v.flight_s, 3), "peer": v.peer,
                                             "phase_at_end": end[v.agent_id], "flew": v.agent_id in self.vehicles_flew,
                                             **{f: int(getattr(v, f)) for f in fields}} for v in vs}
        return out
