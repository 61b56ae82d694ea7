"""mavswarm from Python (issue 24 item 4): a scenario changed in code flies as the CLI flies it, and the run
comes back as metrics and arrays — the truth, every agent's tracks, the events — without a file parsed by hand."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import mavswarm
from tests.conftest import ROOT, leftover


def test_a_scenario_changed_in_code_is_validated_as_a_file_is():
    sc = mavswarm.load("exp4").changed({"swarm.agents": 5, "rules.Lr": 2.5})
    assert (sc.swarm.agents, sc.rules.Lr) == (5, 2.5)
    assert "Lr = 2.5" in sc.source  # the text every process of a run reads
    with pytest.raises(mavswarm.ScenarioError, match=r"unknown field 'Lrr'; allowed: .*\bLr\b"):
        mavswarm.load("exp4").changed({"rules.Lrr": 1.0})
    with pytest.raises(mavswarm.ScenarioError, match="section.field"):
        mavswarm.load("exp4").changed({"Lr": 1.0})


def test_a_run_from_python_gives_its_metrics_and_its_flight_as_arrays(tmp_path):
    sc = mavswarm.load("exp4").changed({"rules.Lr": 2.5}).with_overrides(agents=3)  # a with_overrides() is kept too
    run = mavswarm.run(sc, duration=3.0, out=tmp_path / "run")
    assert run.returncode == 0 and run.metrics["agents"] == 3 and run.metrics["collisions"] == 0
    assert "Lr = 2.5" in (tmp_path / "run" / "scenario.toml").read_text()
    f = run.flight()
    assert f.scenario.rules.Lr == 2.5 and f.agents == 3
    assert f.x.shape == (f.t.size, 3, 3) and f.t.size >= 80 and np.all(np.diff(f.t) > 0)
    assert f.metrics["collisions"] == run.metrics["collisions"]
    kinds = [e["kind"] for e in f.events]
    assert kinds[0] == "run_started" and "run_finished" in kinds and kinds.count("agent_joined") == 3
    assert set(np.unique(f.tracks["agent"])) == {0, 1, 2} and np.all(np.diff(f.tracks["t"]) >= 0)
    # where agent 0 believed its neighbours were, in the world: each within 0.3 m of a true neighbour
    t, p = f.tracks_in_world(0)
    assert t.size > 50
    k = np.searchsorted(f.t, t)
    err = np.linalg.norm(p[:, None, :] - f.x[k][:, 1:, :], axis=2).min(axis=1)
    assert np.median(err) < 0.1 and err.max() < 0.3, (np.median(err), err.max())
    assert leftover(str(tmp_path)) == []


def test_a_refused_run_raises_with_the_launchers_words(tmp_path):
    with pytest.raises(mavswarm.RunError, match="invalid choice") as got:
        mavswarm.run("exp4", out=tmp_path / "run", args=["--mode", "sideways"])
    assert got.value.returncode == 2


def test_the_layers_do_not_pull_in_the_api():
    code = "import sys, mavswarm.wire.keys, mavswarm.scenario; print(sorted(m for m in sys.modules if m.startswith('mavswarm.')))"
    mods = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert "mavswarm.api" not in mods and "mavswarm.deploy" not in mods, mods
