"""Tracking anonymous neighbours: synthesise detections from known trajectories, recover them."""

import dataclasses

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from mavswarm.agent.tracker import BatchedBank, FilterpyBank, Tracker, TrackerParams, cv_model
from mavswarm.params import SensorParams
from mavswarm.perception.noise import los_covariances

CAM = SensorParams()
DT = 1 / 30


def crossing(t):
    """Two neighbours crossing 0.3 m apart (vertically) in front of a static observer at the origin."""
    s = 0.8 * t
    a = np.array([-2.0 + s, 1.0 - 0.5 * s, 1.5 + 0.15])
    b = np.array([-2.0 + s, -1.0 + 0.5 * s, 1.5 - 0.15])
    return np.stack([a, b])


def noisy(truth, rng):
    r = np.linalg.norm(truth, axis=1)
    u = truth / r[:, None]
    n = rng.standard_normal(truth.shape)
    n -= np.einsum("ij,ij->i", n, u)[:, None] * u
    u2 = u + CAM.sigma_bearing * n
    u2 /= np.linalg.norm(u2, axis=1, keepdims=True)
    return u2 * (r + (CAM.range_coeff * r**2) * rng.standard_normal(len(r)))[:, None]


def run(params, seconds=5.0, seed=3, dropout=0.0):
    rng = np.random.default_rng(seed)
    tr = Tracker(params, CAM.range_coeff, CAM.sigma_bearing)
    zero = np.zeros(3)
    history = []
    for k in range(int(seconds / DT)):
        truth = crossing(k * DT)
        det = noisy(truth, rng)
        keep = rng.random(2) >= dropout
        det = det[keep]
        det = det[rng.permutation(len(det))]  # anonymous, shuffled
        tr.step(DT if k else 0.0, zero, zero, det)
        history.append((truth, tr.view(zero, zero)))
    return tr, history


def test_crossing_neighbours_recovered_without_swap():
    tr, history = run(TrackerParams())
    errs = []
    owner = {}  # track id -> which truth it follows
    for truth, view in history[10:]:
        assert len(view.ids) == 2
        for tid, p in zip(view.ids, view.rel):
            d = np.linalg.norm(truth - p, axis=1)
            who = int(d.argmin())
            owner.setdefault(int(tid), who)
            assert owner[int(tid)] == who, "track swapped neighbours"
            errs.append(d.min())
    assert len(owner) == 2
    rmse = float(np.sqrt(np.mean(np.square(errs))))
    assert rmse < 0.03


def test_velocity_estimate_is_unbiased():
    _, history = run(TrackerParams())
    truth_v = crossing(1.0) - crossing(0.0)  # constant velocities [m/s]
    errs = []
    for truth, view in history[-30:]:  # the last second
        for p, v in zip(view.rel, view.vrel):
            who = int(np.linalg.norm(truth - p, axis=1).argmin())
            errs.append(v - truth_v[who])
    errs = np.array(errs)
    assert np.linalg.norm(errs.mean(axis=0)) < 0.1  # no bias
    assert np.sqrt((errs**2).sum(axis=1).mean()) < 0.3  # noise a 30 Hz camera allows


def test_lifecycle_tentative_confirmed_deleted():
    p = TrackerParams(confirm_hits=3, max_misses=4, tentative_misses=1)
    tr = Tracker(p, CAM.range_coeff, CAM.sigma_bearing)
    z = np.zeros(3)
    one = np.array([[1.0, 0.0, 0.0]])
    tr.step(0.0, z, z, one)
    assert len(tr) == 1 and not tr.confirmed[0]
    tr.step(DT, z, z, one)
    tr.step(DT, z, z, one)
    assert tr.confirmed[0] and len(tr.view(z, z).ids) == 1
    for _ in range(4):
        tr.step(DT, z, z, np.zeros((0, 3)))
    assert len(tr) == 1  # coasting through misses
    tr.step(DT, z, z, np.zeros((0, 3)))
    assert len(tr) == 0
    # a tentative track dies quickly
    tr.step(DT, z, z, one)
    tr.step(DT, z, z, np.zeros((0, 3)))
    tr.step(DT, z, z, np.zeros((0, 3)))
    assert len(tr) == 0


