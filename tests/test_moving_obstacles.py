"""Obstacles faster than the swarm (issue: moving obstacles): the relative obstacle rule, flown in one process
(deploy.harness: the world's simulation and every agent's core in lockstep, as `mavswarm run` flies them)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mavswarm.deploy.harness import fly
from mavswarm.scenario import ObstacleConfig, load


def crossing_case(rng: np.random.Generator, hovering: bool):
    """A sphere of radius 0.3-1.5 m at 0.5-1.5 m/s from any direction (up to +-17 deg out of the horizontal),
    aimed within 1 m of the swarm's centre when it gets there: through a hovering swarm (exp4) or across one
    flying to its target (exp3, met 3-6 s after the start). It starts at least 2.5 m clear of the swarm (a
    sphere that starts on top of it is no test of avoidance)."""
    base = load("exp4" if hovering else "exp3")
    while True:
        sc = _case(rng, base, hovering)
        o = sc.obstacles[0]
        if np.linalg.norm(sc.start_positions() - np.array(o.center), axis=1).min() - o.radius >= 2.5:
            return sc


def _case(rng: np.random.Generator, base, hovering: bool):
    speed, radius = rng.uniform(0.5, 1.5), rng.uniform(0.3, 1.5)
    az, el = rng.uniform(0.0, 2.0 * math.pi), rng.uniform(-0.3, 0.3)
    d = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
    meet = np.array(base.swarm.center) + (0.0 if hovering else np.array([8.0, 0.0, 0.0]))
    off = rng.uniform(-1.0, 1.0, 3)
    off -= (off @ d) * d
    t_meet = 6.0 if hovering else rng.uniform(3.0, 6.0)
    start = meet + off - d * speed * t_meet
    duration = min(t_meet + (2.0 * radius + 4.0) / speed + 2.0, 30.0)
    obstacle = ObstacleConfig(center=tuple(start), radius=radius, velocity=tuple(d * speed))
    return dataclasses.replace(base, obstacles=(obstacle,)).with_overrides(duration_s=duration)


@pytest.mark.parametrize("hovering", [True, False], ids=["through a hovering swarm", "across a flying swarm"])
def test_no_mav_touches_a_moving_obstacle(hovering):
    rng = np.random.default_rng(11 if hovering else 12)
    for k in range(8):
        sc = crossing_case(rng, hovering)
        f = fly(sc)
        o = sc.obstacles[0]
        what = f"case {k}: r {o.radius:.2f} m at {np.linalg.norm(o.velocity):.2f} m/s"
        assert f.obstacle_contacts == 0 and f.min_clearance_m > 0.0, what
        assert f.pair_contacts == 0 and f.components == 1, what


@pytest.mark.parametrize("name", ["exp3-fast", "crossing"])
def test_the_built_in_fast_obstacles_are_avoided_and_the_papers_rule_is_not_enough(name):
    sc = load(name)
    assert sc.rules.obstacle_rule == "relative"
    f = fly(sc)
    assert f.obstacle_contacts == 0 and f.pair_contacts == 0 and f.components == 1 and f.min_clearance_m > 0.5
    plain = dataclasses.replace(sc, run=dataclasses.replace(sc.run, pipeline=False))
    paper = fly(dataclasses.replace(plain, rules=dataclasses.replace(sc.rules, obstacle_rule="paper")))
    # what the relative rule is for: with the paper's, exp3-fast's sphere hits three MAVs, crossing's one
    # (pipelined lockstep, crossing's passes close to one: a fraction of the relative rule's margin)
    assert paper.obstacle_contacts > 0
    piped = dataclasses.replace(sc, run=dataclasses.replace(sc.run, pipeline=True))
    paper_piped = fly(dataclasses.replace(piped, rules=dataclasses.replace(sc.rules, obstacle_rule="paper")))
    assert paper_piped.obstacle_contacts > 0 or paper_piped.min_clearance_m < 0.5 * f.min_clearance_m


def test_static_obstacles_keep_their_margins():
    """sim2 (two static spheres and a third): the relative rule flies it collision-free, clear of them."""
    f = fly(load("sim2").with_overrides(duration_s=30.0))
    assert f.obstacle_contacts == 0 and f.pair_contacts == 0 and f.min_clearance_m > 0.5
