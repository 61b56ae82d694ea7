"""The live view against a client nobody here wrote: `mavswarm run --live PORT` serves the run on a Foxglove
WebSocket server, and the Foxglove WebSocket protocol's own client library (npm ``@foxglove/ws-protocol``,
in tests/js, decoding with protobufjs as the Foxglove app does) subscribes to every channel advertised during
the flight and decodes the messages with the schemas the server advertised: the scene, the frames, each
agent's tracks and status, the world's events and clock, the metrics as they are computed.

Skipped, with the reason, where node or the client library is not installed (`npm ci` in tests/js)."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import MAVSWARM, ROOT, free_port, leftover

JS = ROOT / "tests" / "js"


def _why_not() -> str | None:
    if shutil.which("node") is None:
        return "node is not installed"
    if not (JS / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
        return "the Foxglove client library is not installed (cd tests/js && npm ci)"
    return None


def _wait_listening(port: int, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        if proc.poll() is not None:
            raise AssertionError(f"the run exited {proc.returncode} before its live view listened: {proc.stderr.read()[-3000:]}")
        time.sleep(0.05)
    raise AssertionError(f"nothing listened on {port} within {timeout} s")


def test_a_foxglove_client_decodes_the_live_run(tmp_path, namespace, procs):
    why = _why_not()
    if why:
        pytest.skip(why)
    port = free_port()
    run = procs.start(["run", "--scenario", "exp4", "--agents", "3", "--duration", "30", "--mode", "realtime", "--live", str(port),
                       "--namespace", namespace, "--out", str(tmp_path / "run"), "--quiet"], stdout=subprocess.DEVNULL, text=True)
    _wait_listening(port, run, 120.0)
    # until the run's metrics come (from the run's start, which waits for agents that may compile first), at most 60 s
    r = subprocess.run(["node", str(JS / "client.js"), f"ws://127.0.0.1:{port}", "60", "/live/metrics"], cwd=JS,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    seen = json.loads(r.stdout.strip().splitlines()[-1])
    procs.stop_all()
    assert not seen["errors"], seen["errors"][:5]
    schemas = {c["topic"]: c["schemaName"] for c in seen["advertised"]}
    ns = namespace
    want = {f"{ns}/world/scene": "foxglove.SceneUpdate", f"{ns}/world/tf": "foxglove.FrameTransforms",
            f"{ns}/world/clock": "mavswarm.v1.Clock", f"{ns}/agent/0/status": "mavswarm.v1.AgentStatus",
            f"{ns}/agent/0/sensors": "mavswarm.v1.SensorFrame", f"{ns}/agent/0/setpoint": "mavswarm.v1.Setpoint"}
    for topic, schema in want.items():
        assert schemas.get(topic) == schema, (topic, schemas.get(topic), sorted(schemas))
    got = seen["decoded"]
    for topic in want:
        assert got.get(topic, {}).get("count", 0) > 0, (topic, {k: v["count"] for k, v in got.items()})
    scene = got[f"{ns}/world/scene"]["first"]
    assert len([e for e in scene["entities"] if e.get("spheres")]) >= 3  # the three MAVs drawn
    tracks = f"{ns}/live/agent/0/tracks"  # agent 0's tracks, in its own frame, which /tf places in the world
    assert schemas.get(tracks) == "foxglove.SceneUpdate" and got[tracks]["count"] > 0, sorted(schemas)
    # (protobufjs names the fields as the descriptor does: frame_id, not frameId)
    assert any(e["frame_id"] == "mav0/local" for e in got[tracks]["first"]["entities"])
    frames = {t["child_frame_id"] for t in got[f"{ns}/world/tf"]["first"]["transforms"]}
    assert {"mav0", "mav0/local"} <= frames, sorted(frames)
    metrics = got.get(f"{ns}/live/metrics", {})
    assert metrics.get("count", 0) > 0 and "collisions" in metrics["first"], metrics
    assert any(t.startswith(f"{ns}/alive/") and schemas[t] == "mavswarm.Liveliness" for t in schemas)
    assert leftover(namespace) == []


def test_view_names_a_port_it_cannot_serve_on(tmp_path, namespace):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = subprocess.run(MAVSWARM + ["view", "--port", str(port), "--namespace", namespace, "--connect", f"tcp/127.0.0.1:{free_port()}"],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"cannot serve on 127.0.0.1:{port}" in r.stderr, r.stderr[-2000:]
    assert Path(tmp_path).exists()


@pytest.mark.parametrize("form", ["packed", "a message a track"])
def test_the_view_draws_each_agents_tracks_in_its_own_frame_and_counts_a_malformed_status(namespace, monkeypatch, form):
    """LiveView alone (no server, no Zenoh): a status becomes the agent's tracks as spheres in mav<i>/local,
    every key a channel with its schema, a status that does not parse is counted, not drawn. The tracks packed
    as agents send them, or one message each as in older recordings."""
    import foxglove
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from mavswarm.recorder.live import LiveView
    from mavswarm.wire import pb

    ctx = foxglove.Context()
    got: list[tuple[str, bytes]] = []  # what the channels were given to log, in order
    view = LiveView(namespace, ctx)
    st = pb.AgentStatus(agent_id=2, tick=7)
    st.header.stamp_ns = 7_000_000
    if form == "packed":
        from mavswarm.wire import tracks

        tracks.put(st, np.array([1, 1]), np.array([3, 4]), np.array([[1.0, 0.25, 0.0], [-0.5, 0.25, 0.0]]), np.zeros((2, 3)))
    else:
        for x in (1.0, -0.5):
            t = st.tracks.add(id=1)
            t.p_rel_local.x, t.p_rel_local.y, t.p_rel_local.z = x, 0.25, 0.0
    monkeypatch.setattr(foxglove.Channel, "log", lambda self, msg, **kw: got.append((self.topic(), msg)))
    view.sample(f"{namespace}/agent/2/status", st.SerializeToString(), "mavswarm.v1.AgentStatus", 0)
    # nobody subscribed to the tracks: the channel is there (advertised), nothing drawn
    assert [topic for topic, _ in got] == [f"{namespace}/agent/2/status"] and f"{namespace}/live/agent/2/tracks" in view.channels
    got.clear()
    view.forwarded = 0
    monkeypatch.setattr(foxglove.Channel, "has_sinks", lambda self: True)  # a client subscribed
    view.sample(f"{namespace}/agent/2/status", st.SerializeToString(), "mavswarm.v1.AgentStatus", 1)
    view.sample(f"{namespace}/agent/2/status", b"\xff\xff\xff", "mavswarm.v1.AgentStatus", 2)
    assert [topic for topic, _ in got] == [f"{namespace}/agent/2/status", f"{namespace}/live/agent/2/tracks",
                                            f"{namespace}/agent/2/status"]
    scene = SceneUpdate.FromString(got[1][1])
    (e,) = scene.entities
    assert e.frame_id == "mav2/local" and [round(s.pose.position.x, 3) for s in e.spheres] == [1.0, -0.5]
    assert view.malformed == 1 and view.forwarded == 2
    assert view.channels[f"{namespace}/agent/2/status"].schema_name() == "mavswarm.v1.AgentStatus"


def test_a_view_that_computes_metrics_decodes_each_status_once(namespace, monkeypatch):
    """With a scenario the view computes the run's metrics: its observer decodes each status, and the tracks are
    drawn from that decode (not parsed a second time); a malformed status is still counted, not drawn."""
    import foxglove

    from mavswarm.recorder.live import LiveView
    from mavswarm.scenario import load
    from mavswarm.wire import pb, tracks

    calls = []
    real = tracks.of
    monkeypatch.setattr(tracks, "of", lambda st: calls.append(st.agent_id) or real(st))
    monkeypatch.setattr(foxglove.Channel, "has_sinks", lambda self: True)
    got: list[str] = []
    monkeypatch.setattr(foxglove.Channel, "log", lambda self, msg, **kw: got.append(self.topic()))
    view = LiveView(namespace, foxglove.Context(), load("exp4"))
    st = pb.AgentStatus(agent_id=1, tick=3)
    tracks.put(st, np.array([4]), np.array([5]), np.array([[0.5, 1.0, 0.0]]), np.zeros((1, 3)))
    view.sample(f"{namespace}/agent/1/status", st.SerializeToString(), "mavswarm.v1.AgentStatus", 0)
    assert calls == [1] and got == [f"{namespace}/agent/1/status", f"{namespace}/live/agent/1/tracks"]
    view.sample(f"{namespace}/agent/1/status", b"\xff\xff", "mavswarm.v1.AgentStatus", 1)
    assert view.malformed == 1 and view.observer.malformed == 1


def test_the_metrics_channel_is_made_before_a_client_can_connect(namespace, monkeypatch):
    """foxglove-sdk can refuse a client's subscription to a channel made while that client connects (seen with
    0.30: "attempted to subscribe to unknown channel"), and that client then never gets it. The view makes its
    metrics channel (and the observer behind it, which takes a while) before its server listens, so no client can
    connect in between."""
    import foxglove

    from mavswarm.recorder import live
    from mavswarm.scenario import load

    order: list[str] = []
    real = live.LiveView

    def view(*a, **kw):
        v = real(*a, **kw)
        order.append(f"view {v.metrics.topic()}")
        return v

    def server(**kw):
        order.append("server")
        raise OSError("stop here")  # main names the port it cannot serve on and returns before opening Zenoh

    monkeypatch.setattr(live.signal, "signal", lambda *a: None)  # (main's handlers would outlive the test in pytest)
    monkeypatch.setattr(live, "LiveView", view)
    monkeypatch.setattr(foxglove, "start_server", server)
    assert live.main(None, namespace, "127.0.0.1", 0, load("exp4")) == 2
    assert order == [f"view {namespace}/live/metrics", "server"]
