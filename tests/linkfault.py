"""A lossy, slow radio link in user space, for kernels without netem (``CONFIG_NET_SCH_NETEM`` unset).

``python -m tests.linkfault --seed S tap A B`` creates two TAP devices ``A`` and ``B`` and carries every
Ethernet frame between them, in both directions, through the fault set on its standard input;
``python -m tests.linkfault udp LISTEN:TARGET ...`` does the same for UDP datagrams (a MAVLink link):

    loss=0.05 delay=0.1 jitter=0.03     each frame lost with probability 0.05, else delivered after
                                        0.1 +- 0.03 s (uniform; frames may overtake each other, as netem's do)
    clear                               a clean wire again (what is in flight still arrives)

Each line is answered with ``ok ...`` on standard output; ``ready`` comes first, once both devices exist
(for TAPs the caller then moves ``A`` into a namespace, enslaves ``B`` to a bridge and brings both up: a
TAP's file stays attached to its device wherever the device goes). When its standard input ends it prints
the frames carried and lost per direction and exits. Seeded: the same traffic loses the same frames.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import heapq
import os
import random
import selectors
import socket
import struct
import sys
import time

TUNSETIFF = 0x400454CA
IFF_TAP = 0x0002
IFF_NO_PI = 0x1000


def tap(name: str) -> int:
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TAP | IFF_NO_PI))
    return fd


class Fault:
    def __init__(self) -> None:
        self.loss = self.delay = self.jitter = 0.0

    def parse(self, line: str) -> str:
        words = line.split()
        if words == ["clear"]:
            self.loss = self.delay = self.jitter = 0.0
        else:
            fields = dict(w.split("=", 1) for w in words)
            unknown = set(fields) - {"loss", "delay", "jitter"}
            if unknown:
                raise ValueError(f"unknown fields {sorted(unknown)}; allowed: loss, delay, jitter")
            loss, delay, jitter = (float(fields.get(k, 0.0)) for k in ("loss", "delay", "jitter"))
            if not (0.0 <= loss <= 1.0 and delay >= 0.0 and 0.0 <= jitter <= delay):
                raise ValueError("need 0 <= loss <= 1 and 0 <= jitter <= delay")
            self.loss, self.delay, self.jitter = loss, delay, jitter
        return f"loss={self.loss} delay={self.delay} jitter={self.jitter}"


class Wire:
    """Frames in flight under the fault: lost, or due after their delay (seeded), per direction counted."""

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)
        self.fault = Fault()
        self.carried: dict[str, int] = {}
        self.lost: dict[str, int] = {}
        self.queue: list[tuple[float, int, object, bytes]] = []  # (due, order, deliver-to, frame)
        self.order = 0

    def send(self, direction: str, to: object, frame: bytes) -> None:
        f = self.fault
        if f.loss and self.rng.random() < f.loss:
            self.lost[direction] = self.lost.get(direction, 0) + 1
            return
        self.carried[direction] = self.carried.get(direction, 0) + 1
        delay = f.delay + (self.rng.uniform(-f.jitter, f.jitter) if f.jitter else 0.0)
        self.order += 1
        heapq.heappush(self.queue, (time.monotonic() + delay, self.order, to, frame))

    def timeout(self) -> float | None:
        return None if not self.queue else max(self.queue[0][0] - time.monotonic(), 0.0)

    def due(self):
        now = time.monotonic()
        while self.queue and self.queue[0][0] <= now:
            _, _, to, frame = heapq.heappop(self.queue)
            yield to, frame

    def control(self) -> bool:
        """One line from stdin applied and answered; False at its end (the caller is done)."""
        line = sys.stdin.readline()
        if not line:
            return False
        try:
            print(f"ok {self.fault.parse(line)}", flush=True)
        except ValueError as exc:
            print(f"error {exc}", flush=True)
        return True

    def report(self) -> str:
        return f"carried {self.carried}; lost {self.lost}"

    def run(self, sel: selectors.BaseSelector, take, put) -> None:
        """Until stdin ends: each readable source of ``sel`` drained by ``take(key)`` (which ``send``s what it
        read), each frame due delivered by ``put(to, frame)`` (one that cannot be, e.g. to a device not up
        yet, is dropped: a wire with nothing plugged in)."""
        sel.register(sys.stdin, selectors.EVENT_READ, None)
        print("ready", flush=True)
        while True:
            for key, _ in sel.select(self.timeout()):
                if key.data is None:
                    if not self.control():
                        return
                else:
                    take(key)
            for to, frame in self.due():
                with contextlib.suppress(OSError):
                    put(to, frame)


def run_tap(a: str, b: str, wire: Wire) -> None:
    fds = {"a": tap(a), "b": tap(b)}
    other = {"a": "b", "b": "a"}
    sel = selectors.DefaultSelector()
    for side, fd in fds.items():
        sel.register(fd, selectors.EVENT_READ, side)

    def take(key) -> None:
        while True:
            try:
                frame = os.read(fds[key.data], 65536)
            except OSError:  # nothing more now (EAGAIN), or the device is down
                return
            wire.send(f"{key.data}->{other[key.data]}", other[key.data], frame)

    wire.run(sel, take, lambda to, frame: os.write(fds[to], frame))


def run_udp(pairs: list[tuple[int, int]], wire: Wire) -> None:
    """Per pair: datagrams to 127.0.0.1:LISTEN go on to 127.0.0.1:TARGET from a port of the relay's own, and
    the answers back to whoever sent to LISTEN last."""
    sel = selectors.DefaultSelector()
    for listen, target in pairs:
        front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        front.bind(("127.0.0.1", listen))
        back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        back.bind(("127.0.0.1", 0))
        route = {"peer": None, "front": front, "back": back, "target": ("127.0.0.1", target)}
        for sock, side in ((front, "front"), (back, "back")):
            sock.setblocking(False)
            sel.register(sock, selectors.EVENT_READ, (side, route))

    def take(key) -> None:
        side, route = key.data
        while True:
            try:
                data, addr = key.fileobj.recvfrom(65536)
            except OSError:
                return
            if side == "front":
                route["peer"] = addr
                wire.send("out", (route["back"], route["target"]), data)
            elif route["peer"] is not None:
                wire.send("back", (route["front"], route["peer"]), data)

    wire.run(sel, take, lambda to, frame: to[0].sendto(frame, to[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    sub = ap.add_subparsers(dest="kind", required=True)
    t = sub.add_parser("tap", help="two TAP devices and the Ethernet frames between them")
    t.add_argument("a")
    t.add_argument("b")
    u = sub.add_parser("udp", help="UDP datagrams, LISTEN:TARGET per route (e.g. MAVLink autopilot <-> bridge)")
    u.add_argument("routes", nargs="+", metavar="LISTEN:TARGET")
    args = ap.parse_args()
    wire = Wire(args.seed)
    if args.kind == "tap":
        run_tap(args.a, args.b, wire)
    else:
        run_udp([tuple(int(x) for x in r.split(":")) for r in args.routes], wire)
    print(wire.report(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
