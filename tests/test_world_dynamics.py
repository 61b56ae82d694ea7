"""Rigid-body dynamics and the simulated autopilot."""

import numpy as np
import pytest

from mavswarm.world.autopilot import AutopilotParams, AutopilotState, control, reference_step
from mavswarm.world.vehicle import G, Mixer, VehicleParams, VehicleState, allocate, expm_so3, hat, step

VP = VehicleParams()
MX = Mixer.for_params(VP)
AP = AutopilotParams()
DT = 1.0 / 600.0


def fly(vs, ap, accel_fn, seconds, yaw_fn=None):
    """Close the loop for ``seconds``; accel_fn(t) -> (N, 3) acceleration setpoints [m/s^2]."""
    for k in range(int(round(seconds / DT))):
        t = k * DT
        if yaw_fn is not None:
            ap.yaw_d = yaw_fn(t)
        a_ff = reference_step(ap, vs, accel_fn(t), DT, AP)
        vs = step(vs, control(ap, vs, a_ff, VP, AP, MX), DT, VP, MX)
    return vs


def test_mixer_round_trip_and_limits():
    f = np.array([VP.mass * G])
    M = np.array([[0.05, -0.03, 0.01]])
    rotor = allocate(f, M, VP, MX)
    wrench = rotor @ MX.A.T
    assert wrench[0] == pytest.approx(np.concatenate([f, M[0]]))
    huge = allocate(np.array([1e3]), np.zeros((1, 3)), VP, MX)
    assert np.all(huge <= VP.rotor_max + 1e-12) and np.all(huge >= 0)


def test_expm_is_a_rotation_and_matches_small_angle():
    rng = np.random.default_rng(0)
    phi = rng.normal(size=(50, 3))
    R = expm_so3(phi)
    assert np.allclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    small = 1e-7 * phi
    assert np.allclose(expm_so3(small), np.eye(3) + hat(small), atol=1e-13)


def test_free_fall_without_thrust():
    vs = VehicleState.hover(np.zeros((1, 3)), np.zeros(1), VP)
    for _ in range(600):
        vs = step(vs, np.zeros((1, 4)), DT, VP, MX)
    # 1 s of free fall with light linear drag: close to g t^2 / 2
    assert vs.x[0, 2] == pytest.approx(-G / 2, rel=0.02)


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


@pytest.mark.parametrize("motor_tau", [0.0, 0.02])
def test_compiled_physics_matches_the_numpy_reference(motor_tau):
    """world.kernel.advance runs the same equations as reference_step/control/step: equal to 1e-7 over 5 s
    of hard random manoeuvres (rounding differences grow along the flight), a vehicle in failsafe, the
    speed limit and the reference reset included."""
    import dataclasses

    from mavswarm.scenario import load
    from mavswarm.world.sim import WorldSim

    sc = load("exp4")
    sc = dataclasses.replace(sc, vehicle=dataclasses.replace(sc.vehicle, motor_tau=motor_tau))
    fast, ref = WorldSim(sc), WorldSim(sc)
    ref.physics = "numpy"
    rng = np.random.default_rng(7)
    for tick in range(150):
        accel = rng.normal(scale=4.0, size=(fast.n, 3))
        for i in range(fast.n):
            if i == 2 and 40 <= tick < 90:
                continue  # setpoint loss: failsafe, then resumed
            fast.set_setpoint(i, accel[i])
            ref.set_setpoint(i, accel[i])
        assert fast.advance()[:2] == ref.advance()[:2]
    assert fast.ap.failsafe.sum() == 0 and np.abs(ref.vs.v).max() > 1.0
    for name in ("x", "v", "R", "W", "rotor"):
        assert np.allclose(getattr(fast.vs, name), getattr(ref.vs, name), rtol=0, atol=1e-7), name
    for name in ("x_d", "v_d", "hold"):
        assert np.allclose(getattr(fast.ap, name), getattr(ref.ap, name), rtol=0, atol=1e-7), name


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
