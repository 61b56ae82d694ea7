"""The world's simulation core, free of I/O: vehicles, autopilots, environment and sensors.

``WorldSim.sense()`` gives each agent's sensor data for the current tick; ``WorldSim.advance()`` applies
the setpoints received for it and integrates one sensor period. The Zenoh node (world/node.py) and the
in-process harness (tests, benchmarks) both drive it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mavswarm.scenario import Scenario
from mavswarm.world import kernel
from mavswarm.world.autopilot import AutopilotState
from mavswarm.world.sensors import SensorModel
from mavswarm.world.vehicle import G, Mixer, VehicleState, yaw_matrices


@dataclass(frozen=True)
class AgentSensors:
    """One agent's sensor data for one tick (all in its body frame, or its local frame where named)."""

    agent_id: int
    tick: int
    stamp_ns: int
    q_local_body: np.ndarray  # (4,) x, y, z, w
    omega_body: np.ndarray  # (3,)
    v_local: np.ndarray  # (3,)
    neighbours_body: np.ndarray  # (M, 3)
    obstacles_body: np.ndarray  # (K, 3)
    obstacle_radius: np.ndarray  # (K,)
    target_body: np.ndarray | None  # (3,)


@dataclass(frozen=True)
class Contact:
    kind: str  # "pair" or "obstacle"
    a: int
    b: int  # other vehicle or obstacle index
    distance: float  # [m] centre distance (pair) or surface clearance (obstacle)
    t: float


