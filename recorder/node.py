"""``mavswarm record``: every message under ``<ns>/**`` into one MCAP file, as it came."""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from recorder.mcap_writer import RunWriter
from wire import codec, keys
from wire.channel import drain, fifo

FLUSH_S = 1.0  # [s] at most this much is lost when the recorder is killed


def main(conf: zenoh.Config, ns: str, out: Path, meta: dict[str, str], attach: list[Path]) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    out.parent.mkdir(parents=True, exist_ok=True)
    with zenoh.open(conf) as session, RunWriter(out) as w:
        w.metadata("mavswarm.run", {**meta, "namespace": ns})
        for path in attach:
            w.attachment(path.name, path.read_bytes(), "application/toml", time.time_ns())
        sub = session.declare_subscriber(keys.everything(ns), fifo(1 << 16))
        token = session.liveliness().declare_token(f"{ns}/alive/recorder")
        print(f"mavswarm record: writing {w.active}", file=sys.stderr, flush=True)
        last_flush = time.monotonic()
        while True:
            batch = drain(sub)
            for s in batch:
                w.write(str(s.key_expr), s.payload.to_bytes(), codec.schema_of(s.encoding), time.time_ns(),
                        codec.unpack_seq(s.attachment))
            if time.monotonic() - last_flush >= FLUSH_S:
                w.flush()
                last_flush = time.monotonic()
            if stop.is_set() and not batch:
                break
            if not batch:
                time.sleep(0.01)
        token.undeclare()
        sub.undeclare()
        summary = {"file": str(out), "keys": len(w.counts), "messages": sum(c.received for c in w.counts.values()),
                   "gaps": sum(c.gaps for c in w.counts.values()), "undecodable": w.undecodable}
    print(json.dumps(summary), flush=True)
    return 0
