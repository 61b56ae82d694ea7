from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ClockMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CLOCK_MODE_UNSPECIFIED: _ClassVar[ClockMode]
    CLOCK_MODE_LOCKSTEP: _ClassVar[ClockMode]
    CLOCK_MODE_REALTIME: _ClassVar[ClockMode]
    CLOCK_MODE_REPLAY: _ClassVar[ClockMode]

class SetpointFrame(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SETPOINT_FRAME_UNSPECIFIED: _ClassVar[SetpointFrame]
    SETPOINT_FRAME_LOCAL: _ClassVar[SetpointFrame]

class EventKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    EVENT_KIND_UNSPECIFIED: _ClassVar[EventKind]
    EVENT_KIND_RUN_STARTED: _ClassVar[EventKind]
    EVENT_KIND_RUN_FINISHED: _ClassVar[EventKind]
    EVENT_KIND_AGENT_JOINED: _ClassVar[EventKind]
    EVENT_KIND_AGENT_LEFT: _ClassVar[EventKind]
    EVENT_KIND_COLLISION: _ClassVar[EventKind]
    EVENT_KIND_OBSTACLE_COLLISION: _ClassVar[EventKind]
    EVENT_KIND_FAILSAFE_ENTERED: _ClassVar[EventKind]
    EVENT_KIND_FAILSAFE_EXITED: _ClassVar[EventKind]
    EVENT_KIND_MALFORMED_INPUT: _ClassVar[EventKind]
    EVENT_KIND_AUTOPILOT: _ClassVar[EventKind]
CLOCK_MODE_UNSPECIFIED: ClockMode
CLOCK_MODE_LOCKSTEP: ClockMode
CLOCK_MODE_REALTIME: ClockMode
CLOCK_MODE_REPLAY: ClockMode
SETPOINT_FRAME_UNSPECIFIED: SetpointFrame
SETPOINT_FRAME_LOCAL: SetpointFrame
EVENT_KIND_UNSPECIFIED: EventKind
EVENT_KIND_RUN_STARTED: EventKind
EVENT_KIND_RUN_FINISHED: EventKind
EVENT_KIND_AGENT_JOINED: EventKind
EVENT_KIND_AGENT_LEFT: EventKind
EVENT_KIND_COLLISION: EventKind
EVENT_KIND_OBSTACLE_COLLISION: EventKind
EVENT_KIND_FAILSAFE_ENTERED: EventKind
EVENT_KIND_FAILSAFE_EXITED: EventKind
EVENT_KIND_MALFORMED_INPUT: EventKind
EVENT_KIND_AUTOPILOT: EventKind

class Header(_message.Message):
    __slots__ = ("stamp_ns", "seq", "frame_id")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    seq: int
    frame_id: str
    def __init__(self, stamp_ns: _Optional[int] = ..., seq: _Optional[int] = ..., frame_id: _Optional[str] = ...) -> None: ...

class Vector3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("x", "y", "z", "w")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    w: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ..., w: _Optional[float] = ...) -> None: ...

class Clock(_message.Message):
    __slots__ = ("header", "tick", "mode", "rtf", "duration_s", "collisions", "rx_malformed", "agents_alive", "slipped_s")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    RTF_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    COLLISIONS_FIELD_NUMBER: _ClassVar[int]
    RX_MALFORMED_FIELD_NUMBER: _ClassVar[int]
    AGENTS_ALIVE_FIELD_NUMBER: _ClassVar[int]
    SLIPPED_S_FIELD_NUMBER: _ClassVar[int]
    header: Header
    tick: int
    mode: ClockMode
    rtf: float
    duration_s: float
    collisions: int
    rx_malformed: int
    agents_alive: int
    slipped_s: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., tick: _Optional[int] = ..., mode: _Optional[_Union[ClockMode, str]] = ..., rtf: _Optional[float] = ..., duration_s: _Optional[float] = ..., collisions: _Optional[int] = ..., rx_malformed: _Optional[int] = ..., agents_alive: _Optional[int] = ..., slipped_s: _Optional[float] = ...) -> None: ...

class TargetDetection(_message.Message):
    __slots__ = ("p_body",)
    P_BODY_FIELD_NUMBER: _ClassVar[int]
    p_body: Vector3
    def __init__(self, p_body: _Optional[_Union[Vector3, _Mapping]] = ...) -> None: ...