@dataclass
class WorldSim:
    scenario: Scenario
    tick: int = 0
    ground: bool = False  # MAVLink fleet: start disarmed on the ground (z = 0), which holds landed vehicles
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        sc = self.scenario
        self.rng = np.random.default_rng([sc.run.seed, 2])
        self.vp = sc.vehicle
        self.app = sc.autopilot
        self.mixer = Mixer.for_params(self.vp)
        self.sensors = SensorModel(sc.sensors)
        self.images_mode = sc.sensors.mode == "images"
        self.rig = None
        if self.images_mode:
            from mavswarm.world.render import RigRenderer

            self.rig = RigRenderer(sc.sensors, sc.run.seed)
        self.obstacles = sc.obstacle_set()
        self.goal = None if sc.target is None else np.asarray(sc.target.position, float)
        self.n = sc.swarm.agents
        x0 = sc.ground_positions() if self.ground else sc.start_positions()
        # each MAV's local frame: origin at its take-off point, z up, yaw offset unknown to its agent;
        # the vehicle takes off facing its local x axis
        self.local_origin = x0.copy()
        self.local_yaw = sc.yaw_offsets()
        self.R_world_local = yaw_matrices(self.local_yaw)
        self.vs = VehicleState.hover(x0, self.local_yaw, self.vp)
        self.ap = AutopilotState.at(self.vs, self.local_yaw)
        self.armed = np.full(self.n, not self.ground)  # a disarmed vehicle rests where it is, motors off
        if self.ground:
            self.vs.rotor[:] = 0.0
        self.a_cmd_world = np.zeros((self.n, 3))
        self.last_setpoint_t = np.zeros(self.n)  # [s] sim time of each vehicle's newest setpoint
        self.streak_t0 = np.zeros(self.n)  # [s] since when its setpoints have come without a break (inf: broken)
        self.substeps = sc.run.physics_substeps
        self.dt_frame = sc.dt
        self.dt_phys = sc.dt / self.substeps
        self._physics = kernel.Physics.of(self.vp, self.app, G, self.dt_phys)
        self._pair_contacts: set[tuple[int, int]] = set()
        self._obst_contacts: set[tuple[int, int]] = set()
        self.collisions = 0

    @property
    def t(self) -> float:
        return self.tick * self.dt_frame

    @property
    def stamp_ns(self) -> int:
        return int(round(self.tick * self.dt_frame * 1e9))

    def sense(self, active: np.ndarray | None = None) -> list[AgentSensors]:
        """Sensor data of every vehicle at the current tick (``active`` marks whose detections to compute)."""
        vs, t = self.vs, self.t
        if self.images_mode:  # the agents find their neighbours in the images (render())
            det = [np.zeros((0, 3))] * self.n
        else:
            det = self.sensors.detect(vs.x, vs.R, self.obstacles, t, self.rng, active)
        R_local_body = np.swapaxes(self.R_world_local, 1, 2) @ vs.R
        q = Rotation.from_matrix(R_local_body).as_quat()  # (N, 4) x, y, z, w
        v_local = np.einsum("nji,nj->ni", self.R_world_local, vs.v)
        obst = self.sensors.sense_obstacles(vs.x, vs.R, self.obstacles, t, self.rng)
        target = None
        if self.goal is not None:
            target = ((self.goal[None, :] - vs.x)[:, None, :] @ vs.R)[:, 0, :]  # body frame
            target = target + self.scenario.sensors.target_sigma * self.rng.standard_normal(target.shape)
        out = []
        for i in range(self.n):
            if active is not None and not active[i]:
                continue
            tb = None if target is None else target[i]
            out.append(AgentSensors(i, self.tick, self.stamp_ns, q[i], vs.W[i], v_local[i], det[i], obst[i][0], obst[i][1], tb))
        return out

    def render(self, active: np.ndarray | None = None, then=None, into=None) -> dict[int, object]:
        """Image mode: every camera image (mono8) of each vehicle (``active`` marks whose), this tick; with
        ``then`` what ``then(i, shots)`` returns instead (the encoded messages), a shot being an image or, for a
        camera with nothing in view, the index of the rig's background image it shows (``rig.empty``). With
        ``then`` the images are drawn in ``into(i)`` (vehicle i's images to draw in, one a camera), by default
        the rig's own buffers, drawn again for the next vehicle: ``then`` uses them before it returns. The noise of vehicle i's
        images comes from its own generator seeded by (seed, tick, i): who else is rendered changes nothing.
        (Rendering vehicles in threads was measured 2x slower: the per-object numpy work holds the GIL.)"""
        vs, rig = self.vs, self.rig
        tree = cKDTree(vs.x)
        spheres = (self.obstacles.centres(self.t), self.obstacles.radius) if len(self.obstacles) else (np.zeros((0, 3)), np.zeros(0))
        out = {}
        within = tree.query_ball_point(vs.x, rig.draw_range, return_sorted=False)  # each as a query of its own gives it
        for i in range(self.n):
            if active is not None and not active[i]:
                continue
            near = [j for j in within[i] if j != i]
            rng = np.random.default_rng([self.scenario.run.seed, 3, self.tick, i])
            buffers = None if then is None else (into(i) if into is not None else rig.own_buffers())
            shots = rig.images(i, vs.x, vs.R, np.asarray(near, int), spheres, rng, out=buffers)
            out[i] = [rig.image(s) for s in shots] if then is None else then(i, shots)
        return out

    def set_setpoint(self, i: int, accel_local: np.ndarray) -> None:
        """Apply agent ``i``'s acceleration setpoint (its local frame) from now on."""
        if self.t - self.last_setpoint_t[i] > self.app.setpoint_max_age + 1e-9 or not np.isfinite(self.streak_t0[i]):
            self.streak_t0[i] = self.t  # a new run of setpoints begins
        self.a_cmd_world[i] = self.R_world_local[i] @ accel_local
        self.last_setpoint_t[i] = self.t

    def refuse_setpoint(self, i: int) -> None:
        """Agent ``i``'s setpoint came too late to steer by: its run of setpoints is broken (a vehicle holding
        position stays until they come again without a break for ``setpoint_resume_s``)."""
        self.streak_t0[i] = np.inf

    def set_yaw(self, i: int, yaw_local: float) -> None:
        """Vehicle ``i`` turns to ``yaw_local`` [rad] in its local frame."""
        self.ap.yaw_d[i] = self.local_yaw[i] + yaw_local

    def _ground_contact(self, before: VehicleState) -> None:
        """Disarmed vehicles rest as they were; armed ones cannot sink below the ground (z = 0), where they
        stop, and the autopilot's reference does not dig into it."""
        vs, ap = self.vs, self.ap
        rest = ~self.armed
        if rest.any():
            vs.x[rest], vs.R[rest] = before.x[rest], before.R[rest]
            vs.v[rest], vs.W[rest], vs.rotor[rest] = 0.0, 0.0, 0.0
            ap.x_d[rest], ap.v_d[rest] = vs.x[rest], 0.0
        low = vs.x[:, 2] < 0.0
        if low.any():
            vs.x[low, 2] = 0.0
            vs.v[low] = 0.0
        dig = ap.x_d[:, 2] < 0.0
        if dig.any():
            ap.x_d[dig, 2] = 0.0
            ap.v_d[dig, 2] = np.maximum(ap.v_d[dig, 2], 0.0)

    def advance(self) -> tuple[list[int], list[int], list[Contact]]:
        """Integrate one sensor period. Returns (vehicles entering failsafe, leaving it, new contacts)."""
        stale = (self.t - self.last_setpoint_t) > self.app.setpoint_timeout + 1e-9
        # a holding vehicle flies again once its setpoints have come without a break for setpoint_resume_s: a
        # link that delivers now and then would otherwise toggle it between holding and flying on stale data
        steady = (self.t - self.streak_t0) >= self.app.setpoint_resume_s - 1e-9
        hold = stale | (self.ap.failsafe & ~steady)
        entered = np.flatnonzero(hold & ~self.ap.failsafe).tolist()
        exited = np.flatnonzero(~hold & self.ap.failsafe).tolist()
        if entered:
            self.ap.hold[entered] = self.vs.x[entered]
            self.a_cmd_world[entered] = 0.0
        if exited:
            self.ap.x_d[exited] = self.vs.x[exited]
            self.ap.v_d[exited] = self.vs.v[exited]
        self.ap.failsafe = hold
        before = self.vs
        # a fresh vehicle state: views of it handed out before (AgentSensors) keep this tick's values; the
        # autopilot's arrays are handed to no one and are integrated in place
        vs, ap = self.vs, self.ap
        vs = VehicleState(x=vs.x.copy(), v=vs.v.copy(), R=vs.R.copy(), W=vs.W.copy(), rotor=vs.rotor.copy())
        kernel.advance(vs.x, vs.v, vs.R, vs.W, vs.rotor, ap.x_d, ap.v_d, np.ascontiguousarray(ap.yaw_d, float),
                       ap.failsafe, ap.hold, self.a_cmd_world, self.mixer.A, self.mixer.A_inv, self._physics, self.substeps)
        self.vs = vs
        if self.ground:
            self._ground_contact(before)
        self.tick += 1
        return entered, exited, self._contacts()

    def _contacts(self) -> list[Contact]:
        """New contacts at the current state (counted once per contact: a pair must separate to count again)."""
        x, t = self.vs.x, self.t
        r2 = 2.0 * self.vp.collision_radius
        pairs = {(int(a), int(b)) for a, b in cKDTree(x).query_pairs(r2)}
        new = []
        for a, b in sorted(pairs - self._pair_contacts):
            new.append(Contact("pair", a, b, float(np.linalg.norm(x[a] - x[b])), t))
        self._pair_contacts = pairs
        obst = set()
        if len(self.obstacles):
            clear = self.obstacles.clearance(x, t) - self.vp.collision_radius
            for a, k in zip(*np.nonzero(clear < 0.0)):
                obst.add((int(a), int(k)))
            for a, k in sorted(obst - self._obst_contacts):
                new.append(Contact("obstacle", a, k, float(clear[a, k]), t))
        self._obst_contacts = obst
        self.collisions += len(new)
        return new
