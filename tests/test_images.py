"""Image mode end to end: the world renders every camera, the agents fly on the patterns they detect."""

from __future__ import annotations

import json
import queue
import time

import cv2
import numpy as np
import pytest
import zenoh
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader

from mavswarm.perception import images
from mavswarm.scenario import load
from mavswarm.wire import codec, keys, pb, zconf
from mavswarm.world.sim import WorldSim
from tests.conftest import fly, free_port, leftover, newest, run_cli, start_router


def test_images_are_deterministic_and_independent_of_who_else_is_rendered():
    sc = load("exp4").with_overrides(agents=4, sensors="images")
    a, b = WorldSim(sc), WorldSim(sc)
    for sim in (a, b):
        for _ in range(10):
            sim.advance()
    ia = a.render()
    only = np.zeros(4, bool)
    only[2] = True
    ib = b.render(only)
    assert list(ib) == [2]
    assert all(np.array_equal(x, y) for x, y in zip(ia[2], ib[2]))
    assert len(ia[0]) == 6 and ia[0][0].shape == (640, 640) and ia[0][0].dtype == np.uint8  # the image-mode rig
    assert a.sense()[0].neighbours_body.shape == (0, 3)  # no detections from the world in image mode


def test_images_drawn_into_their_messages_are_the_images_rendered():
    """As the world sends raw images: each drawn straight into its camera's message (``RawBuffer``), used again
    tick after tick, a camera that sees nothing given its background image; the messages hold exactly the
    images a fresh render gives, every tick."""
    sc = load("exp4").with_overrides(agents=4, sensors="images")
    a, b = WorldSim(sc), WorldSim(sc)
    cam = sc.sensors.camera_model()
    bufs = [[images.RawBuffer(cam.width, cam.height, f"mav{i}/camera{c}") for c in range(6)] for i in range(4)]

    def then(i, shots):
        return [bytes(buf.message(s, a.rig.empty)) for buf, s in zip(bufs[i], shots)]

    for tick in range(12):
        sent = a.render(None, then, lambda i: [buf.pixels(a.stamp_ns) for buf in bufs[i]])
        want = b.render()
        for i in range(4):
            for c in range(6):
                assert sent[i][c] == images.serialized(want[i][c], "raw", a.stamp_ns, f"mav{i}/camera{c}"), (tick, i, c)
        for sim in (a, b):
            sim.advance()


def test_serialized_images_are_protobufs_own_bytes():
    """The world serializes a raw image by writing the message's other fields around the pixels (copied once):
    the bytes are protobuf's own, for every format, size, stamp and frame name."""
    rng = np.random.default_rng(4)
    for shape in ((640, 640), (3, 5), (1, 200)):
        img = rng.integers(0, 256, shape).astype(np.uint8)
        for fmt in ("raw", "jpeg", "png"):
            for stamp, frame in ((0, ""), (123_456_789_012, "mav3/camera2"), (5, "x" * 300)):
                assert images.serialized(img, fmt, stamp, frame, 75) == images.encode(img, fmt, stamp, frame, 75).SerializeToString()


def test_a_raw_buffer_holds_protobufs_own_bytes_frame_after_frame():
    """The world draws each raw image straight into its message (``RawBuffer``): whatever the stamp (its
    length changes the layout), the buffer's bytes are protobuf's own for the image drawn in it; what a frame
    does not draw over stays from the last one."""
    rng = np.random.default_rng(5)
    buf = images.RawBuffer(64, 48, "mav3/camera2")
    for stamp in (0, 5, 1_000_000_000, 1_000_000_007, 123_456_789_012, 123_456_789_012, 4, 0):
        img = rng.integers(0, 256, (48, 64)).astype(np.uint8)
        px = buf.pixels(stamp)
        assert px.shape == (48, 64) and px.dtype == np.uint8
        px[:] = img
        assert bytes(buf.data) == images.encode(img, "raw", stamp, "mav3/camera2").SerializeToString()
    kept = buf.pixels(0).copy()
    assert np.array_equal(buf.pixels(0), kept)  # same layout: the last frame's pixels are still there