class SensorFrame(_message.Message):
    __slots__ = ("header", "agent_id", "tick", "q_local_body", "omega_body", "v_local", "has_target", "target", "neighbours_p_body", "obstacles_center_body", "obstacles_radius", "clock", "epoch")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    Q_LOCAL_BODY_FIELD_NUMBER: _ClassVar[int]
    OMEGA_BODY_FIELD_NUMBER: _ClassVar[int]
    V_LOCAL_FIELD_NUMBER: _ClassVar[int]
    HAS_TARGET_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    NEIGHBOURS_P_BODY_FIELD_NUMBER: _ClassVar[int]
    OBSTACLES_CENTER_BODY_FIELD_NUMBER: _ClassVar[int]
    OBSTACLES_RADIUS_FIELD_NUMBER: _ClassVar[int]
    CLOCK_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    header: Header
    agent_id: int
    tick: int
    q_local_body: Quaternion
    omega_body: Vector3
    v_local: Vector3
    has_target: bool
    target: TargetDetection
    neighbours_p_body: _containers.RepeatedScalarFieldContainer[float]
    obstacles_center_body: _containers.RepeatedScalarFieldContainer[float]
    obstacles_radius: _containers.RepeatedScalarFieldContainer[float]
    clock: ClockMode
    epoch: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., agent_id: _Optional[int] = ..., tick: _Optional[int] = ..., q_local_body: _Optional[_Union[Quaternion, _Mapping]] = ..., omega_body: _Optional[_Union[Vector3, _Mapping]] = ..., v_local: _Optional[_Union[Vector3, _Mapping]] = ..., has_target: _Optional[bool] = ..., target: _Optional[_Union[TargetDetection, _Mapping]] = ..., neighbours_p_body: _Optional[_Iterable[float]] = ..., obstacles_center_body: _Optional[_Iterable[float]] = ..., obstacles_radius: _Optional[_Iterable[float]] = ..., clock: _Optional[_Union[ClockMode, str]] = ..., epoch: _Optional[int] = ...) -> None: ...

class Setpoint(_message.Message):
    __slots__ = ("header", "agent_id", "tick", "frame", "accel", "has_yaw", "yaw")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    ACCEL_FIELD_NUMBER: _ClassVar[int]
    HAS_YAW_FIELD_NUMBER: _ClassVar[int]
    YAW_FIELD_NUMBER: _ClassVar[int]
    header: Header
    agent_id: int
    tick: int
    frame: SetpointFrame
    accel: Vector3
    has_yaw: bool
    yaw: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., agent_id: _Optional[int] = ..., tick: _Optional[int] = ..., frame: _Optional[_Union[SetpointFrame, str]] = ..., accel: _Optional[_Union[Vector3, _Mapping]] = ..., has_yaw: _Optional[bool] = ..., yaw: _Optional[float] = ...) -> None: ...

class Track(_message.Message):
    __slots__ = ("id", "p_rel_local", "v_rel_local", "hits")
    ID_FIELD_NUMBER: _ClassVar[int]
    P_REL_LOCAL_FIELD_NUMBER: _ClassVar[int]
    V_REL_LOCAL_FIELD_NUMBER: _ClassVar[int]
    HITS_FIELD_NUMBER: _ClassVar[int]
    id: int
    p_rel_local: Vector3
    v_rel_local: Vector3
    hits: int
    def __init__(self, id: _Optional[int] = ..., p_rel_local: _Optional[_Union[Vector3, _Mapping]] = ..., v_rel_local: _Optional[_Union[Vector3, _Mapping]] = ..., hits: _Optional[int] = ...) -> None: ...

