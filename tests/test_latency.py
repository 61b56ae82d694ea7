"""The rules stay stable with a real camera pipeline's latency: setpoints that reach the vehicle one or two
frames (33-66 ms) after the image they answer, as in realtime mode and on every real MAV.

With F_ind scaled to n_ref = 6 neighbours, a single frame of delay made exp4's swarm oscillate at the
setpoint limit (median |a| = a_max = 3.5 m/s^2 after it had settled, against 0.5 without delay); n_ref = 3
keeps it settled (docs/rules.md)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.core import SensorInput
from agent.node import make_agent
from mavswarm.scenario import load
from world.sim import WorldSim


def settled_accel(delay_frames: int, n_ref: float | None = None, seconds: float = 9.0) -> tuple[float, float]:
    """Median |setpoint| after 6 s and the closest pair distance, exp4 in-process, setpoints applied
    ``delay_frames`` frames late."""
    sc = load("exp4")
    if n_ref is not None:
        sc = dataclasses.replace(sc, rules=dataclasses.replace(sc.rules, n_ref=n_ref))
    w = WorldSim(sc)
    agents = [make_agent(sc) for _ in range(w.n)]
    late: list[dict[int, np.ndarray]] = []
    acc, dmin = [], np.inf
    for _ in range(int(seconds * 30)):
        late.append({s.agent_id: agents[s.agent_id].step(SensorInput(
            s.stamp_ns * 1e-9, s.tick, s.q_local_body, s.v_local, s.neighbours_body, s.obstacles_body,
            s.obstacle_radius, s.target_body)).accel for s in w.sense()})
        if len(late) > delay_frames:
            for i, a in late.pop(0).items():
                w.set_setpoint(i, a)
                if w.t > 6.0:
                    acc.append(float(np.linalg.norm(a)))
        w.advance()
        d = np.linalg.norm(w.vs.x[:, None] - w.vs.x[None], axis=2)
        dmin = min(dmin, float(d[np.triu_indices(w.n, 1)].min()))
    return float(np.median(acc)), dmin


@pytest.mark.parametrize("delay", [1, 2])
def test_the_swarm_stays_settled_with_camera_to_actuator_latency(delay):
    a, dmin = settled_accel(delay)
    assert a < 1.0, f"median |a| = {a:.2f} m/s^2 with {delay} frame(s) of delay: the swarm oscillates"
    assert dmin > 0.4  # never in contact


def test_the_former_crowd_scaling_oscillates_with_one_frame_of_latency():
    """What the default guards against: n_ref = 6 saturates (the test above would fail with it)."""
    a, _ = settled_accel(1, n_ref=6.0)
    assert a > 3.0
