"""The wire contract: protobuf round trips, schema names, sequence attachments, malformed input."""

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

from mavswarm.wire import codec, keys, pb, tracks, viz, zconf

ROOT = Path(__file__).resolve().parents[1]


def sensor_frame() -> pb.SensorFrame:
    """A frame with two neighbours, one obstacle and the target."""
    msg = pb.SensorFrame(agent_id=1, tick=42, has_target=True)
    msg.header.stamp_ns = 1_400_000_000
    msg.q_local_body.w = 1.0
    msg.v_local.x = 0.5
    msg.neighbours_p_body.extend([1.25, 0.0, -0.5, 2.0, 1.0, 0.0])
    msg.obstacles_center_body.extend([0.0, -2.0, 0.0])
    msg.obstacles_radius.append(0.8)
    msg.target.p_body.z = 3.0
    return msg


def test_sensor_frame_round_trip():
    msg = sensor_frame()
    back = codec.decode(pb.SensorFrame, msg.SerializeToString(), "mavswarm.v1.SensorFrame")
    assert back == msg


def test_sensor_input_unpacks_frames_and_refuses_bad_packing():
    from mavswarm.agent.node import sensor_input

    msg = sensor_frame()
    f = sensor_input(msg)
    assert f.neighbours_body.tolist() == [[1.25, 0.0, -0.5], [2.0, 1.0, 0.0]]
    assert f.obstacles_body.tolist() == [[0.0, -2.0, 0.0]] and f.obstacle_radius.tolist() == [0.8]
    assert f.target_body.tolist() == [0.0, 0.0, 3.0] and f.v_local.tolist() == [0.5, 0.0, 0.0]
    assert f.q_local_body.tolist() == [0.0, 0.0, 0.0, 1.0]
    bad = pb.SensorFrame()
    bad.CopyFrom(msg)
    bad.neighbours_p_body.append(1.0)
    with pytest.raises(codec.Malformed, match="3 per detection"):
        sensor_input(bad)
    bad.CopyFrom(msg)
    bad.obstacles_radius.append(0.5)
    with pytest.raises(codec.Malformed, match="one radius per obstacle"):
        sensor_input(bad)
    bad.CopyFrom(msg)
    bad.obstacles_radius[0] = -1.0
    with pytest.raises(codec.Malformed, match="non-positive radius"):
        sensor_input(bad)
    # NaN or an infinity anywhere (the check is on the numbers' sum: +inf and -inf together make a NaN)
    def neighbour(m, x):
        m.neighbours_p_body[4] = x

    def velocity(m, x):
        m.v_local.y = x

    def obstacle(m, x):
        m.obstacles_center_body[2] = x

    def target(m, x):
        m.target.p_body.z = x

    def opposite(m, x):
        m.neighbours_p_body[0], m.neighbours_p_body[5] = x, -x

    for where in (neighbour, velocity, obstacle, target, opposite):
        for x in (float("nan"), float("inf"), -float("inf")):
            bad.CopyFrom(msg)
            where(bad, x)
            with pytest.raises(codec.Malformed, match="non-finite"):
                sensor_input(bad)
    bad.CopyFrom(msg)
    bad.q_local_body.w = 2.0
    with pytest.raises(codec.Malformed, match="norm"):
        sensor_input(bad)


@pytest.mark.parametrize("cls", [pb.Setpoint, pb.AgentStatus, pb.WorldEvent, pb.Clock, pb.SensorFrame])
def test_every_message_round_trips(cls):
    msg = cls()
    msg.header.stamp_ns = 123
    msg.header.seq = 7
    assert codec.decode(cls, msg.SerializeToString(), cls.DESCRIPTOR.full_name) == msg


def test_encoding_carries_the_schema_name():
    enc = codec.encoding_for(pb.Setpoint)
    assert str(enc) == "application/protobuf;mavswarm.v1.Setpoint"
    assert codec.schema_of(enc) == "mavswarm.v1.Setpoint"
    assert codec.schema_of(codec.encoding_for(PosesInFrame)) == "foxglove.PosesInFrame"


def test_malformed_payloads_are_rejected():
    with pytest.raises(codec.Malformed):
        codec.decode(pb.Setpoint, b"\xff\xff\xff\xff", "mavswarm.v1.Setpoint")
    with pytest.raises(codec.Malformed, match="schema"):
        codec.decode(pb.Setpoint, pb.Setpoint().SerializeToString(), "mavswarm.v1.SensorFrame")
    bad = pb.Setpoint()
    bad.accel.x = float("nan")
    with pytest.raises(codec.Malformed, match="non-finite"):
        codec.decode(pb.Setpoint, bad.SerializeToString(), "mavswarm.v1.Setpoint")


