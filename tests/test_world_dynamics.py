"""Rigid-body dynamics and the simulated autopilot: the compiled equations against oracles computed another
way (scipy's rotation vectors, scipy's ODE solver on eq. 1, closed forms) and the closed loop's behaviour."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from mavswarm.world import kernel
from mavswarm.world.autopilot import AutopilotParams, AutopilotState, allocate, reference_step
from mavswarm.world.vehicle import G, Mixer, VehicleParams, VehicleState, expm_so3, motors, rigid_body_step

VP = VehicleParams()
MX = Mixer.for_params(VP)
AP = AutopilotParams()
DT = 1.0 / 600.0
PH = kernel.Physics.of(VP, AP, G, DT)


def fly(vs, ap, accel_fn, seconds, yaw_fn=None):
    """Close the loop for ``seconds`` (in place); accel_fn(t) -> (N, 3) acceleration setpoints [m/s^2]."""
    for k in range(int(round(seconds / DT))):
        t = k * DT
        if yaw_fn is not None:
            ap.yaw_d = yaw_fn(t)
        a = np.ascontiguousarray(accel_fn(t), dtype=float)
        kernel.advance(vs.x, vs.v, vs.R, vs.W, vs.rotor, ap.x_d, ap.v_d, np.ascontiguousarray(ap.yaw_d, float),
                       ap.failsafe, ap.hold, a, MX.A, MX.A_inv, PH, 1)
    return vs


def rows(M: np.ndarray) -> tuple:
    return tuple(tuple(float(c) for c in r) for r in M)


def test_mixer_round_trip_and_limits():
    wrench = (VP.mass * G, 0.05, -0.03, 0.01)
    rotor = allocate(wrench, rows(MX.A_inv), PH)
    assert MX.A @ np.array(rotor) == pytest.approx(wrench)
    rotor = np.array(allocate((1e3, 0.0, 0.0, 0.0), rows(MX.A_inv), PH))
    assert np.all(rotor <= VP.rotor_max + 1e-12) and np.all(rotor >= 0)


def test_expm_is_scipys_rotation_vector():
    rng = np.random.default_rng(0)
    for phi in [*rng.normal(size=(50, 3)), *(1e-7 * rng.normal(size=(5, 3)))]:
        E = np.array(expm_so3(tuple(float(c) for c in phi)))
        assert np.allclose(E, Rotation.from_rotvec(phi).as_matrix(), atol=1e-13)


def test_motor_lag_is_the_exact_first_order_response():
    """tau r' = r_cmd - r: after n substeps of a constant command r = r_cmd + (r0 - r_cmd) exp(-n dt / tau)."""
    import dataclasses

    p = kernel.Physics.of(dataclasses.replace(VP, motor_tau=0.03), AP, G, DT)
    rotor, cmd = (1.0, 1.0, 1.0, 1.0), (2.0, 3.0, 0.5, 1.0)
    for _ in range(30):
        rotor = motors(rotor, cmd, p)
    assert rotor == pytest.approx(np.array(cmd) + (1.0 - np.array(cmd)) * np.exp(-30 * DT / 0.03), rel=1e-12)


def test_free_fall_with_linear_drag_is_the_closed_form():
    x, v, R, W = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), rows(np.eye(3)), (0.0, 0.0, 0.0)
    for _ in range(600):
        x, v, R, W = rigid_body_step(x, v, R, W, (0.0, 0.0, 0.0, 0.0), rows(MX.A), PH)
    k, t = VP.drag / VP.mass, 600 * DT  # v' = -g - k v: z = -(g / k) (t - (1 - exp(-k t)) / k)
    assert x[2] == pytest.approx(-(G / k) * (t - (1.0 - np.exp(-k * t)) / k), rel=1e-9)
    assert v[2] == pytest.approx(-(G / k) * (1.0 - np.exp(-k * t)), rel=1e-9)


