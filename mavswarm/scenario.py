"""Scenarios: versioned TOML files, validated into frozen dataclasses with errors that name the field.

A scenario holds everything a run needs: the swarm's start, target, obstacles, the rule constants, the
sensor, vehicle and autopilot parameters, and how metrics are computed. Built-in scenarios live in
``mavswarm/scenarios/*.toml``; any other path is read as a user's file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from mavswarm.env import Obstacles
from mavswarm.fields import build, check_version, coerce, spec
from mavswarm.params import AutopilotParams, RuleParams, SensorParams, TrackerParams, VehicleParams

SCENARIO_VERSION = 1
BUILTIN = ("sim1", "sim2", "exp3", "exp4", "exp3-fast", "crossing")


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the file, the field and what is allowed."""


@dataclass(frozen=True)
class RunConfig:
    duration_s: float = spec(60.0, gt=0)  # [s] sim time
    seed: int = spec(0, ge=0)
    sensor_rate_hz: float = spec(30.0, gt=0)  # camera frame rate = agent rate = lockstep tick rate
    physics_substeps: int = spec(17, gt=0)  # physics steps per sensor frame (510 Hz at 30 Hz)
    scene_rate_hz: float = spec(10.0, gt=0)  # scene and tf publication rate
    # lockstep: the agents answer frame k while the world integrates with their answers to frame k-1 (one
    # frame of camera-to-actuator latency, as a real camera pipeline and realtime mode have, which the agents
    # lead their rules by); overlaps the world's serial part of each tick with the agents' work, and stays
    # deterministic. Off by measurement (docs/results.md, "Pipelined lockstep"): every built-in scenario keeps its
    # bars over 10 seeds, but sim1's layout scaled to 50 MAVs touches (0.399 m; plain lockstep 0.487)
    pipeline: bool = False


@dataclass(frozen=True)
class SwarmConfig:
    agents: int = spec(27, gt=0)
    spacing_m: float = spec(0.5, gt=0)  # [m] grid spacing of the start block
    center: tuple[float, float, float] = (0.0, 0.0, 3.0)  # [m] world ENU
    yaw_offset_deg: float = spec(180.0, ge=0)  # local frames' yaw offsets are drawn uniformly in +-this


@dataclass(frozen=True)
class TargetConfig:
    position: tuple[float, float, float] = (20.0, 0.0, 3.0)  # [m]


@dataclass(frozen=True)
class ObstacleConfig:
    center: tuple[float, float, float] = (10.0, 0.0, 3.0)  # [m] at t = 0
    radius: float = spec(1.0, gt=0)  # [m]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m/s]


@dataclass(frozen=True)
class MetricsConfig:
    settled_window_s: tuple[float, float] = (4.0, 8.0)  # window whose mean closest-neighbour distance is "settled"
    equilibrium_band: float = spec(0.10, gt=0)  # +-10 %
    equilibrium_hold_s: float = spec(2.0, gt=0)
    goal_radius_m: float = spec(1.5, gt=0)


@dataclass(frozen=True)
class MavlinkConfig:
    """The simulated fleet as MAVLink autopilots (``mavswarm world --mavlink``) and its vehicle bridges."""

    takeoff_altitude_m: float = spec(3.0, gt=0)  # [m] above the take-off point, where bridges hand over to the agents
    ground_spacing_m: float = spec(1.0, gt=0)  # [m] the vehicles stand on a square grid on the ground at this spacing
    origin_lat_deg: float = 47.397742  # world origin on the globe (HOME_POSITION); PX4 SITL's default
    origin_lon_deg: float = 8.545594
    origin_alt_m: float = 488.0  # [m] AMSL of the ground
    # fault injection: the simulated autopilots of these vehicles fail a pre-arm check (arming is refused)
    prearm_failures: tuple[int, ...] = ()


COMPRESSIONS = ("zstd", "lz4", "none")  # a recording's chunk compressions (MCAP's own: every reader knows them)


