"""``mavswarm router``: a Zenoh session in router mode (no zenohd binary can be installed here)."""

from __future__ import annotations

import signal
import sys
import threading

import zenoh


def main(conf: zenoh.Config, listen: list[str]) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"mavswarm router: error: cannot listen on {', '.join(listen)}: {exc}", file=sys.stderr)
        return 2
    with session:
        # the launcher waits for this line
        print(f"mavswarm router ready: listening on {', '.join(listen)}; zid {session.info.zid()}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0