class AgentStatus(_message.Message):
    __slots__ = ("header", "agent_id", "tick", "tracks", "f_ind", "f_goal", "f_obs", "f_swarm", "accel_cmd", "step_time_us", "rx_frames", "rx_malformed", "rx_duplicates", "tentative_tracks", "rx_bad_images", "patterns_p_body", "missing_images", "rx_stale", "track_ids", "track_hits", "tracks_p_rel_local", "tracks_v_rel_local")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    TRACKS_FIELD_NUMBER: _ClassVar[int]
    F_IND_FIELD_NUMBER: _ClassVar[int]
    F_GOAL_FIELD_NUMBER: _ClassVar[int]
    F_OBS_FIELD_NUMBER: _ClassVar[int]
    F_SWARM_FIELD_NUMBER: _ClassVar[int]
    ACCEL_CMD_FIELD_NUMBER: _ClassVar[int]
    STEP_TIME_US_FIELD_NUMBER: _ClassVar[int]
    RX_FRAMES_FIELD_NUMBER: _ClassVar[int]
    RX_MALFORMED_FIELD_NUMBER: _ClassVar[int]
    RX_DUPLICATES_FIELD_NUMBER: _ClassVar[int]
    TENTATIVE_TRACKS_FIELD_NUMBER: _ClassVar[int]
    RX_BAD_IMAGES_FIELD_NUMBER: _ClassVar[int]
    PATTERNS_P_BODY_FIELD_NUMBER: _ClassVar[int]
    MISSING_IMAGES_FIELD_NUMBER: _ClassVar[int]
    RX_STALE_FIELD_NUMBER: _ClassVar[int]
    TRACK_IDS_FIELD_NUMBER: _ClassVar[int]
    TRACK_HITS_FIELD_NUMBER: _ClassVar[int]
    TRACKS_P_REL_LOCAL_FIELD_NUMBER: _ClassVar[int]
    TRACKS_V_REL_LOCAL_FIELD_NUMBER: _ClassVar[int]
    header: Header
    agent_id: int
    tick: int
    tracks: _containers.RepeatedCompositeFieldContainer[Track]
    f_ind: Vector3
    f_goal: Vector3
    f_obs: Vector3
    f_swarm: Vector3
    accel_cmd: Vector3
    step_time_us: float
    rx_frames: int
    rx_malformed: int
    rx_duplicates: int
    tentative_tracks: int
    rx_bad_images: int
    patterns_p_body: _containers.RepeatedScalarFieldContainer[float]
    missing_images: int
    rx_stale: int
    track_ids: _containers.RepeatedScalarFieldContainer[int]
    track_hits: _containers.RepeatedScalarFieldContainer[int]
    tracks_p_rel_local: _containers.RepeatedScalarFieldContainer[float]
    tracks_v_rel_local: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., agent_id: _Optional[int] = ..., tick: _Optional[int] = ..., tracks: _Optional[_Iterable[_Union[Track, _Mapping]]] = ..., f_ind: _Optional[_Union[Vector3, _Mapping]] = ..., f_goal: _Optional[_Union[Vector3, _Mapping]] = ..., f_obs: _Optional[_Union[Vector3, _Mapping]] = ..., f_swarm: _Optional[_Union[Vector3, _Mapping]] = ..., accel_cmd: _Optional[_Union[Vector3, _Mapping]] = ..., step_time_us: _Optional[float] = ..., rx_frames: _Optional[int] = ..., rx_malformed: _Optional[int] = ..., rx_duplicates: _Optional[int] = ..., tentative_tracks: _Optional[int] = ..., rx_bad_images: _Optional[int] = ..., patterns_p_body: _Optional[_Iterable[float]] = ..., missing_images: _Optional[int] = ..., rx_stale: _Optional[int] = ..., track_ids: _Optional[_Iterable[int]] = ..., track_hits: _Optional[_Iterable[int]] = ..., tracks_p_rel_local: _Optional[_Iterable[float]] = ..., tracks_v_rel_local: _Optional[_Iterable[float]] = ...) -> None: ...

class WorldEvent(_message.Message):
    __slots__ = ("header", "kind", "agents", "obstacle", "distance_m", "detail", "local_origin_world", "local_yaw_world")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    AGENTS_FIELD_NUMBER: _ClassVar[int]
    OBSTACLE_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    LOCAL_ORIGIN_WORLD_FIELD_NUMBER: _ClassVar[int]
    LOCAL_YAW_WORLD_FIELD_NUMBER: _ClassVar[int]
    header: Header
    kind: EventKind
    agents: _containers.RepeatedScalarFieldContainer[int]
    obstacle: int
    distance_m: float
    detail: str
    local_origin_world: Vector3
    local_yaw_world: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., kind: _Optional[_Union[EventKind, str]] = ..., agents: _Optional[_Iterable[int]] = ..., obstacle: _Optional[int] = ..., distance_m: _Optional[float] = ..., detail: _Optional[str] = ..., local_origin_world: _Optional[_Union[Vector3, _Mapping]] = ..., local_yaw_world: _Optional[float] = ...) -> None: ...

class CameraDetections(_message.Message):
    __slots__ = ("header", "agent_id", "frame", "neighbours_p_body", "obstacles_center_body", "obstacles_radius")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    NEIGHBOURS_P_BODY_FIELD_NUMBER: _ClassVar[int]
    OBSTACLES_CENTER_BODY_FIELD_NUMBER: _ClassVar[int]
    OBSTACLES_RADIUS_FIELD_NUMBER: _ClassVar[int]
    header: Header
    agent_id: int
    frame: int
    neighbours_p_body: _containers.RepeatedScalarFieldContainer[float]
    obstacles_center_body: _containers.RepeatedScalarFieldContainer[float]
    obstacles_radius: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., agent_id: _Optional[int] = ..., frame: _Optional[int] = ..., neighbours_p_body: _Optional[_Iterable[float]] = ..., obstacles_center_body: _Optional[_Iterable[float]] = ..., obstacles_radius: _Optional[_Iterable[float]] = ...) -> None: ...

