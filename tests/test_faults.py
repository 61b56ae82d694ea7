"""Faults a real swarm meets, flown in one process (deploy.harness: the world's simulation and every agent's
core in lockstep, exactly what the processes would see). Multi-process and network faults are in
test_multiprocess.py and test_netns.py."""

from __future__ import annotations

import dataclasses

import pytest

from mavswarm.deploy.harness import fly
from mavswarm.scenario import load

# (scenario, agent killed, at [s], a new agent in its place at [s]); sim1's agent 14 is the block's front
# centre, 5, 23 and 2 front corners and edges, 13 its centre, 0 a rear corner; exp3's a spread of its ten
CASES = [("sim1", 14, 4.0, 9.0), ("sim1", 14, 8.0, 12.0), ("sim1", 14, 12.0, 17.0), ("sim1", 5, 6.0, 11.0),
         ("sim1", 23, 10.0, 16.0), ("sim1", 13, 20.0, 25.0), ("sim1", 0, 3.0, 8.0),
         ("exp3", 0, 5.0, 10.0), ("exp3", 4, 8.0, 12.0), ("exp3", 9, 12.0, 16.0)]


@pytest.mark.parametrize("name, agent, t_kill, t_back", CASES)
def test_a_mav_holding_after_its_agent_died_is_avoided_and_its_new_agent_rejoins(name, agent, t_kill, t_back):
    """The vehicle holds position 0.5 s after its agent's last setpoint; the swarm flying on keeps clear of it
    (no pair closer than twice the collision radius), and the agent started again in its place brings it back
    into the swarm (one component at the end)."""
    f = fly(load(name), killed={agent: (t_kill, t_back)})
    assert f.pair_contacts == 0 and f.obstacle_contacts == 0, f
    assert f.components == 1, f


def test_without_keep_clear_the_swarm_runs_into_the_holding_mav():
    """The cause, measured: without [rules] keep_clear, the MAVs behind sim1's front centre press on into it
    once it holds (goal pull and the cohesion of the swarm beyond it, against a spring whose push falls to
    zero at contact; docs/rules.md)."""
    sc = load("sim1")
    sc = dataclasses.replace(sc, rules=dataclasses.replace(sc.rules, keep_clear=False))
    f = fly(sc, killed={14: (8.0, None)})
    assert f.pair_contacts > 0 and f.min_pair_m < 0.2