@dataclass(frozen=True)
class RecordConfig:
    """What ``mavswarm run`` records of image mode's cameras (everything else is always recorded in full)."""

    # one image in this many of each camera's (by its sequence number; 1: every image, 0: none). Every
    # image of sim1 is 5.7 GB a simulated minute; one in 10 is a view at 3 Hz for Foxglove and the report.
    # `mavswarm replay` of a recording into a fresh agent reproduces its setpoints only with 1.
    camera_every: int = spec(10, ge=0)
    # a kept image that flew raw (``[sensors] image_format = "raw"``, through shared memory) is recorded as
    # JPEG of this quality unless every image is (camera_every = 1: what the agents saw, bit for bit); 0: raw
    camera_jpeg: int = spec(75, ge=0, le=100)
    # the MCAP chunks' compression: zstd (smaller files), lz4 (a fraction of zstd's CPU: the recorder's own
    # 2-13 % less, files 7-28 % larger), or none
    compression: str = spec("zstd", choices=COMPRESSIONS)


@dataclass(frozen=True)
class Scenario:
    version: int
    name: str
    description: str = ""
    run: RunConfig = field(default_factory=RunConfig)
    swarm: SwarmConfig = field(default_factory=SwarmConfig)
    target: TargetConfig | None = None
    obstacles: tuple[ObstacleConfig, ...] = ()
    rules: RuleParams = field(default_factory=RuleParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    autopilot: AutopilotParams = field(default_factory=AutopilotParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    source: str = ""  # the TOML text it was read from
    sensors_given: frozenset[str] = frozenset()  # the [sensors] fields the file set (the rest are defaults)

    @property
    def dt(self) -> float:
        """[s] sensor frame period."""
        return 1.0 / self.run.sensor_rate_hz

    @property
    def n_ticks(self) -> int:
        return int(round(self.run.duration_s * self.run.sensor_rate_hz))

    def start_positions(self) -> np.ndarray:
        """(N, 3) start block: the first N points of a centred cubic grid (DESIGN.md section 10)."""
        n = self.swarm.agents
        side = max(1, math.ceil(round(n ** (1.0 / 3.0), 9)))
        idx = np.array([(i, j, k) for k in range(side) for j in range(side) for i in range(side)][:n], float)
        idx -= idx.mean(axis=0)
        return np.asarray(self.swarm.center) + self.swarm.spacing_m * idx

    def ground_positions(self) -> np.ndarray:
        """(N, 3) take-off points of the MAVLink fleet: a square grid on the ground (z = 0) around the
        swarm's centre, ``[mavlink].ground_spacing_m`` apart, filled row by row."""
        n = self.swarm.agents
        side = max(1, math.ceil(round(math.sqrt(n), 9)))
        idx = np.array([(i, j) for j in range(side) for i in range(side)][:n], float)
        idx -= idx.mean(axis=0)
        xy = np.asarray(self.swarm.center[:2]) + self.mavlink.ground_spacing_m * idx
        return np.column_stack([xy, np.zeros(n)])

    def home_pose(self, i: int) -> tuple[np.ndarray, float]:
        """MAVLink fleet: vehicle ``i``'s local frame in the world, (origin [m], yaw [rad])."""
        return self.ground_positions()[i], float(self.yaw_offsets()[i])

    def yaw_offsets(self) -> np.ndarray:
        """(N,) [rad] each MAV's local-frame yaw in the world, drawn from the seed."""
        rng = np.random.default_rng([self.run.seed, 1])
        lim = math.radians(self.swarm.yaw_offset_deg)
        return rng.uniform(-lim, lim, self.swarm.agents)

    def obstacle_set(self) -> Obstacles:
        if not self.obstacles:
            return Obstacles.none()
        return Obstacles(
            c0=np.array([o.center for o in self.obstacles], float),
            vel=np.array([o.velocity for o in self.obstacles], float),
            radius=np.array([o.radius for o in self.obstacles], float),
        )

    def changed(self, settings: dict[str, Any]) -> Scenario:
        """This scenario with ``{"section.field": value}`` set, validated as a scenario file is (a wrong name
        or value raises ScenarioError naming the field and what it allows), e.g.
        ``load("exp4").changed({"swarm.agents": 5, "rules.Lr": 2.5})``."""
        parsed = []
        for name, v in settings.items():
            section, dot, fld = name.partition(".")
            if not (dot and section and fld):
                raise ScenarioError(f"{name!r}: give a setting as 'section.field', e.g. 'rules.Lr'")
            parsed.append((section, fld, v))
        return with_settings(self, parsed, "changed()")

    def with_overrides(self, *, agents: int | None = None, duration_s: float | None = None, seed: int | None = None,
                       sensors: str | None = None) -> Scenario:
        run, swarm, sens = self.run, self.swarm, self.sensors
        if sensors is not None:
            if sensors not in ("detections", "images"):
                raise ScenarioError(f"--sensors {sensors}: must be one of detections, images")
            sens = dataclasses.replace(sens, mode=sensors)
        if agents is not None:
            if agents < 1:
                raise ScenarioError(f"--agents {agents}: must be an integer >= 1")
            swarm = dataclasses.replace(swarm, agents=agents)
        if duration_s is not None:
            if not (duration_s > 0 and math.isfinite(duration_s)):
                raise ScenarioError(f"--duration {duration_s}: must be a number of seconds > 0")
            run = dataclasses.replace(run, duration_s=duration_s)
        if seed is not None:
            if seed < 0:
                raise ScenarioError(f"--seed {seed}: must be an integer >= 0")
            run = dataclasses.replace(run, seed=seed)
        return _image_rig(dataclasses.replace(self, run=run, swarm=swarm, sensors=sens))  # a no-op unless images


# The rig image mode flies unless the scenario sets its own: six cameras of 120 deg (not 90) at 640 px. Six
# 90 deg cameras meet edge to edge, so a neighbour nearer than ~1 m towards a corner of the cube is cut by
# the border in every camera, and the detector rejects cut patterns: in exp4 two MAVs drifted together there
# unseen and touched (measured). With 120 deg a pattern is whole in some camera down to ~0.45 m in any
# direction; 640 px keeps f = 185 px (a 0.2 m pattern spans 14 px at 2.6 m).
IMAGE_FOV_DEG = 120.0
IMAGE_PX = 640


def _image_rig(sc: Scenario) -> Scenario:
    if sc.sensors.mode != "images":
        return sc
    changes = {k: v for k, v in (("fov_deg", IMAGE_FOV_DEG), ("image_px", IMAGE_PX)) if k not in sc.sensors_given}
    return dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, **changes)) if changes else sc


