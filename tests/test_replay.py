"""`mavswarm replay`: the recorded messages, in order, with the recorded spacing; rate, start offset, topic
filters, loop and clock; and a run's sensor frames re-run an agent's localization open-loop."""

import random
import signal
import threading
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from mavswarm.recorder.mcap_writer import RunWriter
from mavswarm.wire import codec, keys, pb, tracks, zconf
from tests.conftest import run_cli, start_router

T0 = 1_700_000_000_000_000_000  # log times: wall-clock ns, as the recorder writes them


def make_recording(path: Path, ns: str, n: int = 150) -> list[tuple[str, bytes, int, int]]:
    """``n`` messages on three keys, 5-20 ms apart (seeded), a liveliness token; returns (key, data, log, seq)."""
    rng = random.Random(1)
    w = RunWriter(path, metadata={"mavswarm.run": {"namespace": ns}})
    w.liveliness(f"{ns}/alive/world", True, T0)
    out = []
    t = T0
    seqs = {}
    for k in range(n):
        t += rng.randint(5_000_000, 20_000_000)
        key = f"{ns}/key{k % 3}"
        seqs[key] = seqs.get(key, 0) + 1
        msg = pb.AgentStatus(agent_id=k)
        msg.header.stamp_ns = 1000 * k
        data = msg.SerializeToString()
        w.write(key, data, "mavswarm.v1.AgentStatus", t, seqs[key], 1000 * k)
        out.append((key, data, t, seqs[key]))
    w.liveliness(f"{ns}/alive/world", False, t + 1_000_000)
    w.close()
    return out


class Inbox:
    """Everything under ``ns/**`` (and its liveliness) with its arrival time; callbacks only append."""

    def __init__(self, session, ns):
        self.items: list[tuple[str, bytes, int, int | None, int | None, str]] = []
        self.alive: list[tuple[str, bool]] = []
        self.event = threading.Event()
        self.want = 0

        def on_data(s):
            seq, stamp = codec.unpack_attachment(s.attachment)
            self.items.append((str(s.key_expr), s.payload.to_bytes(), time.perf_counter_ns(), seq, stamp, str(s.encoding)))
            if self.want and len(self.items) >= self.want:
                self.event.set()

        self.subs = [session.declare_subscriber(f"{ns}/**", on_data),
                     session.liveliness().declare_subscriber(f"{ns}/alive/**",
                                                             lambda s: self.alive.append(
                                                                 (str(s.key_expr), s.kind == zenoh.SampleKind.PUT)))]

    def data(self, prefix: str):
        return [i for i in self.items if i[0].startswith(prefix) and "/alive/" not in i[0] and "/replay/" not in i[0]]


def replay(endpoint, path, *args, timeout=60):
    return run_cli("replay", str(path), "--connect", endpoint, *args, timeout=timeout)


