"""The rules stay stable with a real camera pipeline's latency: setpoints that reach the vehicle one or two
frames (33-66 ms) after the image they answer, as in realtime mode and on every real MAV.

With F_ind scaled to n_ref = 6 neighbours, a single frame of delay made exp4's swarm oscillate at the
setpoint limit (median |a| = a_max = 3.5 m/s^2 after it had settled, against 0.5 without delay); n_ref = 3
keeps it settled (docs/rules.md)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mavswarm.agent.core import SensorInput
from mavswarm.agent.node import make_agent
from mavswarm.scenario import load
from mavswarm.world.sim import WorldSim


def settled_accel(delay_frames: int, n_ref: float | None = None, seconds: float = 9.0) -> tuple[float, float]:
    """Median |setpoint| after 6 s and the closest pair distance, exp4 in-process, setpoints applied
    ``delay_frames`` frames late."""
    sc = load("exp4")
    # the agents do not know of this delay (no lead): plain lockstep's timing, delayed here
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, pipeline=False))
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


def test_the_lead_predicts_the_relative_positions_by_hand():
    """``kernel.act`` with ``lead_s``: the rules act on every relative position carried on by its relative velocity for
    lead_s (neighbours, obstacles, the target), the velocities as measured; the view it returns is as measured."""
    from mavswarm.agent import kernel, rules

    prm = rules.Rules.of(rules.RuleParams())
    one = np.ones(1, bool)
    nx = np.array([[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]])  # L = (1, 0, 0), dL = (0, 1, 0): the MAV at rest at the origin
    ox = np.array([[-2.0, 0.0, 0.0, 1.0, 0.0, 0.0]])  # L_oi = (2, 0, 0) (obstacle -> MAV), dL_oi = (-1, 0, 0)
    tx = np.array([[5.0, 0.0, 0.0, -1.0, 0.0, 0.0]])  # L_ig = (5, 0, 0), dL_ig = (-1, 0, 0)
    ids, hits, radius = np.array([1]), np.array([5]), np.array([0.5])
    own, H = np.zeros(3), np.array([1.0, 0.0, 0.0])
    for target in (tx, np.zeros((0, 6))):
        rows, _, _, _, L, dL, _, _ = kernel.act(nx, one, ids, hits, np.zeros(1), ox, one, ids, hits, radius, target, own,
                                                own, 0.1, True, H, prm)
        has = target.shape[0] == 1
        by_hand = rules.swarm_force(np.array([[1.0, 0.1, 0.0]]), np.array([[0.0, 1.0, 0.0]]), has,
                                    np.array([4.9, 0.0, 0.0]) if has else own, np.array([-1.0, 0.0, 0.0]) if has else own,
                                    np.array([[1.9, 0.0, 0.0]]), np.array([[-1.0, 0.0, 0.0]]), radius, True, H, own, prm)
        assert np.allclose(rows, by_hand, rtol=1e-12, atol=1e-12) and np.abs(rows[:4]).max() > 0
        assert L.tolist() == [[1.0, 0.0, 0.0]] and dL.tolist() == [[0.0, 1.0, 0.0]]  # the view as measured
        unled = kernel.act(nx, one, ids, hits, np.zeros(1), ox, one, ids, hits, radius, target, own, own, 0.0, True, H,
                           prm)[0]
        assert not np.allclose(unled, rows)  # the lead changes what the rules see


def test_pipelined_lockstep_keeps_sim2s_margins_with_the_lead():
    """Pipelined lockstep acts on every setpoint a frame late. Without the agents' lead, sim2 (seed 6) had a
    collision (closest pair 0.341 m, the seed the pipelined sweep lost); leading by the frame, the agents
    keep plain lockstep's margin (0.490 m; 0.489 m in plain lockstep for this seed). Keeping clear of close
    neighbours ([rules] keep_clear, the default since) saves it by itself too (0.488 m without the lead):
    the collision is shown with it off."""
    from mavswarm.agent.node import make_agent
    from mavswarm.deploy.harness import fly

    sc = load("sim2").with_overrides(seed=6)
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, pipeline=True))
    led = fly(sc)
    assert led.pair_contacts == 0 and led.obstacle_contacts == 0 and led.min_pair_m > 0.45 and led.components == 1

    def without_lead(s):
        agent = make_agent(s)
        agent.lead_s = 0.0
        return agent

    unguarded = dataclasses.replace(sc, rules=dataclasses.replace(sc.rules, keep_clear=False))
    late = fly(unguarded, without_lead)
    assert late.pair_contacts > 0 and late.min_pair_m < 0.4
    guarded = fly(sc, without_lead)
    assert guarded.pair_contacts == 0 and guarded.min_pair_m > 0.45


def test_the_worlds_latency_quantiles_in_fixed_memory_match_the_exact_ones():
    """world.node.LatencyHistogram against numpy's percentiles of the same 200 000 latencies (log-normal
    around 5 ms, some over a second): within 1 %; its memory does not grow with the count."""
    from mavswarm.world.node import LatencyHistogram

    rng = np.random.default_rng(11)
    lat = np.concatenate([rng.lognormal(np.log(5e-3), 0.6, 199_000), rng.uniform(1.0, 3.0, 1000)])
    h = LatencyHistogram()
    size = h.counts.nbytes
    for x in lat:
        h.add(float(x))
    for q in (0.5, 0.9, 0.99, 0.999):
        assert h.quantile(q) == pytest.approx(np.quantile(lat, q), rel=0.01), q
    assert h.count == len(lat) and h.counts.nbytes == size
    h.add(1e-9)
    h.add(1e3)
    assert h.counts[0] == 1 and h.counts[-1] == 1