def test_dropouts_do_not_break_tracks():
    tr, history = run(TrackerParams(), dropout=0.1, seed=5)
    ids = {int(i) for _, v in history[30:] for i in v.ids}
    assert len(ids) == 2


def whycon_covariance(rel, range_coeff, sigma_bearing, min_sigma):
    """The oracle, built another way than perception.noise: R = Q diag(s_r^2, s_t^2, s_t^2) Q^T with Q an orthonormal
    basis whose first axis is the line of sight; s_r = range_coeff r^2 (WhyCon's range error from the pattern's
    apparent size), s_t = r sigma_bearing, each at least min_sigma (s_t at least 0.1 mm)."""
    out = []
    for v in rel:
        r = max(float(np.linalg.norm(v)), 1e-6)
        Q = np.linalg.qr(np.column_stack([v / r, np.eye(3)]))[0][:, :3]
        s_r, s_t = max(range_coeff * r * r, min_sigma), max(r * sigma_bearing, min_sigma, 1e-4)
        out.append(Q @ np.diag([s_r**2, s_t**2, s_t**2]) @ Q.T)
    return np.array(out)


def test_los_covariance_is_anisotropic():
    rel = np.array([[0.0, 0.0, 2.0]])
    R = los_covariances(rel, CAM.range_coeff, CAM.sigma_bearing, 0.0)[0]
    assert R[2, 2] == pytest.approx((CAM.range_coeff * 2.0**2) ** 2)
    assert R[0, 0] == pytest.approx((2.0 * CAM.sigma_bearing) ** 2, rel=1e-3)
    assert R[2, 2] > 100 * R[0, 0]


def test_batched_bank_equals_filterpy_kalmanfilter():
    rng = np.random.default_rng(0)
    F, Q = cv_model(DT, 5.0)
    batched, reference = BatchedBank(), FilterpyBank()
    for _ in range(4):
        x0 = rng.normal(size=6)
        P0 = np.diag(rng.uniform(0.01, 1.0, 6))
        batched.add(x0[None], P0[None])
        reference.add(x0[None], P0[None])
    for _ in range(50):
        batched.predict(F, Q)
        reference.predict(F, Q)
        rows = np.flatnonzero(rng.random(4) < 0.7)
        z = rng.normal(size=(len(rows), 3))
        R = los_covariances(z + 2.0, CAM.range_coeff, CAM.sigma_bearing, 0.01)
        batched.update(rows, z, R)
        reference.update(rows, z, R)
    assert np.allclose(batched.x, reference.x, atol=1e-9)
    assert np.allclose(batched.P, reference.P, atol=1e-9)
    assert isinstance(reference.filters[0], KalmanFilter)


def test_both_backends_give_the_same_tracks():
    a, ha = run(TrackerParams(backend="batched"), seconds=2.0)
    b, hb = run(TrackerParams(backend="filterpy"), seconds=2.0)
    for (_, va), (_, vb) in zip(ha, hb):
        assert np.array_equal(va.ids, vb.ids)
        assert np.allclose(va.rel, vb.rel, atol=1e-9)


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="allowed"):
        Tracker(dataclasses.replace(TrackerParams(), backend="magic"), CAM.range_coeff, CAM.sigma_bearing)


def test_target_filter_gives_vector_and_rate():
    from mavswarm.agent.tracker import TargetFilter

    rng = np.random.default_rng(2)
    f = TargetFilter(sigma=0.02)
    own_p, own_v = np.zeros(3), np.array([0.5, 0.0, 0.0])
    goal = np.array([20.0, 0.0, 3.0])
    rates = []
    for k in range(150):
        own_p = own_v * k * DT
        f.step(DT if k else 0.0, own_p, own_v, goal - own_p + 0.02 * rng.standard_normal(3))
        if k >= 90:
            rates.append(f.relative(own_p, own_v)[1])
    L, dL = f.relative(own_p, own_v)
    assert pytest.approx(goal - own_p, abs=0.03) == L
    assert np.mean(rates, axis=0) == pytest.approx(-own_v, abs=0.03)  # static goal: dL_ig/dt = -v
    for _ in range(31):
        f.step(DT, own_p, own_v, None)
    assert f.relative(own_p, own_v) == (None, None)  # lost after max_misses


