"""Recording: `mavswarm run` records every key; the recorder finalises on SIGTERM, splits, counts drops;
`recover` reads what a killed recorder left; a third-party reader decodes with the embedded schemas."""

import contextlib
import json
import os
import queue
import random
import shutil
import signal
import subprocess
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from mavswarm.deploy.launcher import MEASURED_KEYS
from mavswarm.recorder.mcap_writer import RunWriter, parse_counts
from mavswarm.recorder.node import EXIT_CUT
from mavswarm.recorder.reading import Recording, recording_paths
from mavswarm.recorder.recover import RecoverError, recover
from mavswarm.scenario import ScenarioError, load, parse_setting, with_settings
from mavswarm.wire import codec, pb, zconf
from tests.conftest import ROOT, leftover, run_cli, start_router


class JsonDecoderFactory(McapDecoderFactory):
    """What any MCAP tool does for a ``json`` channel (the liveliness channels)."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def read_all(path: Path):
    """(topic, sequence, publish_time, decoded) for every message, decoded with the file's own schemas only."""
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages():
            out.append((channel.topic, message.sequence, message.publish_time, decoded))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    return out, meta


def test_run_records_every_key_with_embedded_schemas(exp4_run, tmp_path):
    out, namespace, r = exp4_run
    assert "0 dropped, 0 gaps" in r.stdout
    path = out / "run.mcap"
    assert path.exists() and not (out / "run.mcap.active").exists()
    msgs, meta = read_all(path)
    counts, last_seq, types = Counter(), {}, {}
    for topic, seq, publish, decoded in msgs:
        counts[topic] += 1
        last_seq[topic] = seq
        types[topic] = type(decoded)
        if not topic.startswith(f"{namespace}/alive/"):
            assert publish <= 3_100_000_000  # sim stamps from the attachment, not wall time
    world = {f"{namespace}/world/{k}" for k in ("truth", "scene", "tf", "events", "clock")}
    agents = {f"{namespace}/agent/{i}/{k}" for i in range(3) for k in ("sensors", "setpoint", "status")}
    alive = {f"{namespace}/alive/{k}" for k in ("world", "launcher", "recorder", "agent/0", "agent/1", "agent/2")}
    epochs = {k for k in counts if k.startswith(f"{namespace}/alive/epoch/")}  # the world session's token
    assert set(counts) - epochs == world | agents | alive and len(epochs) == 1
    # every publisher numbers its puts 1, 2, 3, ...: the last sequence number equals the count (0 lost)
    for topic in world | agents:
        assert last_seq[topic] == counts[topic], topic
        c = parse_counts(meta["mavswarm.counts"][topic])
        assert c == {"received": counts[topic], "dropped": 0, "gaps": 0, "last_seq": counts[topic], "duplicates": 0}
    # decoded with classes built from the file's own FileDescriptorSets, not mavswarm's
    assert types[f"{namespace}/agent/0/setpoint"] is not pb.Setpoint
    assert types[f"{namespace}/agent/0/setpoint"].DESCRIPTOR.full_name == "mavswarm.v1.Setpoint"
    assert types[f"{namespace}/world/truth"].DESCRIPTOR.full_name == "foxglove.PosesInFrame"
    assert types[f"{namespace}/world/scene"].DESCRIPTOR.full_name == "foxglove.SceneUpdate"
    assert counts[f"{namespace}/world/truth"] == 91  # ticks 0..90, every tick
    assert [d for t, _, _, d in msgs if t == f"{namespace}/alive/agent/1"][0] == {"alive": True}
    run = meta["mavswarm.run"]
    assert run["scenario"] == "exp4" and run["agents"] == "3" and run["seed"] == "0" and run["namespace"] == namespace
    assert run["mavswarm_version"] and run["host"]
    # the scenario's [record] compression (default zstd) on every chunk, as MCAP's reader sees it
    assert run["compression"] == "zstd"
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert chunks and {c.compression for c in chunks} == {"zstd"}
    assert leftover(namespace) == []
    # the report `mavswarm run` writes next to metrics.json
    assert (out / "report.md").exists() and (out / "snapshots.png").stat().st_size > 10_000

    # the same metrics and report from the file alone (timings aside: they come from the recorder's clock)
    live = json.loads((out / "metrics.json").read_text())
    a = run_cli("analyze", str(path), "--out", str(tmp_path / "an"))
    assert a.returncode == 0, a.stderr
    offline = json.loads((tmp_path / "an" / "metrics.json").read_text())
    # wall_s: two clocks timing the same run agree to a margin any loaded machine meets; rtf is the sim
    # duration over it in both (a 3 s run at rtf 12 moves by 3 when the two wall times differ by 0.07 s)
    for m in (offline, live):
        assert m.pop("rtf") == pytest.approx(m["sim_duration_s"] / m["wall_s"], rel=0.01)
    assert abs(offline.pop("wall_s") - live.pop("wall_s")) < 0.5 * live.get("sim_duration_s", 3)
    for k in MEASURED_KEYS:  # the launcher's own measurement of its processes, not in the recording
        live.pop(k, None)
    assert offline == live
    report = (tmp_path / "an" / "report.md").read_text()
    for fig in ("neighbour_distance.png", "snapshots.png", "localization_error.png"):
        assert f"]({fig})" in report and (tmp_path / "an" / fig).stat().st_size > 5_000
    assert "| `collisions` | 0 |" in report

    # a truncated file is refused with one clear line that says what to do, never a traceback
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    a = run_cli("analyze", str(cut))
    assert a.returncode == 2 and "Traceback" not in a.stderr and "cut.mcap" in a.stderr and "recover" in a.stderr


