"""`mavswarm sweep` and `--set`: scenario changes written as files, points flown once, resumed, tabulated."""

from __future__ import annotations

import csv
import dataclasses
import json
import tomllib

import pytest

from mavswarm.deploy.sweep import Point, SweepError, parse_seeds, parse_sets, points, run_args
from mavswarm.scenario import BUILTIN, ScenarioError, dumps, load, parse, parse_setting, with_settings
from tests.conftest import run_cli


def test_scenarios_written_back_as_toml_read_the_same():
    for name in BUILTIN:
        sc = load(name)
        again = parse(dumps(tomllib.loads(sc.source)), "again")
        assert dataclasses.replace(again, source="") == dataclasses.replace(sc, source="")


def test_set_changes_a_field_and_names_what_is_wrong():
    sc = with_settings(load("sim1"), [parse_setting("rules.Lr=2.0"), parse_setting("sensors.mode=images"),
                                      parse_setting("target.position=[5, 0, 3]")])
    assert sc.rules.Lr == 2.0 and sc.sensors.mode == "images" and sc.target.position == (5.0, 0.0, 3.0)
    assert sc.sensors.fov_deg == 120.0  # image mode's rig, as from a file
    assert parse(sc.source, "x").rules.Lr == 2.0  # the changed scenario is a file that flies the same
    for bad, words in [("rules.foo=1", "unknown field 'foo'"), ("rules.Lr=abc", "expected a finite number"),
                       ("rule.Lr=1", "unknown section 'rule'"), ("Lr=1", "SECTION.FIELD=VALUE"),
                       ("swarm.agents=2.5", "expected an integer"), ("sensors.mode=video", "must be one of")]:
        with pytest.raises(ScenarioError, match=words):
            with_settings(load("sim1"), [parse_setting(bad)])


def test_seeds_sets_and_points():
    assert parse_seeds("0-3") == [0, 1, 2, 3] and parse_seeds("5") == [5] and parse_seeds("0-2,1,7") == [0, 1, 2, 7]
    for bad in ("3-1", "", "a", "-2", "1-"):
        with pytest.raises(SweepError, match="--seeds"):
            parse_seeds(bad)
    base = load("exp4")
    sets = parse_sets(["rules.Lr=1.25,1.5", "sensors.camera_axes=[[1,0,0]],[[0,0,1]]"], base)
    assert sets == [("rules.Lr", [1.25, 1.5]), ("sensors.camera_axes", [[[1, 0, 0]], [[0, 0, 1]]])]
    pts = points(sets, [0, 1])
    assert len(pts) == 8 and len({p.name for p in pts}) == 8
    for bad, words in [(["rules.Lr="], "V1,V2"), (["rules.Lr=1,x"], "finite number"), (["rules.Lr=1", "rules.Lr=2"], "twice")]:
        with pytest.raises(SweepError, match=words):
            parse_sets(bad, base)


def test_a_point_flies_its_own_agents_duration_and_sensors(tmp_path):
    """A sweep over the fields the run's command line carries flies each point's value (a sweep of
    sensors.mode=images once flew every point in the base's detections), the sweep's own where it sets none."""
    base = load("exp4").with_overrides(agents=4, duration_s=2.0)
    mine = run_args(base, Point("p", 3, (("sensors.mode", "images"), ("swarm.agents", 6), ("run.duration_s", 1.5))), tmp_path)
    assert mine[mine.index("--sensors") + 1] == "images" and mine[mine.index("--agents") + 1] == "6"
    assert mine[mine.index("--duration") + 1] == "1.5" and mine[mine.index("--seed") + 1] == "3"
    theirs = run_args(base, Point("q", 0, (("rules.Lr", 2.0),)), tmp_path)
    assert theirs[theirs.index("--agents") + 1] == "4" and theirs[theirs.index("--duration") + 1] == "2.0"
    assert theirs[theirs.index("--sensors") + 1] == "detections" and "Lr = 2.0" in (tmp_path / "scenario.toml").read_text()


def test_sweep_flies_each_point_once_resumes_and_tabulates(tmp_path):
    out = tmp_path / "sw"
    args = ["sweep", "--scenario", "exp4", "--agents", "2", "--duration", "1", "--seeds", "0-1",
            "--set", "rules.Lr=1.2,1.5", "--jobs", "2", "--out", str(out)]
    r = run_cli(*args, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "4 points, 0 already done, 4 to fly" in r.stdout and "4 of 4 points done, 0 failed" in r.stdout
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert [(row["rules.Lr"], row["seed"], row["status"]) for row in rows] == [
        ("1.2", "0", "done"), ("1.2", "1", "done"), ("1.5", "0", "done"), ("1.5", "1", "done")]
    assert all(row["collisions"] == "0" and float(row["sim_duration_s"]) >= 0.99 for row in rows)
    for row in rows:  # each point flew its own scenario file, with its value
        flown = parse((out / "points" / row["point"] / "run" / "scenario.toml").read_text(), "flown")
        assert flown.rules.Lr == float(row["rules.Lr"])
        assert json.loads((out / "points" / row["point"] / "run" / "metrics.json").read_text())["seed"] == int(row["seed"])
    md = (out / "sweep.md").read_text()
    assert "| 1.2 | 2/2 | 2/2 |" in md and "| 1.5 | 2/2 | 2/2 |" in md and (out / "sweep_min_pair_distance_m.png").is_file()
    # a lost point is flown again, the others not
    mtimes = {row["point"]: (out / "points" / row["point"] / "run" / "metrics.json").stat().st_mtime for row in rows}
    (out / "points" / "p001-seed1" / "run" / "metrics.json").unlink()
    r = run_cli(*args, timeout=600)
    assert r.returncode == 0 and "4 points, 3 already done, 1 to fly" in r.stdout
    for name, t in mtimes.items():
        if name != "p001-seed1":
            assert (out / "points" / name / "run" / "metrics.json").stat().st_mtime == t


def test_sweep_bad_input_is_one_line_and_runs_nothing(tmp_path):
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "sweep.json").write_text(json.dumps({"scenario": "sim1", "seeds": [0]}))
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    cases = [
        (["--seeds", "4-2"], "--seeds"),
        (["--set", "rules.nope=1"], "unknown field 'nope'"),
        (["--set", "swarm.agents=2.5"], "expected an integer"),
        (["--set", "rules.Lr"], "SECTION.FIELD=V1,V2"),
    ]
    for extra, words in cases:
        out = tmp_path / "new"
        r = run_cli("sweep", "--scenario", "exp4", "--out", str(out), *extra)
        assert r.returncode == 2 and words in r.stderr and len(r.stderr.strip().splitlines()) == 1, (extra, r.stderr)
        assert not (out / "points").exists()
    r = run_cli("sweep", "--scenario", "exp4", "--out", str(tmp_path / "other"))
    assert r.returncode == 2 and "holds another sweep" in r.stderr and not (tmp_path / "other" / "points").exists()
    r = run_cli("sweep", "--scenario", "exp4", "--out", str(tmp_path / "full"))
    assert r.returncode == 2 and "not empty and not a sweep" in r.stderr
    r = run_cli("run", "--scenario", "exp4", "--set", "rules.foo=1")
    assert r.returncode == 2 and "unknown field 'foo'" in r.stderr