def test_compiled_gating_matches_numpy_and_the_whycon_covariance():
    from mavswarm.agent import kernel

    rng = np.random.default_rng(3)
    x = rng.normal(scale=3.0, size=(7, 6))
    A = rng.normal(size=(7, 6, 6))
    P = A @ np.swapaxes(A, 1, 2) * 0.05 + np.eye(6) * 0.01
    z = rng.normal(scale=3.0, size=(5, 3))
    own = np.array([0.3, -0.2, 0.1])
    d2, R_t, S_inv = kernel.gate(x, P, z, own, CAM.range_coeff, CAM.sigma_bearing, 0.01)
    R_ref = whycon_covariance(x[:, :3] - own, CAM.range_coeff, CAM.sigma_bearing, 0.01)
    S_ref = np.linalg.inv(P[:, :3, :3] + R_ref)
    y = z[None, :, :] - x[:, None, :3]
    assert np.allclose(R_t, R_ref, rtol=1e-12, atol=1e-15)
    assert np.allclose(S_inv, S_ref, rtol=1e-9)
    assert np.allclose(d2, ((y @ S_ref) * y).sum(axis=2), rtol=1e-9)
    for sigma, floor in [(CAM.sigma_bearing, 0.01), (0.05, 0.0), (0.0, 0.3)]:  # bearing-, range- and floor-bound
        assert np.allclose(los_covariances(z, CAM.range_coeff, sigma, floor), whycon_covariance(z, CAM.range_coeff, sigma, floor),
                           rtol=1e-9, atol=1e-15)


def test_duplicate_tracks_are_merged_keeping_the_stronger():
    """Two tracks closer than merge_distance: the one with fewer hits (then the younger) goes."""
    p = TrackerParams()
    tr = Tracker(p, CAM.range_coeff, CAM.sigma_bearing)
    own = np.zeros(3)
    for _ in range(5):
        tr.step(DT, own, own, np.array([[2.0, 0.0, 0.0]]))
    assert len(tr) == 1 and tr.hits[0] == 5
    # a second detection 5 cm away is born as a new track, then both are updated onto the same point
    tr.step(DT, own, own, np.array([[2.0, 0.0, 0.0], [2.05, 0.0, 0.0]]))
    assert len(tr) == 2
    old_id = tr.ids[0]
    for _ in range(3):
        tr.step(DT, own, own, np.array([[2.0, 0.0, 0.0], [2.03, 0.0, 0.0]]))
    assert len(tr) == 1 and tr.ids[0] == old_id


def test_warm_up_compiles_what_the_agent_runs():
    """After warm_up() an agent's frames (and the world's ticks) need no further compilation (else every agent process
    would compile on its first frame, at the same time as the others, and stall the first lockstep tick)."""
    from mavswarm.agent import kernel
    from mavswarm.agent.node import make_agent
    from mavswarm.scenario import load
    from mavswarm.world import kernel as world_kernel
    from mavswarm.world.sim import WorldSim

    kernel.warm_up()
    world_kernel.warm_up()
    from mavswarm.agent import rules
    from mavswarm.perception import noise

    names = ("predict", "gate", "update", "lifecycle", "predict_gate", "unique_pairs", "correct", "track", "target_step",
             "odometry", "act", "agent_frame")
    before = {n: len(getattr(kernel, n).signatures) for n in names}
    before["los_covariances"] = len(noise.los_covariances.signatures)
    before["swarm_force"] = len(rules.swarm_force.signatures)
    before["advance"] = len(world_kernel.advance.signatures)
    sc = load("exp3")
    sim = WorldSim(sc)
    agents = [make_agent(sc) for _ in range(sim.n)]
    from mavswarm.agent.node import sensor_input
    from mavswarm.world.node import sensor_message

    for _ in range(20):
        for a, s in zip(agents, sim.sense()):
            sim.set_setpoint(s.agent_id, a.step(sensor_input(sensor_message(s, "x"))).accel)
        sim.advance()
    after = {n: len(getattr(kernel, n).signatures) for n in names}
    after["los_covariances"] = len(noise.los_covariances.signatures)
    after["swarm_force"] = len(rules.swarm_force.signatures)
    after["advance"] = len(world_kernel.advance.signatures)
    assert after == before