def test_replay_rate_offset_filters_and_clock(procs, namespace, tmp_path):
    path = tmp_path / "rec.mcap"
    rec = make_recording(path, namespace)
    endpoint = start_router(procs)
    with zenoh.open(zconf.make_config("client", [endpoint])) as s:
        # rate 1: the same messages in the same order, spaced as recorded
        box = Inbox(s, namespace)
        r = replay(endpoint, path)
        assert r.returncode == 0, r.stderr
        got = box.data(f"{namespace}/key")
        assert [(k, d) for k, d, *_ in got] == [(k, d) for k, d, _, _ in rec]
        assert [g[3] for g in got] == [q for *_, q in rec]  # recorded sequence numbers travel on
        assert [g[4] for g in got] == [1000 * k for k in range(len(rec))]  # and the stamps
        assert got[0][5] == "application/protobuf;mavswarm.v1.AgentStatus"
        # the schedule itself is tested exactly on an injected clock (test_replay_schedule_*); over real
        # processes on a shared machine any one gap can be stretched by a stall, so only the typical gap
        # (the median) is held to the recording here, and the whole span may only run late, boundedly
        err = [abs((got[k][2] - got[k - 1][2]) - (rec[k][2] - rec[k - 1][2])) * 1e-6 for k in range(1, len(rec))]
        assert sorted(err)[len(err) // 2] <= 2.0, f"median spacing error {sorted(err)[len(err) // 2]:.2f} ms"
        span_rec = (rec[-1][2] - rec[0][2]) * 1e-9
        span = (got[-1][2] - got[0][2]) * 1e-9
        assert span_rec - 0.01 <= span <= span_rec + 1.0, (span, span_rec)
        world = [alive for k, alive in box.alive if k == f"{namespace}/alive/world"]
        assert world == [True, False]  # the recorded token, declared and undeclared again
        for sub in box.subs:
            sub.undeclare()

        # rate 10 with a clock: a tenth of the time
        box = Inbox(s, namespace)
        r = replay(endpoint, path, "--rate", "10", "--clock", "200")
        assert r.returncode == 0, r.stderr
        got = box.data(f"{namespace}/key")
        assert len(got) == len(rec)
        span = (got[-1][2] - got[0][2]) * 1e-9
        assert span_rec / 10 - 0.01 <= span <= span_rec / 10 + 1.0, (span, span_rec)  # never early; late boundedly
        clocks = [pb.Clock.FromString(d) for k, d, *_ in box.items if k == keys.replay_clock(namespace)]
        assert len(clocks) >= 10 and all(c.mode == pb.CLOCK_MODE_REPLAY and c.rtf == 10 for c in clocks)
        assert clocks[0].header.stamp_ns < clocks[-1].header.stamp_ns <= rec[-1][2] + 10_000_000
        for sub in box.subs:
            sub.undeclare()

        # start offset 1 s and topic filters (Zenoh key expressions)
        box = Inbox(s, namespace)
        r = replay(endpoint, path, "--start-offset", "1.0", "--topics", f"{namespace}/*",
                   "--exclude-topics", f"{namespace}/key1", "--rate", "5")
        assert r.returncode == 0, r.stderr
        start = T0  # the recording starts with the liveliness record at T0
        want = [(k, d) for k, d, t, _ in rec if t >= start + 1_000_000_000 and k != f"{namespace}/key1"]
        assert [(k, d) for k, d, *_ in box.data(f"{namespace}/")] == want
        assert [k for k, _ in box.alive if not k.endswith("/replay")] == []  # alive/world: not matched by ns/*
        for sub in box.subs:
            sub.undeclare()

        # loop: plays again until interrupted
        box = Inbox(s, namespace)
        box.want = int(2.5 * len(rec))
        p = procs.start(["replay", str(path), "--connect", endpoint, "--loop", "--rate", "20"])
        assert box.event.wait(30), f"{len(box.items)} messages"
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=10) == 0
        seq0 = [g[3] for g in box.data(f"{namespace}/key0")]
        assert seq0[: 2 * 50] == list(range(1, 51)) * 2
        for sub in box.subs:
            sub.undeclare()


@pytest.mark.parametrize("flags, message", [
    (["--rate", "0"], "--rate 0.0: must be a number > 0"),
    (["--rate", "-2"], "--rate -2.0: must be a number > 0"),
    (["--start-offset", "-1"], "--start-offset -1.0"),
    (["--start-offset", "99"], "the recording lasts only"),
    (["--topics", "a//b"], "--topics 'a//b' is not a Zenoh key expression"),
])
def test_replay_bad_flags_are_refused(tmp_path, flags, message, namespace, procs):
    path = tmp_path / "rec.mcap"
    make_recording(path, namespace, n=10)
    endpoint = start_router(procs)
    r = replay(endpoint, path, *flags)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_replay_refuses_an_unfinished_file(tmp_path, procs):
    path = tmp_path / "x.mcap.active"
    path.write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 40)
    endpoint = start_router(procs)
    r = replay(endpoint, path)
    assert r.returncode == 2 and "recover" in r.stderr and "Traceback" not in r.stderr


