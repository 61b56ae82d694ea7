"""A scenario flown in one process, without Zenoh: the world's simulation and every agent's core stepped in
lockstep (tests and benchmarks that need many short flights; ``mavswarm run`` is the real thing, one
process per MAV). The agents see exactly what the world would publish (``WorldSim.sense``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from mavswarm.agent.core import SensorInput, SwarmAgent
from mavswarm.agent.node import make_agent
from mavswarm.scenario import Scenario
from mavswarm.world.sim import AgentSensors, WorldSim


def sensor_input(s: AgentSensors) -> SensorInput:
    """What an agent's core takes of a vehicle's sensor data, as its node decodes it from the world's frame."""
    return SensorInput(s.stamp_ns * 1e-9, s.tick, s.q_local_body, s.v_local, s.neighbours_body, s.obstacles_body,
                       s.obstacle_radius, s.target_body)


@dataclass(frozen=True)
class Flight:
    pair_contacts: int  # MAV pairs that came closer than twice the collision radius
    obstacle_contacts: int  # MAVs that touched an obstacle
    min_pair_m: float
    min_clearance_m: float  # [m] closest any MAV's surface came to an obstacle's (collision radius off)
    components: int  # of the sensing graph at the end


def fly(sc: Scenario, make: Callable[[Scenario], SwarmAgent] = make_agent,
        killed: dict[int, tuple[float, float | None]] | None = None) -> Flight:
    """Fly ``sc`` for its duration (detections mode), each agent made by ``make``. ``killed``: agent -> (sim
    time [s] from which it answers no more, as when its process dies — its vehicle holds position after the
    autopilot's setpoint timeout —, and when a new agent takes its place with nothing of the old one's state,
    or None)."""
    killed = killed or {}
    w = WorldSim(sc)
    agents = [make(sc) for _ in range(w.n)]
    min_pair, min_clear = np.inf, np.inf
    pair_contacts = obstacle_contacts = 0
    r = w.vp.collision_radius
    previous: dict[int, np.ndarray] = {}  # the answers to the previous frame
    for _ in range(sc.n_ticks):
        answers = {}
        for s in w.sense():
            if s.agent_id in killed:
                t_kill, t_back = killed[s.agent_id]
                if w.t >= t_kill and (t_back is None or w.t < t_back):
                    agents[s.agent_id] = None
                    continue
                if agents[s.agent_id] is None:
                    agents[s.agent_id] = make(sc)  # restarted: a fresh process
            out = agents[s.agent_id].step(sensor_input(s))
            answers[s.agent_id] = out.accel
        # plain: the answers act in the integration that follows their own frame; pipelined: a frame later
        for i, a in (previous if sc.run.pipeline else answers).items():
            w.set_setpoint(i, a)
        previous = answers
        _, _, contacts = w.advance()
        pair_contacts += sum(1 for c in contacts if c.kind == "pair")
        obstacle_contacts += sum(1 for c in contacts if c.kind == "obstacle")
        x = w.vs.x
        if w.n > 1:
            min_pair = min(min_pair, float(cKDTree(x).query(x, k=2)[0][:, 1].min()))
        if len(w.obstacles):
            min_clear = min(min_clear, float((w.obstacles.clearance(x, w.t) - r).min()))
    pairs = cKDTree(w.vs.x).query_pairs(sc.sensors.max_range, output_type="ndarray")
    adj = np.zeros((w.n, w.n), bool)
    adj[pairs[:, 0], pairs[:, 1]] = True
    return Flight(pair_contacts, obstacle_contacts, min_pair, min_clear, int(connected_components(adj, directed=False)[0]))
