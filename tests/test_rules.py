"""The swarm rules (eqs. 2-11), each compiled function against hand-computed values and invariants: the oracle
is the paper's arithmetic written out here, not a second implementation."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavswarm.agent import rules
from mavswarm.agent.rules import RuleParams, Rules

P = RuleParams()
R = Rules.of(P)[0]  # the record, for the equations' functions one by one
LITERAL = dataclasses.replace(P, n_ref=0.0, d_close=0.0, goal_arrival_radius=0.0, saturation="uniform")
PAPER = Rules.of(dataclasses.replace(P, obstacle_rule="paper"))[0]
Z3 = np.zeros(3)


def f_individual(L, dL, p: RuleParams):
    close, rest = rules.individual(np.asarray(L, float), np.asarray(dL, float), Rules.of(p)[0])
    return close + rest


def force(L, dL, L_ig, dL_ig, L_oi, dL_oi, radius, H, p: RuleParams, v=None) -> rules.Forces:
    return rules.evaluate(L, dL, L_ig, dL_ig, L_oi, dL_oi, radius, H, v, Rules.of(p))


@pytest.mark.parametrize(
    "d, expected",
    [(0.0, 3.2345939), (0.5, 2.7210624), (1.0, 1.5162355), (1.5, 0.7549279), (2.0, 0.3038359), (3.0, 0.0296767)],
)
def test_weight_eq4_hand_values(d, expected):
    # e = 1/(exp(5 d - 4) + 0.6) + 1/(exp(2.5 d - 4) + 0.6)
    assert rules.weight(d, R) == pytest.approx(expected, abs=1e-6)


def test_weight_support_matches_camera_range():
    peak = rules.weight(0.0, R)
    assert rules.weight(3.0, R) / peak < 0.01
    assert rules.weight(2.5, R) / peak > 0.01


def test_spring_term_single_neighbour():
    # neighbour 2 m ahead on x, at rest: F = e(2) Kd (2 - Lr) L
    Lr = 1.5
    p = dataclasses.replace(LITERAL, Lr=Lr)
    L = np.array([[2.0, 0.0, 0.0]])
    f = f_individual(L, np.zeros((1, 3)), p)
    assert f == pytest.approx([0.3038359 * 1.5 * 0.5 * 2.0, 0, 0], abs=1e-6)
    # closer than Lr: repulsion
    f = f_individual(np.array([[0.0, 1.0, 0.0]]), np.zeros((1, 3)), p)
    assert f == pytest.approx([0, 1.5162355 * 1.5 * (1.0 - Lr) * 1.0, 0], abs=1e-6)
    # at the rest length only the damper acts: e(Lr) Dd dL
    f = f_individual(np.array([[Lr, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.5]]), p)
    assert f == pytest.approx([0, 0, 0.7549279 * 2.0 * 0.5], abs=1e-6)


def test_two_agent_equilibrium_is_rest_length():
    p = dataclasses.replace(LITERAL, Lr=1.5)
    assert np.allclose(f_individual(np.array([[0.0, 0.0, 1.5]]), np.zeros((1, 3)), p), 0.0)


def test_neighbour_normalisation_scales_only_crowds():
    p = dataclasses.replace(P, n_ref=3.0)
    L = np.array([[1.0, 0, 0], [-1.0, 0.2, 0], [0, 1.0, 0]])
    assert np.allclose(f_individual(L, np.zeros((3, 3)), p), f_individual(L, np.zeros((3, 3)), LITERAL))
    L6 = np.vstack([L, L + 0.1])
    full = f_individual(L6, np.zeros((6, 3)), LITERAL)
    assert np.allclose(f_individual(L6, np.zeros((6, 3)), p), full * 3.0 / 6.0)


def test_goal_term_eq5():
    L_ig = np.array([10.0, 0.0, 0.0])
    v = np.array([0.5, 0.0, 0.0])
    f = rules.goal(True, L_ig, -v, Rules.of(LITERAL)[0])  # static goal: dL_ig/dt = -v
    assert f == pytest.approx([1.1 - 2.0 * 0.5, 0, 0])
    # arrival: inside the radius the pull falls linearly
    p = dataclasses.replace(P, goal_arrival_radius=3.0)
    assert rules.goal(True, np.array([1.5, 0, 0]), Z3, Rules.of(p)[0]) == pytest.approx([1.1 * 0.5, 0, 0])
    assert rules.goal(True, L_ig, Z3, Rules.of(p)[0]) == pytest.approx([1.1, 0, 0])
    assert np.all(rules.goal(False, Z3, Z3, R) == 0)


@pytest.mark.parametrize("psi_deg, delta", [(0.0, 2.0), (90.0, 1.0), (180.0, 0.0)])
def test_obstacle_delta_ratio(psi_deg, delta):
    # obstacle straight ahead on +x; the MAV flies at angle psi from the direction towards it
    L_oi = np.array([[-3.0, 0.0, 0.0]])  # obstacle -> MAV
    psi = np.radians(psi_deg)
    H = np.array([np.cos(psi), np.sin(psi), 0.0])
    assert rules.heading_factor(L_oi[0], H, np.linalg.norm(L_oi[0])) == pytest.approx(delta, abs=1e-12)


def test_obstacle_weight_uses_surface_clearance():
    H = np.array([0.0, 1.0, 0.0])  # passing tangentially: delta = 1
    L_oi = np.array([[-1.5, 0.0, 0.0]])
    small = rules.obstacles(L_oi, np.zeros((1, 3)), np.array([0.5]), True, H, Z3, PAPER)
    big = rules.obstacles(L_oi + np.array([[-1.0, 0, 0]]), np.zeros((1, 3)), np.array([1.5]), True, H, Z3, PAPER)
    # same clearance (1 m), same weight: bo exp(ao * 1)
    assert np.linalg.norm(small) == pytest.approx(100 * np.exp(-3.0), rel=1e-9)
    assert np.linalg.norm(big) == pytest.approx(np.linalg.norm(small), rel=1e-9)
    # the push is perpendicular to the flight direction and away from the obstacle
    assert abs(small @ H) < 1e-9 and small[0] < 0  # the obstacle is on +x


def test_obstacle_parallel_case_is_finite():
    H = np.array([1.0, 0.0, 0.0])
    L_oi = np.array([[-2.0, 0.0, 0.0]])  # flying straight at it: H || F_io
    f = rules.obstacles(L_oi, np.zeros((1, 3)), np.array([0.5]), True, H, Z3, PAPER)
    assert np.all(np.isfinite(f))
    assert f[0] < 0  # falls back to F_io's own direction: away from the obstacle
    f0 = rules.obstacles(np.zeros((1, 3)), np.zeros((1, 3)), np.array([0.5]), True, H, Z3, PAPER)
    assert np.all(np.isfinite(f0))


def test_prioritized_allocation():
    hi = np.array([3.0, 0, 0])
    lo = np.array([0, 2.0, 0])
    out = rules.allocate(np.array([hi, lo]), 3.5)
    assert out == pytest.approx([3.0, 0.5, 0])
    assert rules.allocate(np.array([[0, 0, 10.0], lo]), 3.5) == pytest.approx([0, 0, 3.5])


vec = st.lists(st.floats(-5, 5, allow_nan=False), min_size=3, max_size=3).map(np.array)


@settings(max_examples=200, deadline=None)
@given(st.lists(vec, min_size=0, max_size=8), st.lists(vec, min_size=0, max_size=3), vec, vec)
def test_swarm_force_always_finite_and_saturated(nbrs, obst, v, goal):
    L = np.array(nbrs).reshape(-1, 3)
    Lo = np.array(obst).reshape(-1, 3)
    H = rules.flight_direction(v, None, P)
    f = force(L, L * 0.1, goal, -v, Lo, Lo * 0.1, np.full(len(Lo), 0.3), H, P, v)
    for part in (f.f_ind, f.f_goal, f.f_obs, f.f_swarm, f.accel):
        assert np.all(np.isfinite(part))
    assert np.linalg.norm(f.accel) <= P.a_max + 1e-9
    assert np.allclose(f.f_swarm, f.f_ind + f.f_goal + f.f_obs, rtol=1e-12, atol=1e-12)  # eq. (11)


def test_pairwise_forces_are_symmetric():
    # eq. (3) is antisymmetric in i, j: F_ij = -F_ji
    L = np.array([[0.7, -0.3, 0.2]])
    dL = np.array([[0.1, 0.2, -0.1]])
    assert np.allclose(f_individual(L, dL, LITERAL), -f_individual(-L, -dL, LITERAL))


def _one_obstacle(L_oi, dL_oi, v_i, rule, radius=0.5):
    import dataclasses

    p = dataclasses.replace(RuleParams(), obstacle_rule=rule)
    H = rules.flight_direction(v_i, None, p)
    return force(np.zeros((0, 3)), np.zeros((0, 3)), None, None, np.array([L_oi], float),
                 np.array([dL_oi], float), np.array([radius]), H, p, np.asarray(v_i, float)).f_obs


def test_relative_obstacle_rule_is_the_papers_for_a_static_obstacle():
    rng = np.random.default_rng(3)
    for _ in range(20):
        v = rng.normal(size=3)
        L = rng.normal(scale=2.0, size=3)
        # static obstacle: the MAV's velocity relative to it is its own
        assert np.allclose(_one_obstacle(L, v, v, "relative"), _one_obstacle(L, v, v, "paper"), atol=1e-12)


def test_relative_obstacle_rule_hand_computed_cases():
    p = RuleParams()
    e = lambda clearance: p.bo * np.exp(p.ao * clearance)  # noqa: E731  eq. (7)
    # a hovering MAV, an obstacle 1.5 m away (clearance 1 m) coming straight at it along +x at 1 m/s:
    # the paper's rule has no flight direction and pushes along F_io only; the relative rule sees the MAV
    # closing in (delta = 2), steps aside (H x z: -y for a course along -x... here the course is -x, so +y)
    # and back (+x), at equal weight (kappa = 1 at 1 m/s): direction (1, 1, 0) / sqrt 2, magnitude 2 e(1)
    f = _one_obstacle([1.5, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0], "relative")
    assert np.allclose(f, 2 * e(1.0) * np.array([1.0, 1.0, 0.0]) / np.sqrt(2), rtol=1e-9)
    # the same MAV, the obstacle passing tangentially (relative course along -y, perpendicular to L):
    # delta = 1, the lateral part of F_io = Ko L + Do dL across the course is L's direction (+x), plus
    # kappa = 1 straight away (+x): along +x with magnitude e(1)
    f = _one_obstacle([1.5, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 0.0], "relative")
    assert np.allclose(f, e(1.0) * np.array([1.0, 0.0, 0.0]), rtol=1e-9)
    # moving away from each other (obstacle receding at 1 m/s): delta = 0, no push
    f = _one_obstacle([1.5, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], "relative")
    assert np.allclose(f, 0.0, atol=1e-12)
    # the paper's rule for the hovering MAV and the approaching obstacle: along F_io = Ko L + Do dL = (0.25, 0, 0),
    # delta = 1: straight back, e(1), with nothing aside
    f = _one_obstacle([1.5, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0], "paper")
    assert np.allclose(f, e(1.0) * np.array([1.0, 0.0, 0.0]), rtol=1e-9)


def test_keep_clear_hand_computed():
    """The goal's (and the far neighbours') pull loses its component towards a neighbour nearer than d_close,
    and only that: a neighbour 0.4 m ahead, a goal 10 m ahead and 10 m aside."""
    p = RuleParams()
    e = 1 / (np.exp(5 * 0.4 - 4) + 0.6) + 1 / (np.exp(2.5 * 0.4 - 4) + 0.6)  # eq. (4) at 0.4 m: 2.8990
    push = e * 1.5 * (0.4 - 1.5) * 0.4  # eq. (3): -1.9133 along x
    ahead = np.array([[0.4, 0.0, 0.0]])
    out = force(ahead, np.zeros((1, 3)), np.array([10.0, 10.0, 0.0]), np.zeros(3), np.zeros((0, 3)),
                            np.zeros((0, 3)), np.zeros(0), None, p)
    assert np.allclose(out.accel, [push, 1.1 / np.sqrt(2), 0.0], atol=1e-12)  # the goal's x part gone, its y kept
    off = force(ahead, np.zeros((1, 3)), np.array([10.0, 10.0, 0.0]), np.zeros(3), np.zeros((0, 3)),
                            np.zeros((0, 3)), np.zeros(0), None, dataclasses.replace(p, keep_clear=False))
    assert np.allclose(off.accel, [push + 1.1 / np.sqrt(2), 1.1 / np.sqrt(2), 0.0], atol=1e-12)
    behind = force(-ahead, np.zeros((1, 3)), np.array([10.0, 10.0, 0.0]), np.zeros(3), np.zeros((0, 3)),
                               np.zeros((0, 3)), np.zeros(0), None, p)
    assert np.allclose(behind.accel, [-push + 1.1 / np.sqrt(2), 1.1 / np.sqrt(2), 0.0], atol=1e-12)  # pulls away: kept
    assert np.allclose(rules.keep_clear(np.array([1.0, 0.0, 0.0]), np.array([[0.8, 0.0, 0.0]]), 0.7), [1.0, 0.0, 0.0])


@pytest.mark.parametrize("saturation", ["prioritized", "uniform"])
def test_eq11_composes_the_rules_and_saturates(saturation):
    """Eq. (11) by hand: a close neighbour 0.4 m ahead (its push, eq. 3, -1.9133 along x) and a goal far along +y
    (1.1), a_max = 2. Prioritized, the push comes first whole and the goal gets what is left of the budget; uniform,
    their sum is scaled to a_max."""
    p = dataclasses.replace(RuleParams(), a_max=2.0, saturation=saturation)
    e = 1 / (np.exp(5 * 0.4 - 4) + 0.6) + 1 / (np.exp(2.5 * 0.4 - 4) + 0.6)
    push = e * 1.5 * (0.4 - 1.5) * 0.4
    f = force(np.array([[0.4, 0.0, 0.0]]), np.zeros((1, 3)), np.array([0.0, 100.0, 0.0]), np.zeros(3),
              np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), None, p)
    assert np.allclose(f.f_swarm, [push, 1.1, 0.0], atol=1e-12)
    if saturation == "prioritized":
        assert np.allclose(f.accel, [push, 2.0 - abs(push), 0.0], atol=1e-12)
    else:
        assert np.allclose(f.accel, np.array([push, 1.1, 0.0]) * 2.0 / np.hypot(push, 1.1), atol=1e-12)
