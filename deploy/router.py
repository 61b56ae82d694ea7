"""``mavswarm router``: a Zenoh session in router mode (no zenohd binary can be installed here).

Zenoh logs to the process's standard output. The router reads that output back through a pipe and writes
the log a person reads: Zenoh's warnings as they are (a session refused for its credentials and the
reason); one line per accepted session naming the peer's address and certificate subject; and, with
``--log-denied``, each distinct access-control denial (identity, address, message kind, key) once a second
with its count, instead of every decision Zenoh traces (~118 MB a minute of flight).
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys
import threading
import time
from collections import Counter

import zenoh

ACL_LOG = "zenoh::net::routing::interceptor::access_control=trace"
ACL_INFO = "zenoh::net::routing::interceptor::access_control=info"  # a session that matches no subject
# who connected from where: Zenoh says it at debug level, one line per session
ACCEPT_LOG = "zenoh_link_tls::unicast=debug,zenoh_transport::unicast::establishment::accept=debug"

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_TLS_ACCEPT = re.compile(r"Accepted TLS connection on \S+: (\S+)\. Common Name: ([^.\s]+)")
_LINK_ACCEPT = re.compile(r"New transport link accepted from ([0-9a-f]+) to [0-9a-f]+: .*?dst: (\w+/[^,\s]+)")
_DECISION = re.compile(r"(?:Using cached result: )?([0-9a-f]+)(?: on (\S+))? is (un)?authorized to (.+?) \((ingress|egress)\) on (\S+)$")
_CN = re.compile(r"CertCommonName\(([^)]*)\)")
_UNMATCHED = re.compile(r"([0-9a-f]+) did not match any configured ACL subject")


class LogCondenser:
    """Reads Zenoh's log lines (``feed``) and writes the router's (``out``): see the module's docstring.
    ``flush(now)`` writes the denials counted since the last flush; ``clock`` is injectable for tests."""

    def __init__(self, out, period_s: float = 1.0, clock=time.monotonic):
        self.out, self.period_s, self.clock = out, period_s, clock
        self.peer_of_addr: dict[str, str] = {}  # "127.0.0.1:33090" -> certificate common name
        self.addr_of_zid: dict[str, str] = {}
        self.cn_of_zid: dict[str, str] = {}
        self.denied: Counter = Counter()
        self.unmatched: list[str] = []  # sessions that match no identity of the policy, not reported yet
        self.last_flush = clock()

    def feed(self, line: str) -> None:
        plain = _ANSI.sub("", line.rstrip("\n"))
        if not plain.strip():
            pass  # the tick's wake-up (see _condense_stdout)
        elif "interceptor::access_control" in plain and "did not match any configured ACL subject" in plain:
            m = _UNMATCHED.search(plain)
            if m:
                self.unmatched.append(m.group(1))
        elif "interceptor::access_control" in plain:
            m = _DECISION.search(plain)
            if m:
                zid, subject, un, what, flow, key = m.groups()
                cn = _CN.search(subject or "")
                if cn:
                    self.cn_of_zid[zid] = cn.group(1)
                if un:
                    self.denied[(zid, what, flow, key)] += 1
            # every other decision, and the cache's chatter: not for a person
        elif "Accepted TLS connection" in plain:
            m = _TLS_ACCEPT.search(plain)
            if m:
                self.peer_of_addr[m.group(1)] = m.group(2)
        elif "New transport link accepted" in plain:
            m = _LINK_ACCEPT.search(plain)
            if m:
                zid, link = m.groups()
                addr = link.split("/", 1)[1]
                self.addr_of_zid[zid] = link
                cn = self.peer_of_addr.pop(addr, None)
                if cn is not None:
                    self.cn_of_zid[zid] = cn
                self.write(f"mavswarm router: session from {link}"
                           + (f" as {cn}" if cn is not None else "") + f" (zid {zid})")
        elif " DEBUG " in plain or " TRACE " in plain:
            pass  # the accept targets' other chatter
        else:
            self.write(line.rstrip("\n"))
        if self.clock() - self.last_flush >= self.period_s:
            self.flush()

    def flush(self) -> None:
        now = self.clock()
        span = now - self.last_flush
        self.last_flush = now
        for zid in self.unmatched:
            self.write(f"mavswarm router: refused {self._peer(zid)}: it matches no identity of the "
                       "access-control policy, everything it sends or asks for is denied")
        self.unmatched.clear()
        for (zid, what, flow, key), n in sorted(self.denied.items()):
            self.write(f"mavswarm router: denied {self._peer(zid)} {what} ({flow}) on {key}: "
                       f"{n} time{'s' if n != 1 else ''} in {span:.1f} s")
        self.denied.clear()

    def _peer(self, zid: str) -> str:
        """'agent-1 (tls/127.0.0.1:33090, zid …)', with what is known of the session."""
        return (f"{self.cn_of_zid.get(zid, 'an unknown identity')} "
                f"({self.addr_of_zid.get(zid, 'address unknown')}, zid {zid})")

    def write(self, text: str) -> None:
        self.out.write(text + "\n")
        self.out.flush()


def _condense_stdout() -> None:
    """Points fd 1 (where Zenoh's Rust logger writes) at a pipe read by a daemon thread that writes the
    condensed log to the real standard output, for as long as the process runs."""
    real = os.fdopen(os.dup(1), "w", buffering=1)
    r, w = os.pipe()
    os.dup2(w, 1)
    os.close(w)
    sys.stdout = os.fdopen(os.dup(1), "w", buffering=1)  # Python's prints go through the same pipe, in order
    cond = LogCondenser(real)

    def pump() -> None:
        with os.fdopen(r, "r", errors="replace") as src:
            while True:
                line = src.readline()
                if not line:
                    break
                cond.feed(line)
        cond.flush()

    def tick() -> None:  # denials are written within a second even when nothing else is logged
        while True:
            time.sleep(cond.period_s)
            if cond.denied or cond.unmatched:
                os.write(1, b"\n")  # an empty line wakes the pump, which flushes (and drops the line)

    threading.Thread(target=pump, name="router-log", daemon=True).start()
    threading.Thread(target=tick, name="router-log-tick", daemon=True).start()


def main(conf: zenoh.Config, listen: list[str], log_denied: bool = False) -> int:
    # Zenoh's warnings (a session refused for its credentials: the reason), who connected from where, and
    # with --log-denied every access-control decision, condensed (LogCondenser); RUST_LOG overrides
    if "RUST_LOG" not in os.environ:
        _condense_stdout()
    zenoh.init_log_from_env_or("warn," + ACCEPT_LOG + "," + (ACL_LOG if log_denied else ACL_INFO))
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
    sys.stdout.flush()
    return 0


def listen_endpoints(conf: zenoh.Config) -> list[str]:
    got = json.loads(conf.get_json("listen/endpoints"))
    return got.get("router", []) if isinstance(got, dict) else got
