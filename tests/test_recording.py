"""`mavswarm run` records every key to MCAP; a third-party reader decodes it with the embedded schemas."""

import json
import subprocess
from collections import Counter

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from tests.conftest import MAVSWARM, ROOT, fly, leftover
from wire import pb


def test_run_records_every_key_with_embedded_schemas(tmp_path, namespace):
    out = tmp_path / "run"
    r = fly(out, namespace, "--scenario", "exp4", "--agents", "3", "--duration", "3")
    assert "0 gaps" in r.stdout
    path = out / "run.mcap"
    assert path.exists() and not (out / "run.mcap.active").exists()
    counts, last_seq, types = Counter(), {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            last_seq[channel.topic] = message.sequence
            types[channel.topic] = type(decoded)
            assert message.publish_time <= 3_100_000_000  # sim stamps, not wall time
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    expected = {f"{namespace}/world/{k}" for k in ("truth", "scene", "tf", "events", "clock")}
    expected |= {f"{namespace}/agent/{i}/{k}" for i in range(3) for k in ("sensors", "setpoint", "status")}
    assert set(counts) == expected
    # every publisher numbers its puts 1, 2, 3, ...: the last sequence number equals the count (0 lost)
    for topic, n in counts.items():
        assert last_seq[topic] == n, topic
    # decoded with classes built from the file's own FileDescriptorSets, not mavswarm's
    assert types[f"{namespace}/agent/0/setpoint"] is not pb.Setpoint
    assert types[f"{namespace}/agent/0/setpoint"].DESCRIPTOR.full_name == "mavswarm.v1.Setpoint"
    assert types[f"{namespace}/world/truth"].DESCRIPTOR.full_name == "foxglove.PosesInFrame"
    assert counts[f"{namespace}/world/truth"] == 91  # ticks 0..90, every tick
    assert meta["mavswarm.run"]["scenario"] == "exp4" and meta["mavswarm.run"]["agents"] == "3"
    assert "gaps=0" in meta["mavswarm.counts"][f"{namespace}/agent/1/sensors"]
    assert b"name = \"exp4\"" in attachments["scenario.toml"]
    assert leftover(namespace) == []
    live = json.loads((out / "metrics.json").read_text())
    assert live["collisions"] == 0

    # the same metrics from the file alone (timings aside: they come from the recorder's clock)
    a = subprocess.run(MAVSWARM + ["analyze", str(path), "--out", str(tmp_path / "an")], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert a.returncode == 0, a.stderr
    offline = json.loads((tmp_path / "an" / "metrics.json").read_text())
    for timing in ("wall_s", "rtf"):
        assert abs(offline.pop(timing) - live.pop(timing)) < 0.5 * live.get("sim_duration_s", 3)
    assert offline == live

    # a truncated file is refused with one clear line, never a traceback
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    a = subprocess.run(MAVSWARM + ["analyze", str(cut)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert a.returncode == 2 and "Traceback" not in a.stderr and "cut.mcap" in a.stderr