def test_varints_are_protobufs_own_bytes():
    assert codec.varint(0) == b"\x00"
    for n in (1, 127, 128, 300, 2**32 - 1, 2**63 + 5):
        head = pb.AgentStatus(tick=n).SerializeToString()  # tick: field 3, a varint
        assert codec.varint(n) == head[1:]


def test_arrays_extend_repeated_fields_as_protobufs_extend_does():
    """``codec.extend_arrays``: the bytes of a frame built from arrays are those of one built number by number (a
    second call appends, as ``extend``); a field that is not a repeated fixed-width number is refused."""
    rng = np.random.default_rng(3)
    nb, oc, rad = rng.normal(size=(5, 3)), rng.normal(size=(2, 3)), np.array([0.5, 1.25])
    by_list = pb.SensorFrame(agent_id=2)
    by_list.neighbours_p_body.extend(nb.ravel().tolist() * 2)
    by_list.obstacles_center_body.extend(oc.ravel().tolist())
    by_list.obstacles_radius.extend(rad.tolist())
    by_arrays = pb.SensorFrame(agent_id=2)
    codec.extend_arrays(by_arrays, neighbours_p_body=nb, obstacles_center_body=oc, obstacles_radius=rad)
    codec.extend_arrays(by_arrays, neighbours_p_body=nb, obstacles_radius=np.zeros(0))
    assert by_arrays.SerializeToString() == by_list.SerializeToString()
    one = pb.AgentStatus()  # a length of one byte (8) and of two (16 * 8 = 128)
    codec.extend_arrays(one, tracks_p_rel_local=np.array([1e-300]), tracks_v_rel_local=np.arange(16.0))
    assert one.SerializeToString() == pb.AgentStatus(tracks_p_rel_local=[1e-300],
                                                     tracks_v_rel_local=list(np.arange(16.0))).SerializeToString()
    with pytest.raises(TypeError, match="not a repeated fixed-width number"):
        codec.extend_arrays(pb.WorldEvent(), agents=np.array([1, 2]))
    with pytest.raises(TypeError, match="not a repeated fixed-width number"):
        codec.extend_arrays(pb.AgentStatus(), step_time_us=np.array([1.0]))


def test_status_tracks_packed_read_back_and_read_from_older_recordings():
    """An agent status's tracks: packed as protobuf would pack them (the same bytes), read back as they were
    given; a status of an older recording (a Track message each) is read the same; packed arrays of lengths
    that disagree, or a non-finite number, are Malformed (the observer counts and drops such a status)."""
    rng = np.random.default_rng(1)
    ids, hits = np.array([3, 7, 2**31 + 1]), np.array([12, 1, 400])
    rel, vrel = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    st = pb.AgentStatus(agent_id=4, tick=9)
    tracks.put(st, ids, hits, rel, vrel)
    by_api = pb.AgentStatus(agent_id=4, tick=9)
    by_api.track_ids.extend(ids.tolist())
    by_api.track_hits.extend(hits.tolist())
    by_api.tracks_p_rel_local.extend(rel.ravel().tolist())
    by_api.tracks_v_rel_local.extend(vrel.ravel().tolist())
    assert st.SerializeToString() == by_api.SerializeToString()
    old = pb.AgentStatus(agent_id=4, tick=9)
    for i, h, p, v in zip(ids.tolist(), hits.tolist(), rel.tolist(), vrel.tolist()):
        t = old.tracks.add(id=i, hits=h)
        (t.p_rel_local.x, t.p_rel_local.y, t.p_rel_local.z), (t.v_rel_local.x, t.v_rel_local.y, t.v_rel_local.z) = p, v
    for msg in (pb.AgentStatus.FromString(st.SerializeToString()), old):
        got = tracks.of(msg)
        for a, b in zip(got, (ids, hits, rel, vrel)):
            assert np.array_equal(a, b)
    assert [a.shape for a in tracks.of(pb.AgentStatus())] == [(0,), (0,), (0, 3), (0, 3)]
    short = pb.AgentStatus.FromString(st.SerializeToString())
    del short.tracks_v_rel_local[-1]
    with pytest.raises(codec.Malformed, match="3 a track"):
        tracks.of(short)
    bad = pb.AgentStatus.FromString(st.SerializeToString())
    bad.tracks_v_rel_local[4] = float("nan")
    with pytest.raises(codec.Malformed, match="non-finite"):
        tracks.of(bad)