def test_raw_images_parsed_in_place_as_protobuf_parses_them():
    """The agent takes a raw image's pixels where they lie in the received bytes: the same image, stamp and
    checks as protobuf's parse, whatever order the fields come in (another sender's), with unknown or repeated
    fields; what protobuf would refuse (cut short, garbage) is Malformed, never a crash."""
    cam = load("exp4").with_overrides(sensors="images").sensors.camera_model()
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, (cam.height, cam.width)).astype(np.uint8)
    canonical = images.serialized(img, "raw", 987_654_321, "mav2/camera4")
    head = images.RawImage(width=cam.width, height=cam.height, encoding="mono8", step=cam.width, frame_id="f")
    head.timestamp.FromNanoseconds(42)
    data_field = images.RawImage(data=img.tobytes()).SerializeToString()
    reordered = images.RawImage(frame_id="f").SerializeToString() + data_field + head.SerializeToString()
    unknown = b"\xa0\x06\x07" + reordered + b"\xad\x06\x01\x02\x03\x04"  # fields 100 (varint), 101 (fixed32)
    repeated = images.RawImage(data=b"old").SerializeToString() + reordered  # the last data field counts
    for payload in (canonical, reordered, unknown, repeated):
        got, stamp = images.decode_raw(payload, cam)
        want = images.RawImage.FromString(payload)
        assert np.array_equal(got, images.decode(want, cam)) and stamp == want.timestamp.ToNanoseconds()
    late = images.RawImage.FromString(canonical)
    late.timestamp.nanos = 2_000_000_000  # parsed by protobuf, refused by its conversion
    for bad in (canonical[:-20], canonical[:7], b"\xff" * 12, b"\x33\x01", b"\x00\x01",
                images.serialized(img[:10], "raw", 0, "f"), late.SerializeToString()):
        with pytest.raises(codec.Malformed):
            images.decode_raw(bad, cam)
    cut = rng.integers(0, len(canonical), 200)
    for k in cut:  # every truncation either parses as protobuf's does or is Malformed
        try:
            images.decode_raw(canonical[:k], cam)
        except codec.Malformed:
            continue
        raise AssertionError(f"{k} bytes of a {len(canonical)}-byte image decoded")
    for _ in range(3000):  # bytes of the head changed at random: an image or Malformed, nothing else
        b = bytearray(canonical)
        for p in rng.integers(0, 40, int(rng.integers(1, 4))):
            b[int(p)] = int(rng.integers(0, 256))
        try:
            images.decode_raw(bytes(b), cam)
        except codec.Malformed:
            pass


def test_image_messages_round_trip_and_bad_ones_are_malformed():
    cam = load("exp4").sensors.camera_model()
    img = (np.arange(480 * 480) % 251).astype(np.uint8).reshape(480, 480)
    for fmt in ("png", "raw"):
        msg = images.encode(img, fmt, 123, "mav0/camera0")
        back = images.decode(type(msg).FromString(msg.SerializeToString()), cam)
        assert np.array_equal(back, img) and msg.timestamp.ToNanoseconds() == 123
    jpg = images.decode(images.encode(img, "jpeg", 5, "f", 95), cam)
    assert jpg.shape == img.shape
    bad = [
        RawImage(width=480, height=480, encoding="rgb8", step=480, data=bytes(480 * 480)),
        RawImage(width=320, height=240, encoding="mono8", step=320, data=bytes(320 * 240)),
        RawImage(width=480, height=480, encoding="mono8", step=480, data=bytes(100)),
        CompressedImage(format="jpeg", data=b"\xff\xd8 not a jpeg"),
        CompressedImage(format="gif", data=b"GIF89a"),
        images.encode(np.zeros((240, 320), np.uint8), "png", 0, "f"),
        images.encode(np.zeros((480, 480), np.uint16).astype(np.uint8), "jpeg", 0, "f"),
    ]
    bad[-1] = CompressedImage(format="png", data=cv2.imencode(".png", np.zeros((480, 480), np.uint16))[1].tobytes())
    for msg in bad:
        with pytest.raises(codec.Malformed):
            images.decode(msg, cam)
    cal = images.calibration(cam, 7, "mav1/camera2")
    assert cal.width == 480 and cal.distortion_model == "plumb_bob" and len(cal.K) == 9 and cal.K[0] == pytest.approx(240.0)