def test_rigid_body_converges_to_scipys_ode_solver_on_eq1():
    """Eq. (1) under constant, uneven rotor thrusts (the vehicle climbs, tilts 8.6 deg and spins): the compiled
    step against solve_ivp of x' = v, m v' = -m g e3 + f R e3 - c_d v, R' = R hat(W), J W' = M - W x J W over 0.5 s.
    The errors are those of the stated scheme: first order in x and v (the force held over a substep), second
    in R (the mid-step rate), none to speak of in W (RK4) - halving the substep halves or quarters them."""
    rotor = np.array([0.62, 0.58, 0.63, 0.57]) * VP.mass * G / 2.4
    f, M = (MX.A @ rotor)[0], (MX.A @ rotor)[1:]
    J = np.asarray(VP.inertia)

    def rhs(_, y):
        v, R, W = y[3:6], y[6:15].reshape(3, 3), y[15:18]
        hat = np.array([[0, -W[2], W[1]], [W[2], 0, -W[0]], [-W[1], W[0], 0]])
        return np.concatenate([v, f / VP.mass * R[:, 2] - [0, 0, G] - VP.drag / VP.mass * v, (R @ hat).ravel(),
                               (M - np.cross(W, J * W)) / J])

    T = 0.5
    ref = solve_ivp(rhs, (0, T), np.concatenate([np.zeros(6), np.eye(3).ravel(), np.zeros(3)]), rtol=1e-12, atol=1e-13).y[:, -1]
    errors = []
    for n in (300, 600):
        p = kernel.Physics.of(VP, AP, G, T / n)
        x, v, R, W = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), rows(np.eye(3)), (0.0, 0.0, 0.0)
        for _ in range(n):
            x, v, R, W = rigid_body_step(x, v, R, W, tuple(float(r) for r in rotor), rows(MX.A), p)
        x, v, R, W = (np.array(a) for a in (x, v, R, W))
        errors.append([np.abs(a - b).max() for a, b in [(x, ref[:3]), (v, ref[3:6]), (R.ravel(), ref[6:15]), (W, ref[15:])]])
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())) > 5  # it did turn
    (ex1, ev1, eR1, eW1), (ex2, ev2, eR2, eW2) = errors
    assert ex1 < 5e-4 and ev1 < 3e-3 and eR1 < 1e-7 and eW1 < 1e-12
    assert 1.8 < ex1 / ex2 < 2.2 and 1.8 < ev1 / ev2 < 2.2 and 3.6 < eR1 / eR2 < 4.4


def test_reference_model_saturates_resets_and_holds():
    """v_d <- sat(v_d + a dt, v_max), x_d <- x_d + v_d dt; far from the vehicle it restarts at the vehicle's state;
    in failsafe it is the held position at rest."""
    z = (0.0, 0.0, 0.0)
    a = (3.0, 4.0, 0.0)  # 5 m/s^2
    x_d, v_d, hold, a_ff = reference_step(z, z, z, z, z, a, False, PH)
    assert v_d == pytest.approx(np.array(a) * DT) and x_d == pytest.approx(np.array(a) * DT * DT) and a_ff == a
    x_d, v_d, hold, a_ff = reference_step(z, z, z, (0.6 * AP.v_max, 0.8 * AP.v_max, 0.0), z, a, False, PH)
    assert np.linalg.norm(v_d) == pytest.approx(AP.v_max) and a_ff == z  # saturated: no feed-forward
    v = (0.3, 0.0, 0.0)
    x_d, v_d, hold, a_ff = reference_step(z, v, (AP.reset_distance + 0.5, 0.0, 0.0), z, z, z, False, PH)
    assert x_d == z and v_d == v  # restarted at the vehicle
    held = (0.1, 0.2, 3.0)
    x_d, v_d, hold, a_ff = reference_step((0.1, 0.2, 2.9), v, z, v, held, a, True, PH)
    assert x_d == held and v_d == z and a_ff == z and hold == held


def test_hover_holds_altitude_within_2cm():
    x0 = np.array([[0.0, 0.0, 3.0], [5.0, -2.0, 1.0]])
    yaw = np.array([0.3, -2.0])
    vs = VehicleState.hover(x0, yaw, VP)
    ap = AutopilotState.at(vs, yaw)
    worst = 0.0
    for _ in range(10):
        vs = fly(vs, ap, lambda t: np.zeros((2, 3)), 1.0)
        worst = max(worst, np.abs(vs.x[:, 2] - x0[:, 2]).max())
    assert worst < 0.02
    assert np.abs(vs.x - x0).max() < 0.02


def test_acceleration_step_is_tracked():
    vs = VehicleState.hover(np.array([[0.0, 0.0, 3.0]]), np.zeros(1), VP)
    ap = AutopilotState.at(vs, np.zeros(1))
    a = np.array([[1.0, -0.5, 0.3]])
    vs = fly(vs, ap, lambda t: a, 2.0)
    # after 2 s of 1 m/s^2 the velocity is a t (within the response lag of ~0.15 s)
    assert vs.v[0] == pytest.approx(a[0] * 2.0, abs=0.2)
    # tracking error to the reference stays small
    assert np.linalg.norm(vs.x[0] - ap.x_d[0]) < 0.15


def test_tilt_limit_and_thrust_limit_respected():
    vs = VehicleState.hover(np.array([[0.0, 0.0, 3.0]]), np.zeros(1), VP)
    ap = AutopilotState.at(vs, np.zeros(1))
    max_tilt = 0.0
    for _ in range(120):
        vs = fly(vs, ap, lambda t: np.array([[30.0, 0.0, 0.0]]), 1 / 60)
        max_tilt = max(max_tilt, np.degrees(np.arccos(np.clip(vs.R[0, 2, 2], -1, 1))))
        assert np.all(vs.rotor <= VP.rotor_max + 1e-9)
    assert max_tilt < AP.tilt_max_deg + 5.0