def test_replayed_sensor_frames_rerun_an_agent_open_loop(exp4_run, procs):
    """The world absent, a fresh agent 0 fed the recorded frames computes the recorded setpoints and tracks."""
    out, ns, _ = exp4_run
    path = out / "run.mcap"
    recorded_sp, recorded_st = {}, {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=[keys.setpoint(ns, 0), keys.status(ns, 0)]):
            if channel.topic == keys.setpoint(ns, 0):
                sp = pb.Setpoint.FromString(message.data)
                recorded_sp[sp.header.stamp_ns] = (sp.accel.x, sp.accel.y, sp.accel.z)
            else:
                st = pb.AgentStatus.FromString(message.data)
                recorded_st[st.header.stamp_ns] = tracks.of(st)[2].tolist()
    endpoint = start_router(procs)
    with zenoh.open(zconf.make_config("client", [endpoint])) as s:
        sps, sts = {}, {}
        s.declare_subscriber(keys.setpoint(ns, 0), lambda smp: sps.setdefault(
            (m := pb.Setpoint.FromString(smp.payload.to_bytes())).header.stamp_ns, (m.accel.x, m.accel.y, m.accel.z)))
        s.declare_subscriber(keys.status(ns, 0), lambda smp: sts.setdefault(
            (m := pb.AgentStatus.FromString(smp.payload.to_bytes())).header.stamp_ns,
            tracks.of(m)[2].tolist()))
        seen = threading.Event()
        s.liveliness().declare_subscriber(keys.alive_agent(ns, 0), lambda smp: seen.set(), history=True)
        # --every-frame: frames that queue up (a lockstep run recorded them faster than real time, and a
        # loaded machine delivers several at once) are all answered, in order, so the re-run is exact
        procs.start(["agent", "--id", "0", "--scenario", "exp4", "--agents", "3", "--every-frame", "--connect", endpoint,
                     "--namespace", ns])
        assert seen.wait(60), "the agent did not come up"
        r = replay(endpoint, path, "--topics", keys.sensors(ns, 0), "--rate", "2", timeout=120)
        assert r.returncode == 0, r.stderr
        deadline = time.monotonic() + 10
        while len(sps) < len(recorded_sp) and time.monotonic() < deadline:
            time.sleep(0.05)
    # the recording may end before the answers to the last frames (the recorder is stopped when the world
    # has ended); the re-run answers every frame
    last = max(recorded_sp)
    assert len(recorded_sp) > 80 and set(recorded_sp) <= set(sps) and all(t > last for t in set(sps) - set(recorded_sp))
    # bit for bit: the same frames give the same localization and rules
    assert {t: sps[t] for t in recorded_sp} == recorded_sp
    assert set(recorded_st) <= set(sts) and all(t > last for t in set(sts) - set(recorded_st))
    assert {t: sts[t] for t in recorded_st} == recorded_st and sum(len(v) for v in recorded_st.values()) > 0


class FakeSession:
    """What Replayer needs of a Zenoh session, recording every put with the injected clock's time."""

    def __init__(self, clock):
        self.clock = clock
        self.puts: list[tuple[str, bytes, float]] = []
        self.tokens: list[tuple[str, bool]] = []

    def declare_publisher(self, topic, **_):
        session = self

        class Pub:
            def put(self, data, attachment=None):
                session.puts.append((topic, bytes(data), session.clock.t))

            def undeclare(self):
                pass
        return Pub()

    def liveliness(self):
        session = self

        class Token:
            def __init__(self, topic):
                self.topic = topic
                session.tokens.append((topic, True))

            def undeclare(self):
                session.tokens.append((self.topic, False))

        class Liveliness:
            def declare_token(self, topic):
                return Token(topic)
        return Liveliness()