def test_the_one_call_frame_is_the_stages_bit_for_bit():
    """``kernel.agent_frame`` (the agent's frame in one compiled call) computes what its stages compute called one by
    one from Python (``odometry``, each tracker's ``track``, ``target_step``, ``act``): every output and the trackers'
    state equal bit for bit over a crowded flight (sim2 scaled to 40 MAVs, its obstacles in view: tracks born, dropped, and the solver
    called where gates overlap), with and without a lead."""
    from mavswarm.agent import kernel
    from mavswarm.agent.node import make_agent, sensor_input
    from mavswarm.scenario import load
    from mavswarm.world.node import sensor_message
    from mavswarm.world.sim import WorldSim

    sc = load("sim2").with_overrides(agents=40, duration_s=3.0)
    sim = WorldSim(sc)
    one, staged = make_agent(sc), make_agent(sc)
    staged._one_call = False
    others = [make_agent(sc) for _ in range(sim.n)]
    solved = []
    real = kernel.assignment
    kernel.assignment = lambda d2, gate: (solved.append(1), real(d2, gate))[1]
    try:
        for k in range(sc.n_ticks):
            for a in (one, staged):
                a.lead_s = 0.05 if k % 2 else 0.0
            frames = sim.sense()
            s = sensor_input(sensor_message(frames[0], "x"))
            a, b = one.step(s), staged.step(s)
            for x, y in [(a.accel, b.accel), (np.array(a.forces), np.array(b.forces)), (a.tracks.ids, b.tracks.ids),
                         (a.tracks.rel, b.tracks.rel), (a.tracks.vrel, b.tracks.vrel), (a.tracks.hits, b.tracks.hits),
                         (one.p_odom, staged.p_odom), (one.H_prev, staged.H_prev), (one.target.bank.x, staged.target.bank.x)]:
                assert x.dtype == y.dtype and np.array_equal(x, y), k
            assert a.tentative == b.tentative
            for t1, t2 in ((one.neighbours, staged.neighbours), (one.obstacles, staged.obstacles)):
                for x, y in zip(t1.state(), t2.state()):
                    assert np.array_equal(x, y), k
            for f in frames[1:]:
                sim.set_setpoint(f.agent_id, others[f.agent_id].step(sensor_input(sensor_message(f, "x"))).accel)
            sim.set_setpoint(0, a.accel)
            sim.advance()
    finally:
        kernel.assignment = real
    assert len(one.neighbours) > 5 and len(one.obstacles) and solved, (len(one.neighbours), len(one.obstacles), len(solved))


def test_unambiguous_gates_are_paired_as_linear_sum_assignment_pairs_them():
    """The tracker pairs tracks and detections without the assignment solver when no track gates two detections
    and no detection two tracks (``kernel.unique_pairs``): the same pairs as ``linear_sum_assignment`` on the
    gated costs; any conflict goes to the solver (-1)."""
    from scipy.optimize import linear_sum_assignment

    from mavswarm.agent import kernel

    rng = np.random.default_rng(7)
    gate = TrackerParams().gate_chi2
    unique = conflicts = 0
    for _ in range(3000):
        T, M = rng.integers(1, 8, size=2)
        d2 = rng.uniform(0.0, 6.0 * gate, size=(T, M))  # most pairs outside the gate
        rows, cols = np.empty(min(T, M), np.int64), np.empty(min(T, M), np.int64)
        k = kernel.unique_pairs(d2, gate, rows, cols)
        inside = d2 <= gate
        if k < 0:
            conflicts += 1
            assert (inside.sum(axis=1) > 1).any() or (inside.sum(axis=0) > 1).any()
            continue
        unique += 1
        r, c = linear_sum_assignment(np.where(inside, d2, 1e9))
        ok = d2[r, c] <= gate
        assert sorted(zip(rows[:k].tolist(), cols[:k].tolist())) == sorted(zip(r[ok].tolist(), c[ok].tolist()))
    assert unique > 500 and conflicts > 500  # both cases were exercised