def test_sequence_attachment():
    assert codec.unpack_seq(codec.pack_seq(2**40 + 5)) == 2**40 + 5
    assert codec.unpack_seq(b"abc") is None
    assert codec.unpack_seq(None) is None


def test_keys():
    ns = "swarmA"
    assert keys.sensors(ns, 4) == "swarmA/agent/4/sensors"
    assert keys.agent_id_from_key("swarmA/agent/12/setpoint", ns) == 12
    assert keys.agent_id_from_key("swarmA/alive/agent/3", ns) == 3
    assert keys.agent_id_from_key("swarmA/world/truth", ns) is None
    with pytest.raises(ValueError):
        keys.check_namespace("bad ns/*")


def test_truth_message_round_trip():
    x = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 2.0]])
    q = np.array([[0, 0, 0, 1.0], [0, 0, np.sin(0.5), np.cos(0.5)]])
    msg = viz.truth(1_500_000_000, x, q)
    back = PosesInFrame.FromString(msg.SerializeToString())
    assert back.frame_id == "world" and back.timestamp.seconds == 1 and back.timestamp.nanos == 500_000_000
    assert np.allclose(viz.truth_positions(back), x)


def test_generated_code_is_in_sync_with_the_proto(tmp_path):
    out = tmp_path / "gen"
    out.mkdir()
    subprocess.run(
        [sys.executable, "-m", "grpc_tools.protoc", "-I", str(ROOT / "wire/proto"), f"--python_out={out}",
         str(ROOT / "wire/proto/mavswarm/v1/messages.proto")],
        check=True,
    )
    fresh = (out / "mavswarm/v1/messages_pb2.py").read_text()
    committed = (ROOT / "wire/gen/mavswarm/v1/messages_pb2.py").read_text()
    assert fresh == committed, "run `make proto` after editing messages.proto"


def test_seq_publisher_numbers_every_put():
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    got = []
    done = threading.Event()

    def on(smp):
        got.append((codec.unpack_seq(smp.attachment), codec.schema_of(smp.encoding)))
        if len(got) == 3:
            done.set()

    with zenoh.open(conf) as s:
        sub = s.declare_subscriber("test/seq", on)
        pub = codec.declare(s, "test/seq", pb.Clock)
        for _ in range(3):
            pub.put(pb.Clock())
        assert done.wait(10)
        sub.undeclare()
    assert got == [(1, "mavswarm.v1.Clock"), (2, "mavswarm.v1.Clock"), (3, "mavswarm.v1.Clock")]


def _call_yielding(callback, n):
    for k in range(n):
        callback(k)
        if k % 7 == 0:
            time.sleep(0)  # let the other threads run here too


def test_inbox_never_loses_a_wake_up():
    """Two threads call the Inbox's callbacks as fast as they can while this one polls and drains: once they
    are done, every sample not yet handled still has the descriptor readable. (An Inbox that skipped the
    byte while a wake-up seemed due lost one in about one round of six here, and the bridge then never
    saw its agent's setpoints again.)"""
    import select

    from mavswarm.wire.channel import Inbox

    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # hand the GIL over as often as possible, to interleave the threads finely
    try:
        for _ in range(40):
            inbox = Inbox(depth=10_000)
            got = []
            callbacks = [inbox.callback(got.append), inbox.callback(got.append)]
            producers = [threading.Thread(target=_call_yielding, args=(cb, 300)) for cb in callbacks]
            poller = select.poll()
            poller.register(inbox.fd, select.POLLIN)
            for t in producers:
                t.start()
            while any(t.is_alive() for t in producers):
                if poller.poll(1):
                    inbox.drain()
            for t in producers:
                t.join()
            while len(got) < 600:
                assert poller.poll(0), f"{600 - len(got)} samples waiting and no wake-up due"
                inbox.drain()
            inbox.close()
    finally:
        sys.setswitchinterval(switch)