# ---- loading and validation (each field declares what it accepts: mavswarm.fields) ---------------------

_SECTIONS: dict[str, type] = {
    "run": RunConfig, "swarm": SwarmConfig, "target": TargetConfig, "rules": RuleParams,
    "sensors": SensorParams, "vehicle": VehicleParams, "autopilot": AutopilotParams,
    "tracker": TrackerParams, "metrics": MetricsConfig, "mavlink": MavlinkConfig, "record": RecordConfig,
}
_TOP = {"version", "name", "description", "obstacles", *_SECTIONS}

def _section(cls: type, table: Any, where: str) -> Any:
    return build(cls, table, where, ScenarioError)


def parse(text: str, origin: str) -> Scenario:
    """Parse and validate TOML ``text``; ``origin`` names the file in errors. Each field is validated where it is
    declared (mavswarm.fields); what relates several fields is checked here."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{origin}: not valid TOML: {exc}") from None
    for key in data:
        if key not in _TOP:
            raise ScenarioError(f"{origin}: unknown field {key!r}; allowed: {', '.join(sorted(_TOP))}")
    check_version(data, origin, SCENARIO_VERSION, ScenarioError)
    if not isinstance(data.get("name"), str) or not data["name"]:
        raise ScenarioError(f"{origin}: field 'name' must be a non-empty string")
    kwargs: dict[str, Any] = {
        "version": SCENARIO_VERSION, "name": data["name"],
        "description": coerce(data.get("description", ""), str, f"{origin}: description", ScenarioError),
    }
    for section, cls in _SECTIONS.items():
        if section in data:
            kwargs[section] = _section(cls, data[section], f"{origin}: [{section}]")
    obstacles = data.get("obstacles", [])
    if not isinstance(obstacles, list):
        raise ScenarioError(f"{origin}: [[obstacles]] must be an array of tables")
    kwargs["obstacles"] = tuple(_section(ObstacleConfig, o, f"{origin}: [[obstacles]][{k}]") for k, o in enumerate(obstacles))
    sc = _image_rig(Scenario(**kwargs, source=text, sensors_given=frozenset(data.get("sensors", {}))))
    physics_hz = sc.run.sensor_rate_hz * sc.run.physics_substeps
    if physics_hz < 500:
        raise ScenarioError(
            f"{origin}: [run]: physics at {physics_hz:g} Hz (sensor_rate_hz x physics_substeps); must be >= 500 Hz"
        )
    w = sc.metrics.settled_window_s
    if not w[0] < w[1]:
        raise ScenarioError(f"{origin}: [metrics].settled_window_s: expected [start, end] with start < end, got {list(w)}")
    se = sc.sensors
    if se.body_side <= se.pattern_diameter:
        raise ScenarioError(f"{origin}: [sensors].body_side: must exceed pattern_diameter ({se.pattern_diameter} m) "
                            f"so the panel leaves white around the ring, got {se.body_side}")
    return sc


def dumps(data: dict[str, Any]) -> str:
    """TOML text for ``data`` as ``tomllib`` reads it back (scalars first, then tables, then arrays of tables)."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v, ensure_ascii=False)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        raise TypeError(f"cannot write {v!r} as TOML")

    lines = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict)
             and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {value(vv)}" for kk, vv in v.items()]
    for k, v in data.items():
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                lines += ["", f"[[{k}]]"] + [f"{kk} = {value(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


def parse_setting(text: str) -> tuple[str, str, Any]:
    """``section.field=VALUE`` (VALUE a TOML value, or a bare word taken as a string) -> (section, field, value);
    raises ScenarioError naming what is wrong."""
    key, sep, raw = text.partition("=")
    section, dot, name = key.strip().partition(".")
    if not sep or not dot or not section or not name or not raw.strip():
        raise ScenarioError(f"--set {text!r}: expected SECTION.FIELD=VALUE, e.g. rules.Lr=2.0")
    if section not in _SECTIONS:
        raise ScenarioError(f"--set {text!r}: unknown section {section!r}; allowed: {', '.join(_SECTIONS)}")
    try:
        v = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        v = raw.strip()  # a bare word: images, filterpy, ...
    return section, name, v


def with_settings(sc: Scenario, settings: list[tuple[str, str, Any]], origin: str = "--set") -> Scenario:
    """``sc`` with ``[section].field = value`` for each setting, validated as a scenario file would be (the
    text it was read from is rewritten, so the result's ``source`` is a file that flies the same)."""
    if not settings:
        return sc
    data = tomllib.loads(sc.source) if sc.source else {"version": SCENARIO_VERSION, "name": sc.name}
    for section, name, v in settings:
        table = data.setdefault(section, {})
        if not isinstance(table, dict):
            raise ScenarioError(f"{origin}: [{section}] is not a table in {sc.name}")
        table[name] = v
    return parse(dumps(data), f"{sc.name} with {origin}")


def load(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a user's TOML file by path."""
    if name_or_path in BUILTIN:
        text = resources.files("mavswarm").joinpath("scenarios", f"{name_or_path}.toml").read_text()
        return parse(text, f"{name_or_path}.toml")
    path = Path(name_or_path)
    if not path.is_file():
        raise ScenarioError(
            f"unknown scenario {name_or_path!r}: give a built-in name ({', '.join(BUILTIN)}) or the path of a TOML file"
        )
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read: {exc}") from None
    return parse(text, str(path))