class FakeClock:
    """Time that moves only when the player sleeps; ``stall`` makes a sleep overshoot (a loaded machine)."""

    def __init__(self, stall=None):
        self.t = 100.0
        self.stall = stall

    def now(self):
        return self.t

    def sleep(self, d):
        self.t += d + (self.stall() if self.stall else 0.0)


@pytest.mark.parametrize("rate", [1.0, 4.0])
def test_replay_schedule_is_the_recorded_spacing_over_rate(tmp_path, rate):
    from mavswarm.recorder.reading import Recording
    from mavswarm.recorder.replay import Replayer

    path = tmp_path / "rec.mcap"
    rec = make_recording(path, "ns")
    clock = FakeClock()
    session = FakeSession(clock)
    player = Replayer(session, Recording.open([path]), rate=rate, clock_hz=50.0, clock_ns="ns", now=clock.now, sleep=clock.sleep)
    assert player.run() == len(rec)
    player.close()
    data = [p for p in session.puts if p[0] != keys.replay_clock("ns")]
    assert [(k, d) for k, d, _ in data] == [(k, d) for k, d, _, _ in rec]
    t0 = 100.0
    for (_, _, t_sent), (_, _, log, _) in zip(data, rec):
        assert t_sent == pytest.approx(t0 + (log - T0) * 1e-9 / rate, abs=1e-9)  # exactly when scheduled
    ticks = [t for k, _, t in session.puts if k == keys.replay_clock("ns")]
    gaps = [b - a for a, b in zip(ticks, ticks[1:])]
    assert min(gaps) >= 1 / 50 - 1e-9 and max(gaps) <= 1 / 50 + 0.021  # the clock at 50 Hz, between messages
    assert session.tokens == [("ns/alive/world", True), ("ns/alive/world", False)]


def test_replay_schedule_catches_up_after_stalls_without_drifting(tmp_path):
    """A machine that oversleeps by up to 30 ms: no message goes early, none later than the worst stall,
    and the order holds (lateness never accumulates)."""
    from mavswarm.recorder.reading import Recording
    from mavswarm.recorder.replay import Replayer

    path = tmp_path / "rec.mcap"
    rec = make_recording(path, "ns")
    rng = random.Random(7)
    clock = FakeClock(stall=lambda: rng.uniform(0.0, 0.03))
    session = FakeSession(clock)
    Replayer(session, Recording.open([path]), now=clock.now, sleep=clock.sleep).run()
    assert [(k, d) for k, d, _ in session.puts] == [(k, d) for k, d, _, _ in rec]
    late = [t_sent - (100.0 + (log - T0) * 1e-9) for (_, _, t_sent), (_, _, log, _) in zip(session.puts, rec)]
    assert min(late) >= -1e-9 and max(late) <= 0.03 + 1e-9


def test_replay_clock_never_runs_ahead_of_the_playback(tmp_path):
    """At rate 10 with a 200 Hz clock on a machine that oversleeps by up to 30 ms (300 ms of recording):
    every clock tick says at most the time of the next message still to be played — the player never
    claims to be further than it is (CI once saw a tick 135 ms past the recording's last message)."""
    from mavswarm.recorder.reading import Recording
    from mavswarm.recorder.replay import Replayer

    path = tmp_path / "rec.mcap"
    rec = make_recording(path, "ns")
    rng = random.Random(11)
    clock = FakeClock(stall=lambda: rng.uniform(0.0, 0.03))
    session = FakeSession(clock)
    Replayer(session, Recording.open([path]), rate=10.0, clock_hz=200.0, clock_ns="ns", now=clock.now, sleep=clock.sleep).run()
    pending = iter(log for _, _, log, _ in rec)
    nxt, ticks = next(pending), 0
    for k, d, _ in session.puts:
        if k == keys.replay_clock("ns"):
            assert pb.Clock.FromString(d).header.stamp_ns <= nxt
            ticks += 1
        else:
            nxt = next(pending, rec[-1][2])
    assert ticks >= 10
