"""Receiving without Python callbacks: Zenoh's own channels, drained by the process's loop.

A Python callback runs on Zenoh's receive thread and needs the GIL; while the process's main thread is
busy (integrating physics, running a tracker) that thread waits for the GIL and the whole link stalls,
and with BLOCK congestion control the stall spreads back through the router to every publisher. Zenoh's
native FIFO/ring channels queue samples on the Rust side instead, so the receive path never waits on
Python.
"""

from __future__ import annotations

import atexit
import collections
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import zenoh

from mavswarm.wire import keys


def fifo(depth: int = 4096) -> zenoh.handlers.FifoChannel:
    """A bounded FIFO for what must not be lost (setpoints, recorder traffic)."""
    return zenoh.handlers.FifoChannel(depth)


def ring(depth: int = 8) -> zenoh.handlers.RingChannel:
    """Newest-wins: the oldest samples are dropped when full (sensor frames: only the newest matters)."""
    return zenoh.handlers.RingChannel(depth)


def drain(sub: zenoh.Subscriber, limit: int = 1_000_000) -> list[zenoh.Sample]:
    """Every sample waiting on ``sub`` (a subscriber declared with a channel), without blocking."""
    out = []
    while len(out) < limit:
        s = sub.try_recv()
        if s is None:
            break
        out.append(s)
    return out


@contextmanager
def observing(session: zenoh.Session, ns: str, who: str, data, tokens) -> Iterator[tuple[zenoh.Subscriber, zenoh.Subscriber]]:
    """Everything of namespace ``ns``, as the recorder and the live view take it: every key into the handler
    ``data``, every liveliness token (those already declared too) into ``tokens``, and this process's own token
    ``<ns>/alive/<who>`` while it listens; all undeclared on leaving."""
    sub = session.declare_subscriber(keys.everything(ns), data)
    live = session.liveliness().declare_subscriber(keys.alive_any(ns), tokens, history=True)
    token = session.liveliness().declare_token(f"{ns}/alive/{who}")
    try:
        yield sub, live
    finally:
        token.undeclare()
        live.undeclare()
        sub.undeclare()


_PUMPS: list[threading.Thread] = []
PUMP_EXIT_S = 2.0  # [s] at interpreter exit, how long the pumps get to end


@atexit.register
def _join_pumps() -> None:
    """Let every pump end before the interpreter does. Its session closed (``with``), so its ``recv()``
    raises and the thread returns; but a pump that was handed a sample just then is still on its way back
    into Python, and a daemon thread that takes the GIL during finalization is ended by pthread_exit, which
    unwinds through Zenoh's Rust frames and aborts the process ("FATAL: exception not rethrown", seen in a
    world whose agents still answered after its last tick)."""
    deadline = time.monotonic() + PUMP_EXIT_S
    for t in _PUMPS:
        t.join(max(deadline - time.monotonic(), 0.0))


class Pump:
    """A subscriber's channel emptied by a thread into a queue that the caller waits on with a timeout.

    Zenoh's ``recv()`` waits on the Rust side without holding the GIL but takes no timeout, and polling
    ``try_recv()`` between sleeps costs a wake-up (and a preempted agent) per poll. The thread ends when
    the session closes (``recv()`` then raises); until then ``recv()`` keeps the subscriber borrowed, so
    a pumped subscriber is not undeclared by hand: closing the session undeclares it.
    """

    def __init__(self, sub: zenoh.Subscriber, name: str, handler: Callable[[zenoh.Sample], None] | None = None):
        """``handler``: called with each sample in the pump's thread instead of queueing it (it must not
        block for long: the subscriber's channel fills meanwhile)."""
        self._q: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
        self._handler = handler
        thread = threading.Thread(target=self._run, args=(sub,), name=name, daemon=True)
        _PUMPS.append(thread)
        thread.start()

    def _run(self, sub: zenoh.Subscriber) -> None:
        while True:
            try:
                sample = sub.recv()
            except zenoh.ZError:  # the session closed
                return
            if self._handler is None:
                self._q.put(sample)
            else:
                self._handler(sample)

    def get(self, timeout: float) -> zenoh.Sample | None:
        """The next sample, waiting up to ``timeout`` seconds; None when none came."""
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self) -> list[zenoh.Sample]:
        """Every sample already waiting, without blocking."""
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out


class Inbox:
    """Samples of several subscribers for a thread that already waits on a file descriptor (the vehicle
    bridge's link reader): each subscriber's callback appends to a bounded deque and writes one byte to a
    pipe the thread polls with its own descriptors. One Python thread then serves the link and every
    subscription, instead of a pump thread per subscription handing each sample on (one vehicle's bridge:
    10.1 -> 9.6 % of a core by this alone, bench/vehicle_bridge.py).

    The callback is a Python callable, which zenoh-python runs in a Python thread of its own per
    subscriber (the default "indirect" callback), so Zenoh's network threads never wait for the GIL; the
    callback itself never blocks (a full deque drops its oldest sample, a full pipe means a wake-up is
    already due). What it costs is a thread hand-over per sample, as a pump does: the gain is the handlers
    running in the one thread that polls.
    """

    def __init__(self, depth: int = 16):
        self.fd, self._w = os.pipe()
        os.set_blocking(self.fd, False)
        os.set_blocking(self._w, False)
        self.depth = depth
        self._items: collections.deque = collections.deque(maxlen=depth)  # full: append drops the oldest
        self._closed = False
        self._wake_lock = threading.Lock()  # a late callback never writes to a descriptor closed (and reused)
        self.dropped = 0

    def callback(self, handler: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
        """The Zenoh callback that queues a sample for ``handler`` (called later by ``drain``)."""
        items, depth = self._items, self.depth

        def on_sample(sample: zenoh.Sample) -> None:
            if len(items) >= depth:  # (the count may miss one that a concurrent drain took meanwhile)
                self.dropped += 1
            items.append((handler, sample))
            # a byte for every sample, written after the append: whichever drain reads it either finds the
            # sample or is followed by a wake-up for it. (Skipping the write while a wake-up "is due" lost
            # wake-ups: a drain could clear that flag, read the byte of a sample it then handled, and leave
            # a later sample's callback believing the byte it needed was still in the pipe.)
            with self._wake_lock:
                if not self._closed:
                    try:
                        os.write(self._w, b"\0")
                    except BlockingIOError:  # full: the reader is woken anyway
                        pass

        return on_sample

    def drain(self) -> int:
        """Run the handler of every waiting sample, in arrival order, in the calling thread; how many ran."""
        try:
            while len(os.read(self.fd, 4096)) == 4096:  # every byte written before now: one read or a few
                pass
        except BlockingIOError:
            pass
        n = 0
        items = self._items
        while items:
            handler, sample = items.popleft()
            handler(sample)
            n += 1
        return n

    def close(self) -> None:
        with self._wake_lock:
            if self._closed:
                return
            self._closed = True
            os.close(self.fd)
            os.close(self._w)
