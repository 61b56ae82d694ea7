"""Scenario files: the built-ins load, and every kind of mistake names its field."""

import numpy as np
import pytest

from mavswarm.scenario import BUILTIN, ScenarioError, load, parse


@pytest.mark.parametrize("name", BUILTIN)
def test_builtins_load(name):
    sc = load(name)
    assert sc.name == name and sc.version == 1
    x = sc.start_positions()
    assert x.shape == (sc.swarm.agents, 3)
    d = np.linalg.norm(x[:, None] - x[None], axis=2) + np.eye(len(x)) * 9
    assert d.min() >= 2 * sc.vehicle.collision_radius  # nobody starts in contact


def test_sim_scenarios_match_the_paper():
    s1, s2, e3, e4 = (load(n) for n in ("sim1", "sim2", "exp3", "exp4"))
    assert s1.swarm.agents == 27 and len(s1.obstacles) == 1 and s1.target is not None
    assert np.linalg.norm(np.subtract(s1.target.position, s1.swarm.center)) == pytest.approx(20.0)
    assert len(s2.obstacles) == 3
    assert e3.swarm.agents == 10 and np.linalg.norm(e3.obstacles[0].velocity) > 0
    assert e4.target is None and e4.swarm.agents == 10
    fast, cross = load("exp3-fast"), load("crossing")  # obstacles faster than the swarm
    assert np.linalg.norm(fast.obstacles[0].velocity) == pytest.approx(1.5) and fast.target is not None
    assert cross.target is None and np.linalg.norm(cross.obstacles[0].velocity) == pytest.approx(1.0)
    assert set(BUILTIN) == {"sim1", "sim2", "exp3", "exp4", "exp3-fast", "crossing"}


@pytest.mark.parametrize(
    "text, needle",
    [
        ('name = "x"', "missing field 'version'"),
        ('version = 2\nname = "x"', "version 2 is not supported (allowed: 1)"),
        ('version = 1\nname = "x"\n[rules]\nfoo = 1', "[rules]: unknown field 'foo'; allowed: a, b, c"),
        ('version = 1\nname = "x"\n[swarm]\nagents = 2.5', "[swarm].agents: expected an integer"),
        ('version = 1\nname = "x"\n[swarm]\ncenter = [1, 2]', "[swarm].center: expected a list of 3 numbers, got 2 values"),
        ('version = 1\nname = "x"\n[[obstacles]]\nradius = 0', "[[obstacles]][0].radius: must be > 0"),
        ('version = 1\nname = "x"\n[run]\nduration_s = -1', "[run].duration_s: must be > 0"),
        ('version = 1\nname = "x"\n[sensors]\ndropout = 1.5', "[sensors].dropout: must be in [0, 1)"),
        ('version = 1\nname = "x"\nextra = 3', "unknown field 'extra'"),
        ("version = 1\nname = ", "not valid TOML"),
        ('version = 1\nname = "x"\n[tracker]\nbackend = "gpu"', "[tracker].backend: must be one of batched, filterpy"),
        ('version = 1\nname = "x"\n[run]\nphysics_substeps = 2', "[run]: physics at 60 Hz"),
    ],
)
def test_errors_name_the_field(text, needle):
    with pytest.raises(ScenarioError) as err:
        parse(text, "my.toml")
    assert needle in str(err.value)
    assert str(err.value).startswith("my.toml")


def test_overrides_are_checked():
    sc = load("sim1")
    assert sc.with_overrides(agents=4).swarm.agents == 4
    with pytest.raises(ScenarioError, match="--agents"):
        sc.with_overrides(agents=0)
    with pytest.raises(ScenarioError, match="--duration"):
        sc.with_overrides(duration_s=-1.0)


def test_yaw_offsets_are_seeded():
    a, b, c = load("sim1"), load("sim1"), load("sim1").with_overrides(seed=1)
    assert np.array_equal(a.yaw_offsets(), b.yaw_offsets())
    assert not np.array_equal(a.yaw_offsets(), c.yaw_offsets())


def test_every_declared_limit_and_choice_is_enforced_naming_the_field():
    """Each field's spec (mavswarm.fields) is what the validator holds a file to: for every field of every section
    that declares limits or choices, a value outside them is refused with the field named and what is allowed."""
    import dataclasses
    import typing

    from mavswarm.fields import SPEC
    from mavswarm.scenario import _SECTIONS

    checked = 0
    for section, cls in _SECTIONS.items():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            s = f.metadata.get(SPEC)
            if s is None or (s.limits() is None and s.choices is None):
                continue
            if s.choices is not None:
                bad, needle = '"nonsense"', f"[{section}].{f.name}: must be one of {', '.join(s.choices)}, got 'nonsense'"
            else:
                edge = s.gt if s.gt is not None else s.ge - 1 if s.ge is not None else s.lt if s.lt is not None else s.le + 1
                scalar = int(edge) if hints[f.name] is int else float(edge)
                bad = f"[{scalar}, {scalar}, {scalar}]" if typing.get_origin(hints[f.name]) is tuple else str(scalar)
                needle = f"[{section}].{f.name}: must be {s.limits()}"
            with pytest.raises(ScenarioError) as err:
                parse(f'version = 1\nname = "x"\n[{section}]\n{f.name} = {bad}', "my.toml")
            assert needle in str(err.value), (section, f.name, str(err.value))
            checked += 1
    assert checked >= 60
