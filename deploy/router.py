"""``mavswarm router``: a Zenoh session in router mode (no zenohd binary can be installed here)."""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh


ACL_LOG = "zenoh::net::routing::interceptor::access_control=trace"


def main(conf: zenoh.Config, listen: list[str], log_denied: bool = False) -> int:
    # Zenoh's warnings (a session refused for its credentials: the peer's address and the reason) go to
    # stdout, the router's log; RUST_LOG overrides; --log-denied adds every access-control decision
    zenoh.init_log_from_env_or("warn" + ("," + ACL_LOG if log_denied else ""))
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


def listen_endpoints(conf: zenoh.Config) -> list[str]:
    got = json.loads(conf.get_json("listen/endpoints"))
    return got.get("router", []) if isinstance(got, dict) else got