def test_rotation_stays_orthonormal_after_60s_of_manoeuvres():
    n = 3
    vs = VehicleState.hover(np.zeros((n, 3)) + [0, 0, 3], np.zeros(n), VP)
    ap = AutopilotState.at(vs, np.zeros(n))

    def accel(t):
        return np.stack([3 * np.sin(1.3 * t + np.arange(n)), 3 * np.cos(0.7 * t) * np.ones(n), np.sin(2.1 * t) * np.ones(n)], 1)

    vs = fly(vs, ap, accel, 60.0, yaw_fn=lambda t: np.full(n, 0.5 * np.sin(0.2 * t)))
    RtR = np.swapaxes(vs.R, 1, 2) @ vs.R
    assert np.abs(RtR - np.eye(3)).max() < 1e-12
    assert np.allclose(np.linalg.det(vs.R), 1.0, atol=1e-12)
    assert np.all(np.isfinite(vs.x))


def test_failsafe_holds_position():
    vs = VehicleState.hover(np.array([[0.0, 0.0, 3.0]]), np.zeros(1), VP)
    ap = AutopilotState.at(vs, np.zeros(1))
    vs = fly(vs, ap, lambda t: np.array([[1.0, 0.0, 0.0]]), 1.0)
    ap.failsafe[:] = True
    ap.hold[:] = vs.x
    held = vs.x.copy()
    vs = fly(vs, ap, lambda t: np.array([[1.0, 0.0, 0.0]]), 6.0)  # the setpoint is ignored in failsafe
    assert np.linalg.norm(vs.x - held) < 0.6  # stops within its braking distance and comes back
    assert np.linalg.norm(vs.v) < 0.05


def test_a_holding_vehicle_flies_again_only_after_setpoints_without_a_break():
    """Setpoint loss (0.5 s) -> hold. Setpoints again, but one refused as too late every 0.3 s (a lossy, slow
    link): it keeps holding. Then an unbroken second of them: it flies. Sim time only."""
    from mavswarm.scenario import load
    from mavswarm.world.sim import WorldSim

    sim = WorldSim(load("exp4"))
    ap = sim.scenario.autopilot
    hz = sim.scenario.run.sensor_rate_hz
    a = np.zeros(3)
    held, flew = [], []

    refused = []

    def tick(i_sets: bool, refuse: bool = False) -> None:
        if refuse:
            sim.refuse_setpoint(0)
            refused.append(sim.t)
        elif i_sets:
            sim.set_setpoint(0, a)
        for i in range(1, sim.n):
            sim.set_setpoint(i, a)
        entered, exited, _ = sim.advance()
        held.extend((sim.t, i) for i in entered)
        flew.extend((sim.t, i) for i in exited)

    for _ in range(int(hz)):
        tick(True)
    for _ in range(int(hz)):  # 1 s without vehicle 0's setpoints
        tick(False)
    assert [i for _, i in held] == [0] and sim.ap.failsafe[0]
    every = round(0.3 * hz)
    for k in range(int(3 * hz)):  # 3 s of setpoints, every 0.3 s one too late
        tick(True, refuse=k % every == 0)
    assert sim.ap.failsafe[0] and flew == [], "it flew on a link that keeps failing"
    for _ in range(int(2 * hz)):
        tick(True)
    assert [i for _, i in flew] == [0] and not sim.ap.failsafe[0]
    # the unbroken run began with the first setpoint after the last refusal
    assert flew[0][0] - (refused[-1] + 1 / hz) == pytest.approx(ap.setpoint_resume_s, abs=1.5 / hz)
    assert held == [(held[0][0], 0)] and ap.setpoint_max_age < ap.setpoint_timeout


class _FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_realtime_schedule_catches_up_jitter_and_slips_past_a_stall():
    """world.node.FrameSchedule on an injected clock: frames are due every dt from the start; a lag up to
    max_lag is caught up (frames due at once until the world is on time again), a longer one is not — the
    schedule slips by it and says so, so no burst of simulated time follows a stall."""
    from mavswarm.world.node import FrameSchedule

    clock = _FakeClock()
    s = FrameSchedule(0.1, max_lag=0.25, clock=clock)
    assert s.due(1) == pytest.approx(100.1) and s.due(5) == pytest.approx(100.5)
    clock.t = 100.52  # frame 3 is 0.22 s late: caught up, not slipped
    assert s.due(3) == pytest.approx(100.3) and s.due(4) == pytest.approx(100.4) and s.slips == 0
    clock.t = 101.5  # frame 6 (due 100.6) is 0.9 s late: a stall
    assert s.due(6) == pytest.approx(101.5) and s.slips == 1 and s.slipped_s == pytest.approx(0.9)
    assert s.due(7) == pytest.approx(101.6)  # the schedule goes on from the slip: no burst of frames
    clock.t = 101.6
    assert s.due(7) == pytest.approx(101.6) and s.slips == 1