class VehicleStatus(_message.Message):
    __slots__ = ("header", "agent_id", "system_id", "flavour", "phase", "autopilot_mode", "armed", "link_ok", "mavlink_rx", "mavlink_tx", "mavlink_dropped", "mavlink_malformed", "mavlink_foreign", "frames_published", "setpoints_sent", "setpoints_rejected", "frame_age_p50_ms", "frame_age_p99_ms", "detail", "frames_unpaired", "cpu_s", "connected_s", "holds", "flight_cpu_s", "flight_s", "failsafes", "peer")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    SYSTEM_ID_FIELD_NUMBER: _ClassVar[int]
    FLAVOUR_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    AUTOPILOT_MODE_FIELD_NUMBER: _ClassVar[int]
    ARMED_FIELD_NUMBER: _ClassVar[int]
    LINK_OK_FIELD_NUMBER: _ClassVar[int]
    MAVLINK_RX_FIELD_NUMBER: _ClassVar[int]
    MAVLINK_TX_FIELD_NUMBER: _ClassVar[int]
    MAVLINK_DROPPED_FIELD_NUMBER: _ClassVar[int]
    MAVLINK_MALFORMED_FIELD_NUMBER: _ClassVar[int]
    MAVLINK_FOREIGN_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PUBLISHED_FIELD_NUMBER: _ClassVar[int]
    SETPOINTS_SENT_FIELD_NUMBER: _ClassVar[int]
    SETPOINTS_REJECTED_FIELD_NUMBER: _ClassVar[int]
    FRAME_AGE_P50_MS_FIELD_NUMBER: _ClassVar[int]
    FRAME_AGE_P99_MS_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    FRAMES_UNPAIRED_FIELD_NUMBER: _ClassVar[int]
    CPU_S_FIELD_NUMBER: _ClassVar[int]
    CONNECTED_S_FIELD_NUMBER: _ClassVar[int]
    HOLDS_FIELD_NUMBER: _ClassVar[int]
    FLIGHT_CPU_S_FIELD_NUMBER: _ClassVar[int]
    FLIGHT_S_FIELD_NUMBER: _ClassVar[int]
    FAILSAFES_FIELD_NUMBER: _ClassVar[int]
    PEER_FIELD_NUMBER: _ClassVar[int]
    header: Header
    agent_id: int
    system_id: int
    flavour: str
    phase: str
    autopilot_mode: str
    armed: bool
    link_ok: bool
    mavlink_rx: int
    mavlink_tx: int
    mavlink_dropped: int
    mavlink_malformed: int
    mavlink_foreign: int
    frames_published: int
    setpoints_sent: int
    setpoints_rejected: int
    frame_age_p50_ms: float
    frame_age_p99_ms: float
    detail: str
    frames_unpaired: int
    cpu_s: float
    connected_s: float
    holds: int
    flight_cpu_s: float
    flight_s: float
    failsafes: int
    peer: str
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., agent_id: _Optional[int] = ..., system_id: _Optional[int] = ..., flavour: _Optional[str] = ..., phase: _Optional[str] = ..., autopilot_mode: _Optional[str] = ..., armed: _Optional[bool] = ..., link_ok: _Optional[bool] = ..., mavlink_rx: _Optional[int] = ..., mavlink_tx: _Optional[int] = ..., mavlink_dropped: _Optional[int] = ..., mavlink_malformed: _Optional[int] = ..., mavlink_foreign: _Optional[int] = ..., frames_published: _Optional[int] = ..., setpoints_sent: _Optional[int] = ..., setpoints_rejected: _Optional[int] = ..., frame_age_p50_ms: _Optional[float] = ..., frame_age_p99_ms: _Optional[float] = ..., detail: _Optional[str] = ..., frames_unpaired: _Optional[int] = ..., cpu_s: _Optional[float] = ..., connected_s: _Optional[float] = ..., holds: _Optional[int] = ..., flight_cpu_s: _Optional[float] = ..., flight_s: _Optional[float] = ..., failsafes: _Optional[int] = ..., peer: _Optional[str] = ...) -> None: ...
