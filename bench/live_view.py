"""Benchmark: what a live view costs the run. The same lockstep flight three ways, interleaved run by run so the
host's mood hits all alike: without a view, with ``--live`` and nobody watching, and with ``--live`` and a
Foxglove WebSocket client (npm @foxglove/ws-protocol, tests/js/client.js) subscribed to every channel for the
whole flight — and with a client that reads nothing (a slow viewer: its backlog fills, the server drops its
oldest). Prints each run's rtf, the medians and the ratios to the run without a view, the CPU model and the
host's steal. Not a test.

    .venv/bin/python bench/live_view.py [--scenario sim1] [--duration 20] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from lockstep_rtf import cpu_model, cpu_times, steal_percent  # noqa: E402 - found through the sys.path entry above

JS = ROOT / "tests" / "js"
STALL_JS = """
const { WebSocket } = require("ws");
const ws = new WebSocket(process.argv[1], ["foxglove.websocket.v1", "foxglove.sdk.v1"]);
let next = 1;
ws.on("message", (data, binary) => {
  if (binary) return;
  const m = JSON.parse(data.toString());
  if (m.op !== "advertise") return;
  ws.send(JSON.stringify({op: "subscribe", subscriptions: m.channels.map((c) => ({id: next++, channelId: c.id}))}));
  setTimeout(() => ws._socket.pause(), 500);
});
setInterval(() => {}, 1000);
"""  # subscribes to everything advertised, then stops reading: its socket fills, the server drops for it alone


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.02)
    raise SystemExit(f"no live view on {port}")


def one(kind: str, scenario: str, duration: float) -> tuple[float, float | None]:
    before = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        port = free_port()
        argv = [sys.executable, "-m", "mavswarm", "run", "--scenario", scenario, "--duration", str(duration), "--out", str(out),
                "--quiet"] + ([] if kind == "no view" else ["--live", str(port)])
        run = subprocess.Popen(argv, cwd=tmp, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        client = None
        if kind == "client":
            wait_port(port, run)
            client = subprocess.Popen(["node", str(JS / "client.js"), f"ws://127.0.0.1:{port}", "100000"], cwd=JS,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        elif kind == "stalled client":
            wait_port(port, run)
            client = subprocess.Popen(["node", "-e", STALL_JS, f"ws://127.0.0.1:{port}"], cwd=JS,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        err = run.communicate()[1]
        if client is not None:
            client.kill()
            client.wait()
        if run.returncode != 0:
            raise SystemExit(f"{kind}: run failed: {err[-1500:]}")
        m = json.loads((out / "metrics.json").read_text())
        return float(m["rtf"]), steal_percent(before, cpu_times())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="sim1")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    kinds = ("no view", "view, nobody watching", "client", "stalled client")
    print(f"# lockstep {a.scenario}, {a.duration:g} s sim, interleaved x {a.repeat}; {cpu_model()}")
    rtf: dict[str, list[float]] = {k: [] for k in kinds}
    steal: list[float] = []
    for k in range(a.repeat):
        for kind in kinds:
            r, s = one(kind, a.scenario, a.duration)
            rtf[kind].append(r)
            if s is not None:
                steal.append(s)
            print(f"run {k + 1} {kind}: rtf {r:.3f} (steal {s if s is None else f'{s:.1f}'} %)", flush=True)
    base = statistics.median(rtf["no view"])
    print("\n| run | rtf (median) | rtf (min..max) | ratio to no view |\n|---|---:|---:|---:|")
    for kind in kinds:
        med = statistics.median(rtf[kind])
        print(f"| {kind} | {med:.2f} | {min(rtf[kind]):.2f}..{max(rtf[kind]):.2f} | {med / base:.2f} |")
    print(f"\nhost steal {min(steal, default=0):.1f}..{max(steal, default=0):.1f} %")


if __name__ == "__main__":
    main()
