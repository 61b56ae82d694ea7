"""Receiving without Python callbacks: Zenoh's own channels, drained by the process's loop.

A Python callback runs on Zenoh's receive thread and needs the GIL; while the process's main thread is
busy (integrating physics, running a tracker) that thread waits for the GIL and the whole link stalls,
and with BLOCK congestion control the stall spreads back through the router to every publisher. Zenoh's
native FIFO/ring channels queue samples on the Rust side instead, so the receive path never waits on
Python.
"""

from __future__ import annotations

import zenoh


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