def test_exp4_flies_on_its_cameras_and_the_recording_shows_them(tmp_path, namespace):
    """`mavswarm run --scenario exp4 --sensors images`: 10 MAVs, 12 s on rendered images and the detector
    (30 s took 5 minutes of CI at image mode's rtf ~0.1; the swarm settles in 3 s);
    collision-free, one component, neighbours within 2 m localized to <= 5 cm; the recording holds every
    camera as Foxglove images with calibrations, and analyze gives the same metrics from it."""
    out = tmp_path / "run"
    fly(out, namespace, "--scenario", "exp4", "--sensors", "images", "--duration", "12", timeout=1500)
    m = json.loads((out / "metrics.json").read_text())
    assert m["agents"] == 10 and m["sim_duration_s"] >= 11.9
    assert m["collisions"] == 0 and m["min_pair_distance_m"] > 0.4 and m["final_components"] == 1
    assert m["localization_rmse_2m_m"] is not None and m["localization_rmse_2m_m"] <= 0.05
    assert m["agent_bad_images"] == 0 and m["agent_missing_images"] == 0
    seen_topics, decoded, stamps, ticks, sends = set(), 0, {}, set(), 0
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(topics=[keys.camera(namespace, 3, c) for c in range(6)]
                                                              + [keys.camera_calibration(namespace, 3, 0), keys.sensors(namespace, 3)]):
            seen_topics.add(channel.topic)
            if channel.topic == keys.sensors(namespace, 3):  # a frame an agent did not answer in time is sent again,
                ticks.add(pb.SensorFrame.FromString(message.data).tick)  # its images too (with their next sequence numbers)
                sends += 1
            elif schema.name == "foxglove.CompressedImage":
                msg = CompressedImage.FromString(message.data)
                stamps.setdefault(msg.timestamp.ToNanoseconds(), set()).add(channel.topic)
                if decoded < 20:
                    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_GRAYSCALE)
                    assert img.shape == (640, 640)  # image mode's rig: 120 deg, 640 px
                    decoded += 1
    assert len(seen_topics) == 8 and decoded == 20
    # recorded by default: one image in 10 of each camera (by sequence number), whole frames of the rig; every
    # sensor frame
    assert len(ticks) >= 359 and len(ticks) / 10 - 2 <= len(stamps) <= sends / 10 + 2, (len(ticks), sends, len(stamps))
    assert all(len(v) == 6 for v in stamps.values())
    # the shipped Foxglove layout's image panel shows a camera this recording holds
    from pathlib import Path

    layout = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove" / "mavswarm-layout.json").read_text())
    image = next(v["imageMode"] for k, v in layout["configById"].items() if k.startswith("Image!"))
    with open(out / "run.mcap", "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    for t in (image["imageTopic"], image["calibrationTopic"]):
        assert t.replace("mavswarm/", f"{namespace}/", 1) in topics
    r = run_cli("analyze", str(out / "run.mcap"), "--out", str(tmp_path / "again"), timeout=600)
    assert r.returncode == 0, r.stderr
    again = json.loads((tmp_path / "again" / "metrics.json").read_text())
    for k in ("collisions", "min_pair_distance_m", "localization_rmse_m", "localization_rmse_2m_m", "final_components"):
        assert again[k] == m[k], k
    assert (tmp_path / "again" / "detector_range_error.png").is_file()
    assert leftover(namespace) == []


def test_bad_camera_messages_are_counted_and_dropped(procs, namespace):
    """Garbage, a wrong size, a wrong encoding and another depth on agent 0's camera keys: counted in its
    status, dropped, and the agent keeps flying on the world's images."""
    endpoint = start_router(procs)
    common = ["--connect", endpoint, "--namespace", namespace]
    world = procs.start(["world", "--scenario", "exp4", "--agents", "2", "--duration", "3", "--sensors", "images",
                         "--await", "tester"] + common)
    for i in range(2):
        procs.start(["agent", "--id", str(i), "--scenario", "exp4", "--agents", "2", "--sensors", "images"] + common)
    inbox: queue.Queue = queue.Queue()
    with zenoh.open(zconf.make_config("client", [endpoint])) as s:
        subs = [s.declare_subscriber(keys.status(namespace, 0), lambda smp: inbox.put(("status", smp.payload.to_bytes()))),
                s.declare_subscriber(keys.events(namespace), lambda smp: inbox.put(("event", smp.payload.to_bytes())))]
        token = s.liveliness().declare_token(f"{namespace}/alive/tester")
        injected, last = False, None
        while True:
            kind, payload = inbox.get(timeout=300)
            if kind == "event":
                if pb.WorldEvent.FromString(payload).kind == pb.EVENT_KIND_RUN_FINISHED:
                    break
                continue
            last = pb.AgentStatus.FromString(payload)
            if last.tick >= 15 and not injected:
                injected = True
                key = keys.camera(namespace, 0, 1)
                raw = codec.encoding_for(RawImage)
                comp = codec.encoding_for(CompressedImage)
                s.put(key, b"\x00garbage\xff", encoding=comp)
                s.put(key, RawImage(width=32, height=32, encoding="mono8", step=32, data=bytes(1024)).SerializeToString(), encoding=raw)
                bgr = RawImage(width=480, height=480, encoding="bgr8", step=1440, data=bytes(480 * 1440))
                s.put(key, bgr.SerializeToString(), encoding=raw)
                s.put(key, images.encode(np.zeros((100, 100), np.uint8), "jpeg", 0, "x").SerializeToString(), encoding=comp)
                s.put(keys.camera(namespace, 0, 9), images.encode(np.zeros((480, 480), np.uint8), "png", 0, "x").SerializeToString(),
                      encoding=comp)  # no camera 9 on this rig
                cam = load("exp4").with_overrides(sensors="images").sensors.camera_model()
                for fmt, enc in (("raw", raw), ("jpeg", comp)):  # the rig's size, a stamp protobuf parses but will not convert
                    late = images.encode(np.zeros((cam.height, cam.width), np.uint8), fmt, 0, "x")
                    late.timestamp.nanos = 2_000_000_000
                    s.put(key, late.SerializeToString(), encoding=enc)
        last = newest(inbox, "status", pb.AgentStatus.FromString, last)
        token.undeclare()
        for sub in subs:
            sub.undeclare()
    assert world.wait(timeout=60) == 0
    assert injected and last.rx_bad_images == 7 and last.tick >= 80 and last.missing_images == 0, \
        (injected, last.rx_bad_images, last.tick, last.missing_images)


def test_an_image_mode_recording_with_every_image_replays_into_a_fresh_agent_bit_for_bit(tmp_path, namespace, procs):
    """`[record] camera_every = 1` records every camera image: replaying agent 0's sensor frames and images
    into a fresh `mavswarm agent` (the world absent) re-runs its detector, localization and rules on the
    recorded pixels and gives the recorded setpoints, bit for bit. By default (one image in 10) the same
    run records every 10th frame of each camera, whole frames of every rig."""
    import threading

    out = tmp_path / "run"
    # 320 x 320 images (100 kB): the recorder's zstd keeps ~100 MB/s on this host, and the world now renders
    # three MAVs' 640 x 640 images (7 MB a tick) at about real time, faster than that (images dropped, counted)
    fly(out, namespace, "--scenario", "exp4", "--sensors", "images", "--agents", "3", "--duration", "3",
        "--set", "record.camera_every=1", "--set", "sensors.image_px=320", timeout=600)
    path = out / "run.mcap"
    recorded, n_images = {}, 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        for _, channel, message in reader.iter_messages(topics=[keys.setpoint(namespace, 0)]
                                                        + [keys.camera(namespace, 0, c) for c in range(6)]):
            if channel.topic == keys.setpoint(namespace, 0):
                sp = pb.Setpoint.FromString(message.data)
                recorded[sp.header.stamp_ns] = (sp.accel.x, sp.accel.y, sp.accel.z)
            else:
                n_images += 1
    assert len(recorded) > 60 and n_images >= 6 * len(recorded)  # every image of every frame
    endpoint = start_router(procs)
    got: dict[int, tuple] = {}
    done = threading.Event()
    with zenoh.open(zconf.make_config("client", [endpoint])) as s:
        def on_setpoint(smp):
            m = pb.Setpoint.FromString(smp.payload.to_bytes())
            got.setdefault(m.header.stamp_ns, (m.accel.x, m.accel.y, m.accel.z))
            if set(recorded) <= set(got):
                done.set()

        s.declare_subscriber(keys.setpoint(namespace, 0), on_setpoint)
        seen = threading.Event()
        s.liveliness().declare_subscriber(keys.alive_agent(namespace, 0), lambda smp: seen.set(), history=True)
        procs.start(["agent", "--id", "0", "--scenario", str(out / "scenario.toml"), "--agents", "3", "--every-frame",
                     "--connect", endpoint, "--namespace", namespace])
        assert seen.wait(60), "the agent did not come up"
        r = run_cli("replay", str(path), "--connect", endpoint, "--topics", keys.sensors(namespace, 0),
                    keys.camera_any(namespace, 0), timeout=300)
        assert r.returncode == 0, r.stderr
        assert done.wait(30), f"{len(set(recorded) - set(got))} of {len(recorded)} recorded setpoints not answered"
    assert {t: got[t] for t in recorded} == recorded  # bit for bit: the same pixels, the same detections and rules


def test_raw_images_go_through_shared_memory_and_a_full_pool_falls_back_to_the_socket():
    """Two sessions of this host that take shared memory (``make_config(shared_memory=True)``: no implicit
    per-session pools): a raw image put from the world's pool arrives as a Zenoh shared-memory buffer, the same
    bytes; a pool with no room left puts the next image by socket, counted, and nothing is lost."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    a = zconf.make_config("peer", None, [ep], shared_memory=True)
    assert json.loads(a.get_json("transport/shared_memory/enabled")) is True
    assert json.loads(a.get_json("transport/shared_memory/transport_optimization/enabled")) is False
    assert json.loads(zconf.make_config("peer", None, [ep]).get_json("transport/shared_memory/enabled")) is False
    b = zconf.make_config("peer", [ep], None, shared_memory=True)
    from zenoh import shm

    img = (np.arange(640 * 640) % 253).astype(np.uint8).reshape(640, 640)
    msg = images.encode(img, "raw", 9, "mav0/camera0")
    size = msg.ByteSize()
    pool = shm.ShmProvider.default_backend(size + 4096)  # room for one image
    with zenoh.open(a) as sa, zenoh.open(b) as sb:
        got: queue.Queue = queue.Queue()
        sub = sb.declare_subscriber("t/img", lambda s: got.put((s.payload.as_shm() is not None, s.payload.to_bytes())))
        pub = codec.declare(sa, "t/img", RawImage)
        deadline = time.monotonic() + 20
        while True:  # before the sessions are linked a put goes nowhere: put until one arrives
            pub.put(msg, 9)
            try:
                got.get(timeout=0.2)
                break
            except queue.Empty:
                assert time.monotonic() < deadline, "the sessions never linked"
        held = codec.shm_buffer(pool, b"x" * size)  # the pool's one buffer taken: no room for an image
        assert held is not None and codec.shm_buffer(pool, msg.SerializeToString()) is None
        pub.put(msg, 9, pool)
        in_shm, data = got.get(timeout=10)
        assert not in_shm and pub.shm_misses == 1  # by socket, counted
        del held
        pub.put(msg, 9, pool)
        in_shm, data = got.get(timeout=10)
        assert in_shm and pub.shm_misses == 1
        assert np.array_equal(images.decode(RawImage.FromString(data), load("exp4").with_overrides(sensors="images")
                                            .sensors.camera_model()), img)
        sub.undeclare()


def test_image_mode_with_raw_images_flies_over_shared_memory_and_records_jpeg(tmp_path, namespace):
    """`--set sensors.image_format=raw`: the launcher has every process take shared memory, the world puts its
    images from its pool (its summary says how many went by socket), the agents miss none, and the recording
    keeps one image in 10 as JPEG (`[record] camera_jpeg`) of the rig's size."""
    out = tmp_path / "run"
    fly(out, namespace, "--scenario", "exp4", "--agents", "3", "--duration", "2", "--sensors", "images",
        "--set", "sensors.image_format=raw", timeout=600)
    m = json.loads((out / "metrics.json").read_text())
    assert m["agent_bad_images"] == 0 and m["agent_missing_images"] == 0 and m["collisions"] == 0
    assert "images in shared memory" in (out / "logs" / "world.err.log").read_text()
    kinds, shapes = set(), set()
    with open(out / "run.mcap", "rb") as f:
        for schema, _, message in make_reader(f).iter_messages(topics=[keys.camera(namespace, 1, c) for c in range(6)]):
            kinds.add(schema.name)
            img = cv2.imdecode(np.frombuffer(CompressedImage.FromString(message.data).data, np.uint8), cv2.IMREAD_GRAYSCALE)
            shapes.add(img.shape)
    assert kinds == {"foxglove.CompressedImage"} and shapes == {(640, 640)}
    assert leftover(namespace) == []


def test_a_raw_image_recorded_as_jpeg_keeps_its_stamp_and_frame_and_junk_is_kept_as_it_came():
    img = (np.arange(64 * 48) % 200).astype(np.uint8).reshape(48, 64)
    raw = images.encode(img, "raw", 12345, "mav2/camera4").SerializeToString()
    jpg = CompressedImage.FromString(images.raw_to_jpeg(raw, 90))
    assert jpg.format == "jpeg" and jpg.frame_id == "mav2/camera4" and jpg.timestamp.ToNanoseconds() == 12345
    assert np.abs(cv2.imdecode(np.frombuffer(jpg.data, np.uint8), cv2.IMREAD_GRAYSCALE).astype(int) - img).max() < 12
    assert images.raw_to_jpeg(b"\xff\x00 junk", 75) is None
    assert images.raw_to_jpeg(RawImage(width=4, height=4, encoding="rgb8", step=12, data=bytes(48)).SerializeToString(), 75) is None


def test_the_world_does_not_make_a_pool_larger_than_dev_shm_can_hold(monkeypatch, tmp_path):
    """A POSIX segment larger than its file system kills its writer with SIGBUS (a container's /dev/shm is
    64 MB by default): the world then sends its raw images by socket, and says so."""
    from mavswarm.world import node as world_node

    class Tiny:
        f_bavail, f_frsize = 16, 4096  # 64 kB free

    monkeypatch.setattr(world_node.os, "statvfs", lambda path: Tiny())
    assert world_node._image_pool(10 << 20) is None