def test_inbox_serves_several_subscriptions_in_the_polling_thread():
    """wire.channel.Inbox: samples of two subscribers wake one poll and are handled in the polling thread,
    in arrival order; a full inbox drops its oldest and counts it."""
    import select

    from mavswarm.wire.channel import Inbox

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    inbox = Inbox(depth=4)
    got, threads = [], set()

    def handler(name):
        def on(sample):
            got.append((name, sample.payload.to_bytes()))
            threads.add(threading.get_ident())
        return on

    poller = select.poll()
    poller.register(inbox.fd, select.POLLIN)
    with zenoh.open(conf) as s:
        subs = [s.declare_subscriber("test/inbox/a", inbox.callback(handler("a"))),
                s.declare_subscriber("test/inbox/b", inbox.callback(handler("b")))]
        assert poller.poll(0) == []  # nothing yet: the descriptor is not readable
        s.put("test/inbox/a", b"1")
        s.put("test/inbox/b", b"2")
        while len(got) < 2:
            assert poller.poll(10_000), "the inbox never woke the poll"
            inbox.drain()
        # each subscription in its own order; between two of them, whichever Zenoh delivered first
        assert sorted(got) == [("a", b"1"), ("b", b"2")] and threads == {threading.get_ident()}
        # drained (a wake-up may still be due: a sample that came while the last drain ran — harmless)
        assert inbox.drain() == 0
        for k in range(6):  # nobody drains: the two oldest go
            s.put("test/inbox/a", str(k).encode())
        # wait for the sixth sample by the count itself (the pipe is readable from the first one on, so a
        # poll returns at once: 200 polls were no wait at all, and a loaded machine outran them)
        def sixth_in():  # counted as dropping one and appended (two steps of the callback)
            return inbox.dropped >= 2 and inbox._items and inbox._items[-1][1].payload.to_bytes() == b"5"

        deadline = time.monotonic() + 30.0
        while not sixth_in() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert inbox.drain() == 4 and inbox.dropped == 2
        assert [p for _, p in got[2:]] == [b"2", b"3", b"4", b"5"]
        for sub in subs:
            sub.undeclare()
    inbox.close()


def test_peers_link_directly_and_the_router_never_delivers_twice():
    """`--transport peers`' configs: a world peer (listening) and an agent peer linked to it and to the router,
    a client of the router (the recorder): each sample reaches each subscriber once, and the peers' own link
    carries on without the router."""
    from tests.conftest import free_port

    def until(cond, act, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not cond() and time.monotonic() < deadline:
            act()
            time.sleep(0.05)
        return cond()

    r_ep, w_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zconf.make_config("router", listen=[r_ep]))
    try:
        with zenoh.open(zconf.make_config("peer", connect=[r_ep], listen=[w_ep])) as world, \
                zenoh.open(zconf.make_config("peer", connect=[w_ep, r_ep])) as agent, \
                zenoh.open(zconf.make_config("peer", connect=[w_ep, r_ep])) as other, \
                zenoh.open(zconf.make_config("client", connect=[r_ep])) as recorder:
            got = {"agent": [], "recorder": [], "world": []}
            agent.declare_subscriber("t/frame", lambda s: got["agent"].append(s.payload.to_bytes()))
            recorder.declare_subscriber("t/**", lambda s: got["recorder"].append(s.payload.to_bytes()))
            world.declare_subscriber("t/setpoint", lambda s: got["world"].append(s.payload.to_bytes()))
            pw, pa = world.declare_publisher("t/frame"), agent.declare_publisher("t/setpoint")
            # every subscription known where it matters (declarations travel on their own)
            assert until(lambda: got["agent"] and got["world"] and len(set(got["recorder"])) == 2,
                         lambda: (pw.put(b"probe-f"), pa.put(b"probe-s")))
            assert str(agent.info.zid()) in {str(z) for z in world.info.peers_zid()}  # the direct link
            # ... and only the links it was given: agents never link to each other (no gossip)
            assert str(other.info.zid()) not in {str(z) for z in agent.info.peers_zid()}
            quiet = time.monotonic() + 0.3
            until(lambda: time.monotonic() > quiet, lambda: None)
            for k in got:
                got[k].clear()
            frames, setpoints = [b"f%d" % k for k in range(10)], [b"s%d" % k for k in range(10)]
            for f, s in zip(frames, setpoints):
                pw.put(f)
                pa.put(s)
            assert until(lambda: len(got["agent"]) >= 10 and len(got["world"]) >= 10 and len(got["recorder"]) >= 20, lambda: None)
            quiet = time.monotonic() + 0.5  # a second delivery, were there one, would come now
            until(lambda: time.monotonic() > quiet, lambda: None)
            assert got["agent"] == frames and got["world"] == setpoints
            assert sorted(got["recorder"]) == sorted(frames + setpoints)
            router.close()
            router = None
            got["agent"].clear()
            assert until(lambda: b"after" in got["agent"], lambda: pw.put(b"after"))  # world -> agent without the router
    finally:
        if router is not None:
            router.close()