# ---- the recorder on its own ---------------------------------------------------------------------


def _wait_token(session, key: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(str(r.ok.key_expr) == key for r in session.liveliness().get(key, timeout=1.0) if r.ok):
            return
    raise AssertionError(f"no liveliness token {key}")


def _start_recorder(procs, endpoint, namespace, out, *extra):
    p = procs.start(["record", "--out", str(out), "--connect", endpoint, "--namespace", namespace, *extra],
                    stdout=subprocess.PIPE)
    return p


def _publish(session, key: str, n: int, size: int = 200, period_s: float = 0.0, msg_type=pb.AgentStatus):
    """``n`` messages of about ``size`` bytes on ``key`` (sequence numbers 1..n, stamp k ms)."""
    pub = codec.declare(session, key, msg_type)
    t0 = time.perf_counter()
    for k in range(1, n + 1):
        msg = pb.AgentStatus(agent_id=k % 7)
        msg.header.stamp_ns = k * 1_000_000
        msg.header.frame_id = "x" * max(0, size - 20)
        pub.put(msg)
        if period_s:
            delay = t0 + k * period_s - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
    pub.undeclare()


@contextlib.contextmanager
def recorder_session(procs, namespace, out, *extra):
    """A router, a recorder on ``namespace`` writing ``out``, and a client session once the recorder is up."""
    endpoint = start_router(procs)
    rec = _start_recorder(procs, endpoint, namespace, out, *extra)
    with zenoh.open(zconf.make_config("client", [endpoint])) as s:
        _wait_token(s, f"{namespace}/alive/recorder")
        yield s, rec, endpoint


@contextlib.contextmanager
def witness(session, endpoint: str, namespace: str):
    """A second session counting what the router delivers to it under ``<namespace>/**``, known to the router
    before ``session`` publishes (a probe from ``session`` outside the namespace reached it). Once it has
    every message, so has the recorder's link: a loss after that is the recorder's own."""
    seen: queue.SimpleQueue = queue.SimpleQueue()
    probed = threading.Event()
    with zenoh.open(zconf.make_config("client", [endpoint])) as w:
        subs = [w.declare_subscriber(f"{namespace}/**", lambda _s: seen.put(1)),
                w.declare_subscriber(f"{namespace}-probe", lambda _s: probed.set())]
        deadline = time.monotonic() + 30
        while not probed.wait(0.05):
            assert time.monotonic() < deadline, "the witness's subscription never reached the router"
            session.put(f"{namespace}-probe", b"")

        def wait_for(n: int, timeout: float = 60.0) -> None:
            deadline = time.monotonic() + timeout
            got = 0
            while got < n:
                try:
                    got += seen.get(timeout=max(deadline - time.monotonic(), 0.01))
                except queue.Empty:
                    raise AssertionError(f"the router delivered {got} of {n} messages in {timeout} s") from None
        yield wait_for
        for sub in subs:
            sub.undeclare()


def _summary(p: subprocess.Popen) -> dict:
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err.decode()[-2000:]
    return json.loads(out.decode().strip().splitlines()[-1])


def test_sigterm_finalises_the_file_with_nothing_lost(procs, namespace, tmp_path):
    out = tmp_path / "rec.mcap"
    with recorder_session(procs, namespace, out) as (s, rec, endpoint), witness(s, endpoint, namespace) as delivered:
        for i in range(4):
            _publish(s, f"{namespace}/pub/{i}", 500, msg_type=pb.AgentStatus)
        # a publisher whose sequence numbers skip 3 and 4 (and 7..9), then 4 comes late (not lost after all) and
        # 6 a second time (a duplicate: it must not reset the count, or 11 would look like 4 lost): 4 lost
        for seq in (1, 2, 5, 6, 10, 4, 6, 11):
            s.put(f"{namespace}/holey", b"\x08\x01", encoding=codec.encoding_for(pb.AgentStatus),
                  attachment=codec.pack_seq(seq, seq), congestion_control=zenoh.CongestionControl.BLOCK)
        # SIGTERM once the router has delivered all 2008 (to the witness, so on the recorder's link too): what
        # has arrived but is still queued in the recorder is recorded, then the file closes
        delivered(2008)
        rec.send_signal(signal.SIGTERM)
        summary = _summary(rec)
    assert out.exists() and not out.with_name("rec.mcap.active").exists()
    msgs, meta = read_all(out)
    for i in range(4):
        seqs = [seq for t, seq, _, _ in msgs if t == f"{namespace}/pub/{i}"]
        assert seqs == list(range(1, 501))
        assert parse_counts(meta["mavswarm.counts"][f"{namespace}/pub/{i}"])["received"] == 500
    stamps = [p for t, _, p, _ in msgs if t == f"{namespace}/pub/0"]
    assert stamps == [k * 1_000_000 for k in range(1, 501)]  # publish_time = the message's sim stamp
    assert parse_counts(meta["mavswarm.counts"][f"{namespace}/holey"]) == {
        "received": 8, "dropped": 0, "gaps": 4, "last_seq": 11, "duplicates": 1}
    assert summary["messages"] >= 2000 and summary["dropped"] == 0 and summary["gaps"] == 4
    assert summary["duplicates"] == 1
    assert summary["lossy_keys"] == {f"{namespace}/holey": {"dropped": 0, "gaps": 4}}


def test_a_full_disk_cuts_the_recording_cleanly_and_a_restart_never_truncates_it(procs, namespace, small_disk):
    """On a 24 MiB disk with 8 MiB kept free, 40 MB of incompressible messages: the recorder stops writing
    before the disk is full, closes a complete file that says where it was cut (sim time) and why, prints it
    in a line its log (on that disk) still holds, and exits EXIT_CUT (not a crash: nothing to restart). A
    second recorder told to write the same file refuses and leaves it as it is."""
    disk = small_disk(24)
    out = disk / "run.mcap"
    rng = random.Random(7)
    scenario = disk.parent / "scenario.toml"
    scenario.write_text((ROOT / "mavswarm" / "scenarios" / "exp4.toml").read_text())
    with recorder_session(procs, namespace, out, "--min-free-mb", "8", "--attach", str(scenario), "--meta", "agents=3") as (
            s, rec, endpoint):
        pub = codec.declare(s, f"{namespace}/big", pb.AgentStatus)
        for k in range(1, 401):
            msg = pb.AgentStatus(agent_id=1)
            msg.header.stamp_ns = k * 10_000_000  # t = 0.01 k s
            msg.header.frame_id = "".join(rng.choices("abcdefghijklmnopqrstuvwxyz0123456789", k=100_000))
            pub.put(msg)
            if rec.poll() is not None:
                break
        pub.undeclare()
        stdout, stderr = rec.communicate(timeout=60)
        assert rec.returncode == EXIT_CUT, stderr.decode()[-2000:]
        again = _start_recorder(procs, endpoint, namespace, out, "--min-free-mb", "0")
        _, err2 = again.communicate(timeout=60)
    line = stderr.decode().strip().splitlines()[-1]
    assert line.startswith("mavswarm record: recording cut at t = ") and "--min-free-mb" in line, line
    summary = json.loads(stdout.decode().strip().splitlines()[-1])
    assert summary["cut"]["at_s"] > 0.5 and "8 MiB are kept free" in summary["cut"]["reason"]
    assert again.returncode == 2 and "exists" in err2.decode(), err2.decode()
    assert shutil.disk_usage(disk).free >= 7 << 20  # the margin held
    msgs, meta = read_all(out)  # complete and indexed: any MCAP reader opens it
    seqs = [seq for t, seq, _, _ in msgs if t == f"{namespace}/big"]
    assert seqs == list(range(1, len(seqs) + 1)) and 50 < len(seqs) < 400  # a prefix, nothing missing inside
    cut = meta["mavswarm.cut"]
    assert int(cut["stamp_ns"]) == seqs[-1] * 10_000_000 and "MiB free" in cut["reason"]
    a = run_cli("analyze", str(out), "--out", str(disk.parent / "an"))
    assert a.returncode == 0, a.stderr
    m = json.loads((disk.parent / "an" / "metrics.json").read_text())
    assert m["recording_cut"] == {"at_s": round(seqs[-1] * 0.01, 3), "reason": cut["reason"]}
    assert "The recording was cut at t = " in (disk.parent / "an" / "report.md").read_text()


def test_a_recorder_refuses_to_start_on_a_disk_without_room(procs, namespace, small_disk):
    disk = small_disk(24)
    (disk / "fill").write_bytes(os.urandom(20 << 20))
    r = run_cli("record", "--out", str(disk / "run.mcap"), "--connect", "tcp/127.0.0.1:9", "--namespace", namespace,
                "--min-free-mb", "8")
    assert r.returncode == EXIT_CUT and "not recording" in r.stderr and "--min-free-mb" in r.stderr, r.stderr
    assert list(disk.iterdir()) == [disk / "fill"]


def test_split_by_duration_and_a_full_queue_drops_and_counts(procs, namespace, tmp_path):
    endpoint = start_router(procs)
    split = tmp_path / "split.mcap"
    tiny = tmp_path / "tiny.mcap"
    ns2 = namespace + "b"
    r1 = _start_recorder(procs, endpoint, namespace, split, "--split-duration", "0.5")
    r2 = _start_recorder(procs, endpoint, ns2, tiny, "--queue-mb", "0.02")
    with zenoh.open(zconf.make_config("client", [endpoint])) as s:
        _wait_token(s, f"{namespace}/alive/recorder")
        _wait_token(s, f"{ns2}/alive/recorder")
        _publish(s, f"{namespace}/slow", 150, period_s=0.01, msg_type=pb.AgentStatus)  # 1.5 s
        _publish(s, f"{ns2}/burst", 3000, size=4000, msg_type=pb.AgentStatus)  # 12 MB at once
        r1.send_signal(signal.SIGTERM)
        r2.send_signal(signal.SIGTERM)
        s1, s2 = _summary(r1), _summary(r2)
    parts = [Path(p) for p in s1["files"]]
    assert len(parts) >= 3 and parts[0].name == "split_0.mcap"
    seqs = []
    total = 0
    for p in parts:
        msgs, meta = read_all(p)  # each part is a complete MCAP with its own schemas and metadata
        assert meta["mavswarm.run"]["namespace"] == namespace
        seqs += [seq for t, seq, _, _ in msgs if t == f"{namespace}/slow"]
        total += parse_counts(meta["mavswarm.counts"].get(f"{namespace}/slow", "received=0"))["received"]
    assert seqs == list(range(1, 151)) and total == 150
    # the parts read back as one recording, in log-time order (what analyze and replay use)
    rec = Recording.open(recording_paths(split))
    merged = [m for _, ch, m in rec.messages() if ch.topic == f"{namespace}/slow"]
    assert [m.sequence for m in merged] == list(range(1, 151)) and rec.topics[f"{namespace}/slow"] == 150
    assert [m.log_time for m in merged] == sorted(m.log_time for m in merged)
    # the 20 kB queue cannot hold a 12 MB burst: drops are counted per key, and they are not gaps
    lossy = s2["lossy_keys"].get(f"{ns2}/burst")
    assert lossy is not None and lossy["dropped"] > 0 and lossy["gaps"] == 0
    msgs, meta = read_all(tiny)
    c = parse_counts(meta["mavswarm.counts"][f"{ns2}/burst"])
    assert c["received"] + c["dropped"] == 3000 and c["received"] == sum(1 for t, *_ in msgs if t == f"{ns2}/burst")


def test_kill9_then_recover_keeps_all_but_the_last_second(procs, namespace, tmp_path):
    out = tmp_path / "run.mcap"
    with recorder_session(procs, namespace, out) as (s, rec, _):
        pub = codec.declare(s, f"{namespace}/steady", pb.AgentStatus)
        t0 = time.perf_counter()
        k = 0
        while time.perf_counter() - t0 < 3.0:
            k += 1
            msg = pb.AgentStatus(agent_id=1)
            msg.header.stamp_ns = k
            pub.put(msg)
            time.sleep(0.005)
        os.killpg(rec.pid, signal.SIGKILL)
        killed_ns = time.time_ns()
        rec.wait()
        pub.undeclare()
    active = out.with_name("run.mcap.active")
    assert active.exists() and not out.exists()
    with open(active, "rb") as f, pytest.raises(Exception):  # noqa: B017 - the mcap reader raises several kinds here
        _ = make_reader(f).get_summary().statistics  # what a killed writer leaves cannot be opened as it is
    r = run_cli("recover", str(active))
    assert r.returncode == 0, r.stderr
    assert "kept" in r.stdout and str(out) in r.stdout
    msgs, meta = read_all(out)
    steady = [(seq, p) for t, seq, p, _ in msgs if t == f"{namespace}/steady"]
    seqs = [s_ for s_, _ in steady]
    assert seqs == list(range(1, len(seqs) + 1))  # a prefix, in order, nothing missing inside it
    kept = int(r.stdout.split("kept ")[1].split()[0])
    assert kept == len(msgs)
    with open(out, "rb") as f:
        reader = make_reader(f)
        last_log = reader.get_summary().statistics.message_end_time
    assert killed_ns - last_log <= 1.0e9, f"lost {(killed_ns - last_log) * 1e-9:.2f} s"
    assert meta["mavswarm.recover"]["counts_recomputed"] == "true"
    assert parse_counts(meta["mavswarm.counts"][f"{namespace}/steady"])["gaps"] == 0
    # recovering again refuses to overwrite
    r = run_cli("recover", str(active))
    assert r.returncode == 2 and "exists" in r.stderr and "Traceback" not in r.stderr


def _sample_recording(path: Path, n: int = 600) -> Path:
    """A recording with many small chunks (a flush every 40 messages), attachments and metadata."""
    w = RunWriter(path, metadata={"mavswarm.run": {"scenario": "x"}}, attachments=[("a.toml", b"x = 1", "application/toml", 1)])
    for k in range(1, n + 1):
        msg = pb.AgentStatus(agent_id=k % 3)
        msg.header.stamp_ns = k
        w.write(f"ns/key{k % 3}", msg.SerializeToString(), "mavswarm.v1.AgentStatus", 1_000_000 * k, k, k)
        if k % 40 == 0:
            w.flush()
    w.liveliness("ns/alive/world", True, 5)
    w.close()
    return path


def test_the_chunks_are_compressed_as_asked_and_read_back_by_mcaps_reader(tmp_path):
    """``[record] compression`` / ``mavswarm record --compression``: lz4, zstd or none on every chunk (MCAP's own
    names for them: every reader knows them), the same messages read back; anything else is refused naming
    what is allowed, by the writer, the scenario and the command line."""
    sizes, read = {}, {}
    for name, in_file in (("lz4", "lz4"), ("zstd", "zstd"), ("none", "")):
        path = tmp_path / f"{name}.mcap"
        w = RunWriter(path, compression=name, chunk_size=4096)
        for k in range(1, 301):
            msg = pb.AgentStatus(agent_id=k % 3, step_time_us=float(k))
            msg.header.stamp_ns = k
            codec.extend_arrays(msg, patterns_p_body=np.random.default_rng(k).normal(size=(4, 3)))
            w.write(f"ns/key{k % 3}", msg.SerializeToString(), "mavswarm.v1.AgentStatus", 1_000_000 * k, k, k)
        w.close()
        with open(path, "rb") as f:
            reader = make_reader(f)
            chunks = reader.get_summary().chunk_indexes
            read[name] = [(c.topic, m.sequence, m.data) for _, c, m in reader.iter_messages()]
        assert len(chunks) > 5 and {c.compression for c in chunks} == {in_file}, name
        sizes[name] = path.stat().st_size
    assert read["lz4"] == read["zstd"] == read["none"] and len(read["none"]) == 300
    assert sizes["zstd"] < sizes["none"] and sizes["lz4"] < sizes["none"]
    with pytest.raises(ValueError, match="'gzip'.*zstd, lz4, none"):
        RunWriter(tmp_path / "bad.mcap", compression="gzip")
    assert not (tmp_path / "bad.mcap.active").exists()
    with pytest.raises(ScenarioError, match=r"compression.*zstd.*lz4.*none"):
        with_settings(load("exp4"), [parse_setting("record.compression=gzip")])
    r = run_cli("record", "--compression", "gzip", "--out", str(tmp_path / "x.mcap"))
    assert r.returncode == 2 and "--compression" in r.stderr and "lz4" in r.stderr


def test_truncated_at_any_offset_recovers_or_fails_clearly(tmp_path):

    src = _sample_recording(tmp_path / "full.mcap")
    data = src.read_bytes()
    rng = random.Random(0)
    cuts = sorted(set([0, 1, 7, 8, 9, 16, 17, 40, len(data) - 1, len(data) - 8, len(data)]
                      + [rng.randrange(len(data)) for _ in range(150)]))
    recovered = failed = 0
    best = 0
    for cut in cuts:
        part = tmp_path / f"cut{cut}.mcap.active"
        part.write_bytes(data[:cut])
        out = tmp_path / f"out{cut}.mcap"
        try:
            res = recover(part, out)
        except RecoverError as exc:
            assert str(part) in str(exc)
            failed += 1
            continue
        recovered += 1
        with open(out, "rb") as f:
            reader = make_reader(f)
            st = reader.get_summary().statistics
            assert st.message_count == res.messages
            seqs = [m.sequence for _, _, m in reader.iter_messages(log_time_order=False) if m.sequence]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        best = max(best, res.messages)
        part.unlink()
        out.unlink()
    assert recovered > 100 and failed >= 3
    assert best == 601  # the whole file (600 messages and a liveliness change) from the complete copy


def test_foxglove_layout_matches_what_a_recording_holds(exp4_run):
    """The shipped layout's topics exist in a recording; the scene and tf the 3D panel draws are consistent."""
    out, ns, _ = exp4_run
    layout = json.loads((ROOT / "docs" / "foxglove" / "mavswarm-layout.json").read_text())
    panels = layout["configById"]
    three_d = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert three_d["followTf"] == "world"
    msgs, _ = read_all(out / "run.mcap")
    topics = {t for t, *_ in msgs}
    named = set(three_d["topics"])
    for v in panels.values():
        for p in v.get("paths", []):
            named.add(p["value"].split('"')[1])
        if "topicPath" in v:
            named.add(v["topicPath"].split('"')[1])
    assert named and {t.replace("mavswarm/", f"{ns}/", 1) for t in named} <= topics
    frames = {"world"}
    for t, _, _, d in msgs:
        if t == f"{ns}/world/tf":
            frames |= {tr.child_frame_id for tr in d.transforms}
    # each MAV's body and its local frame (the agent's own, where the live view draws its tracks)
    assert frames == {"world", "mav0", "mav1", "mav2", "mav0/local", "mav1/local", "mav2/local"}
    scenes = [d for t, _, _, d in msgs if t == f"{ns}/world/scene"]
    last = scenes[-1]
    assert {e.frame_id for e in last.entities} == {"world"}
    mavs = [e for e in last.entities if e.id.startswith("mav")]
    assert len(mavs) == 3 and all(len(e.spheres) == 1 and len(e.lines) == 1 and len(e.lines[0].points) >= 10 for e in mavs)


def test_split_by_size_gives_complete_parts(tmp_path):
    w = RunWriter(tmp_path / "s.mcap", metadata={"mavswarm.run": {"scenario": "x"}}, split_bytes=20_000, chunk_size=4096)
    payload = random.Random(0).randbytes(1024)  # incompressible: the file grows by the payload
    for k in range(1, 201):
        w.write("ns/big", payload, "", 1_000 * k, k, k)
        if k % 10 == 0:
            w.flush()
    w.close()
    assert len(w.files) >= 3 and [p.name for p in w.files[:2]] == ["s_0.mcap", "s_1.mcap"]
    assert all(p.stat().st_size >= 20_000 for p in w.files[:-1])
    seqs = []
    for p in w.files:
        with open(p, "rb") as f:
            r = make_reader(f)
            seqs += [m.sequence for _, _, m in r.iter_messages()]
            assert {m.name for m in r.iter_metadata()} == {"mavswarm.run", "mavswarm.counts"}
    assert seqs == list(range(1, 201))


def test_the_ledger_tells_gaps_late_samples_duplicates_and_restarts_apart():
    """Sequence numbers as a lossy mesh delivers them: a late duplicate never resets the count (it once made
    the next sample look like thousands lost), a late sample takes its gap back, a restarted publisher
    (numbers far behind the newest) is counted afresh."""
    from mavswarm.recorder.node import Ledger

    led = Ledger()
    for seq in [*range(1, 101), 50, 50, *range(101, 201)]:  # two duplicates of 50
        led.see("k", seq)
    assert led.take() == {"k": [0, 0, 2]}
    for seq in (205, 203, 206):  # 201, 202, 204 missing; 203 late
        led.see("k", seq)
    assert led.take() == {"k": [0, 4 - 1, 0]}
    for seq in range(1, 4):  # the publisher started again from 1
        led.see("k", 10_000 + seq)
    led.take()
    for seq in (1, 2, 3):
        led.see("k", seq)
    assert led.take() == {} and led.last_seq["k"] == 3


def test_the_ledger_remembers_a_bounded_number_of_holes_however_long_a_key_keeps_losing():
    """A key that loses every other sample for a long flight (a router dropping sensor frames on the way to
    the recorder): every gap is counted, the numbers kept to take a late sample back stay within LATE_WINDOW
    of the newest (they grew to 4096 per key: +12 % of the recorder's RSS in 30 minutes), and a sample within
    the window still takes its gap back."""
    from mavswarm.recorder.node import LATE_WINDOW, Ledger

    led = Ledger()
    for seq in range(1, 200_001, 2):
        led.see("k", seq)
    assert led.take() == {"k": [0, 99_999, 0]}
    assert len(led.holes["k"]) <= 2 * LATE_WINDOW
    assert min(led.holes["k"]) > 199_999 - 2 * LATE_WINDOW
    led.see("k", 199_998 - 2 * (LATE_WINDOW // 4))  # late, within the window: not lost after all
    assert led.take() == {"k": [0, -1, 0]}


def _chunks(writer, ids: list[int], chunks: int, each: int = 2, t: int = 0) -> int:
    """``chunks`` chunks of the channels ``ids``, ``each`` messages per channel per chunk (a chunk per flush,
    as the recorder makes them); the last log time."""
    for _ in range(chunks):
        for _ in range(each):
            for ch in ids:
                t += 1000
                writer.add_message(ch, log_time=t, data=b"x" * 16, publish_time=t)
        writer.flush()
    return t


def test_chunk_indexes_wait_on_disk_and_the_file_comes_out_byte_for_byte_the_same(tmp_path):
    """mcap's writer keeps a chunk index (a dict of 100 channels' offsets, ~8 KiB) per chunk until the file
    closes; the recorder spools them beside the file: its memory stays flat over a long flight, and the
    file is the very bytes the writer alone makes, its summary read back by mcap's reader."""
    import io
    import tracemalloc

    from mcap.writer import Writer

    from mavswarm.recorder.mcap_writer import spool_chunk_indexes

    files = {}
    for spooled in (False, True):
        buf = io.BytesIO()
        w = Writer(buf)
        spool = spool_chunk_indexes(w, tmp_path) if spooled else None
        assert (spool is not None) == spooled  # (the writer is the one this module knows)
        w.start(profile="test", library="test")
        _chunks(w, [w.register_channel(f"k/{c}", "", 0) for c in range(100)], 300)
        w.finish()
        files[spooled] = buf.getvalue()
        if spool:
            assert len(spool) == 300
            spool.close()
    assert files[True] == files[False]
    summary = make_reader(io.BytesIO(files[True])).get_summary()
    assert len(summary.chunk_indexes) == 300 and len(summary.chunk_indexes[-1].message_index_offsets) == 100
    assert sum(1 for _ in make_reader(io.BytesIO(files[True])).iter_messages()) == 300 * 2 * 100

    growth = {}
    for spooled in (False, True):
        w = Writer(open(os.devnull, "wb"))
        spool = spool_chunk_indexes(w, tmp_path) if spooled else None
        w.start(profile="test", library="test")
        ids = [w.register_channel(f"k/{c}", "", 0) for c in range(100)]
        t = _chunks(w, ids, 20)  # the first minute: buffers, counts
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        _chunks(w, ids, 400, t=t)
        growth[spooled] = tracemalloc.get_traced_memory()[0] - before
        tracemalloc.stop()
        w.finish()
        if spool:
            spool.close()
    assert growth[False] > 400 * 4000, growth  # what the writer alone keeps: ~8 KiB a chunk
    assert growth[True] < 400 * 50, growth  # spooled: nothing per chunk (3.5 KB over the 400 here)
