"""Lockstep is deterministic: the same scenario and seed give the same truth and metrics."""

import dataclasses
import json

import numpy as np

from mavswarm.agent.node import make_agent
from mavswarm.deploy.launcher import MEASURED_KEYS
from mavswarm.scenario import load
from mavswarm.world.sim import WorldSim
from tests.conftest import fly


def fly_in_process(seed: int, ticks: int = 60) -> np.ndarray:
    sc = load("exp4").with_overrides(agents=5, seed=seed)
    w = WorldSim(sc)
    agents = [make_agent(sc) for _ in range(w.n)]
    from mavswarm.agent.core import SensorInput

    out = []
    for _ in range(ticks):
        for s in w.sense():
            frame = SensorInput(s.stamp_ns * 1e-9, s.tick, s.q_local_body, s.v_local, s.neighbours_body,
                                s.obstacles_body, s.obstacle_radius, s.target_body)
            w.set_setpoint(s.agent_id, agents[s.agent_id].step(frame).accel)
        w.advance()
        out.append(w.vs.x.copy())
    return np.array(out)


def test_same_seed_same_flight_in_process():
    a, b = fly_in_process(3), fly_in_process(3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, fly_in_process(4))


def test_same_seed_same_metrics_over_zenoh(tmp_path):
    """Two lockstep runs of one seed give the same metrics, one with the world and the agents linked directly
    as Zenoh peers (`--transport peers`, the default), one through the router: the transport changes nothing."""
    runs = []
    for k in range(2):
        out = tmp_path / f"r{k}"
        fly(out, f"det{k}{tmp_path.name[-6:]}", "--scenario", "exp4", "--agents", "3", "--duration", "3", "--seed", "7",
            "--transport", ("router", "peers")[k])
        m = json.loads((out / "metrics.json").read_text())
        for timing in ("wall_s", "rtf", "agent_step_us_p50", "agent_step_us_p99", *MEASURED_KEYS):
            m.pop(timing, None)
        runs.append(m)
    diff = {k: (runs[0][k], runs[1].get(k)) for k in runs[0] if runs[0][k] != runs[1].get(k)}
    assert not diff


def test_pipelined_lockstep_is_deterministic_and_one_frame_late(tmp_path):
    """[run] pipeline = true: the world integrates with the answers to the previous frame while the agents
    work on the newest. Still deterministic over Zenoh (two runs, the same metrics), and a different flight
    from plain lockstep (each answer acts a frame sooner)."""
    runs = []
    for k, extra in enumerate((["--set", "run.pipeline=true"], ["--set", "run.pipeline=true"], ["--set", "run.pipeline=false"])):
        out = tmp_path / f"r{k}"
        fly(out, f"pipe{k}{tmp_path.name[-6:]}", "--scenario", "exp4", "--agents", "4", "--duration", "4", "--seed", "3",
            "--no-record", *extra)
        m = json.loads((out / "metrics.json").read_text())
        for timing in ("wall_s", "rtf", "agent_step_us_p50", "agent_step_us_p99", *MEASURED_KEYS):
            m.pop(timing, None)
        runs.append(m)
    assert runs[0] == runs[1]
    assert runs[0]["collisions"] == 0 and runs[0]["localization_samples"] > 0
    assert runs[0]["polarization"] != runs[2]["polarization"]


def test_pipelined_harness_flies_the_same_rule():
    """The in-process harness pipelines the same way: a sphere crossing a hovering swarm is avoided either
    way, and the flights differ (each answer acts one frame later)."""
    from mavswarm.deploy.harness import fly as fly_harness

    base = load("crossing").with_overrides(duration_s=8.0, seed=3)
    base = dataclasses.replace(base, run=dataclasses.replace(base.run, pipeline=False))
    piped = dataclasses.replace(base, run=dataclasses.replace(base.run, pipeline=True))
    a, b = fly_harness(base), fly_harness(piped)
    assert a.pair_contacts == b.pair_contacts == a.obstacle_contacts == b.obstacle_contacts == 0
    assert a.min_clearance_m != b.min_clearance_m
