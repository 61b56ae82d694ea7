"""Hand samples from Zenoh callbacks to the process's own loop without ever blocking the callback."""

from __future__ import annotations

import queue
from collections.abc import Callable
from typing import Any


class Inbox:
    """A bounded FIFO. ``push`` never blocks: when full, the item is dropped and counted."""

    def __init__(self, maxsize: int = 10000) -> None:
        self._q: queue.Queue[Any] = queue.Queue(maxsize)
        self.dropped = 0

    def push(self, item: Any) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def tagged(self, tag: str) -> Callable[[Any], None]:
        """A Zenoh callback that pushes ``(tag, sample)``."""
        return lambda sample: self.push((tag, sample))

    def get(self, timeout: float | None) -> Any | None:
        """The next item, or None after ``timeout`` seconds."""
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def get_nowait(self) -> Any | None:
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None


class Latest:
    """Newest-wins slot of depth ``depth``: older items are discarded (and counted) when newer ones arrive."""

    def __init__(self, depth: int = 1) -> None:
        self._q: queue.Queue[Any] = queue.Queue()
        self.depth = depth
        self.skipped = 0

    def push(self, item: Any) -> None:
        self._q.put_nowait(item)

    def get(self, timeout: float | None) -> Any | None:
        """The newest item (discarding older ones), or None after ``timeout`` seconds."""
        try:
            item = self._q.get(timeout=timeout)
        except queue.Empty:
            return None
        while True:
            try:
                newer = self._q.get_nowait()
            except queue.Empty:
                return item
            self.skipped += 1
            item = newer
