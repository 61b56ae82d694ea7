"""The paper's scenarios end to end through `mavswarm run` (minutes each: `make test-slow`)."""

import json
import subprocess

import pytest

from tests.conftest import MAVSWARM, ROOT

pytestmark = pytest.mark.slow


def run(tmp_path, scenario):
    out = tmp_path / scenario
    r = subprocess.run(MAVSWARM + ["run", "--scenario", scenario, "--out", str(out), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads((out / "metrics.json").read_text())


def test_sim1_defaults(tmp_path):
    m = run(tmp_path, "sim1")
    assert m["agents"] == 27 and m["collisions"] == 0
    assert m["min_obstacle_clearance_m"] > 0
    assert m["goal_reached_time_s"] is not None
    assert m["equilibrium_time_s"] is not None and m["equilibrium_time_s"] <= 2.0
    assert m["final_components"] == 1
    assert m["localization_rmse_m"] <= 0.10
    print("sim1 rtf", m["rtf"])


@pytest.mark.parametrize("scenario", ["sim2", "exp3", "exp4"])
def test_other_scenarios_collision_free(tmp_path, scenario):
    m = run(tmp_path, scenario)
    assert m["collisions"] == 0 and m["obstacle_collisions"] == 0
    if scenario == "exp4":
        assert m["final_components"] == 1
