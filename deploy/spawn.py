"""Agent processes forked from one preloaded parent, so N agents share one copy of what they import.

Every agent imports the same numpy, scipy, filterpy, protobuf, Zenoh and the compiled Numba kernels: as
separate interpreters each holds its own ≈ 100 MB of private memory. Here the launcher starts one server
process with ``multiprocessing``'s forkserver (itself started by exec, as any child: the launcher's Zenoh
session is never inherited), the server imports :mod:`deploy.preload` once, and each agent is forked from
it. The pages the agents do not write stay shared (copy-on-write). Still one OS process per MAV, each
opening its own Zenoh session after the fork — no Zenoh session exists in the server, so nothing forks
after Zenoh started.

:class:`Forked` gives such a process the part of ``subprocess.Popen``'s interface the launcher uses
(``pid``, ``poll``, ``wait``, ``send_signal``, ``kill``, ``returncode``), so it is supervised, logged and
stopped like every other child.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os
import signal
import subprocess
import sys
from pathlib import Path

PRELOAD = ["mavswarm.deploy.preload"]


def _set_comm(name: str) -> None:
    """The process's name in ``top``/``ps -o comm`` (15 bytes), where the kernel has prctl; else nothing."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def _child(entry: str, argv: list[str], log: str | None, nice: int, name: str) -> None:
    """Runs in the forked process: ``entry`` ("module:function", the CLI's main) on ``argv``, as
    ``python -m mavswarm ARGV`` would run it."""
    os.setpgid(0, 0)  # as subprocess.Popen(process_group=0): Ctrl-C reaches the launcher, which stops us in order
    if nice:
        os.nice(nice)
    for fd, path in ((1, log), (2, None if log is None else str(Path(log).with_suffix(".err.log")))):
        target = os.open(path or os.devnull, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(target, fd)
        os.close(target)
    _set_comm(name)
    module, _, function = entry.partition(":")
    code = getattr(importlib.import_module(module), function)(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(code)


class Forked:
    """A process forked by the server, with the ``Popen`` methods the launcher needs."""

    stdout = None

    def __init__(self, proc: multiprocessing.process.BaseProcess):
        self._p = proc
        self.pid: int = proc.pid

    @property
    def returncode(self) -> int | None:
        return self._p.exitcode

    def poll(self) -> int | None:
        return self._p.exitcode

    @property
    def sentinel(self) -> int:
        """A descriptor that becomes readable when the process ends (multiprocessing's)."""
        return self._p.sentinel

    def wait(self, timeout: float | None = None) -> int:
        self._p.join(timeout)
        if self._p.exitcode is None:
            raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
        return self._p.exitcode

    def send_signal(self, sig: int) -> None:
        if self._p.exitcode is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class Spawner:
    """Starts the preloaded server on first use; ``start`` forks one agent from it.

    ``tag`` (the run's namespace and folder) goes into the server's environment as ``MAVSWARM_RUN``: the
    server and every agent forked from it carry it in /proc/PID/environ, so ``pgrep`` and tests can tell
    whose they are (their command line is the server's, the same for every run)."""

    def __init__(self, entry: str, tag: str = "") -> None:
        os.environ["MAVSWARM_RUN"] = tag  # read when the server starts, on the first start()
        self.entry = entry  # "module:function" each agent runs (the CLI's main: passed in, never imported here)
        self.ctx = multiprocessing.get_context("forkserver")
        self.ctx.set_forkserver_preload([*PRELOAD, entry.partition(":")[0]])  # the CLI's modules loaded before any fork

    def start(self, argv: list[str], log: Path | None, nice: int, name: str) -> Forked:
        p = self.ctx.Process(target=_child, args=(self.entry, argv, None if log is None else str(log), nice, name), name=name,
                             daemon=False)
        p.start()
        return Forked(p)

    @staticmethod
    def close() -> None:
        """Stop the server (after its agents) and wait for it: it would go by itself when this process
        exits, a moment later, and a caller that checks for leftovers must not see it."""
        from multiprocessing import forkserver

        stop = getattr(forkserver._forkserver, "_stop", None)
        if stop is not None:
            try:
                stop()
            except OSError:
                pass

    @staticmethod
    def server_pid() -> int | None:
        """The server's pid once it runs (its memory counts toward the swarm's), else None."""
        from multiprocessing import forkserver

        return getattr(forkserver._forkserver, "_forkserver_pid", None)


def supported() -> bool:
    return sys.platform.startswith("linux") and "forkserver" in multiprocessing.get_all_start_methods()
