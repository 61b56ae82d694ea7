import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAVSWARM = [sys.executable, "-m", "mavswarm"]


def pytest_sessionstart(session):
    """Compile the Numba kernels once before any test starts agent and world processes (as `mavswarm run`
    does), so a fresh clone's first multi-process test does not compile them in every process at once."""
    from mavswarm.deploy.launcher import warm_up_kernels

    warm_up_kernels()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Procs:
    """Processes a test starts; all are killed at teardown, whatever happened."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []
        self.dirs: list[Path] = []  # scratch folders of what was started (a router's log): removed at teardown

    def scratch(self, prefix: str) -> Path:
        """A fresh folder, removed with the processes at teardown."""
        d = Path(tempfile.mkdtemp(prefix=prefix))
        self.dirs.append(d)
        return d

    def start(self, args, *, wrap: list[str] | None = None, **kw) -> subprocess.Popen:
        """`mavswarm ARGS` in a process group of its own (``wrap``: a command that runs it, e.g. ip netns exec)."""
        kw.setdefault("stdout", subprocess.DEVNULL)
        kw.setdefault("stderr", subprocess.PIPE)
        p = subprocess.Popen((wrap or []) + MAVSWARM + args, cwd=ROOT, start_new_session=True, stdin=subprocess.DEVNULL, **kw)
        self.procs.append(p)
        return p

    def stop_all(self, grace_s: float = 10.0):
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        deadline = time.monotonic() + grace_s
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            for f in (p.stdout, p.stderr):
                if f:
                    f.close()
        for d in self.dirs:
            shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def procs():
    pr = Procs()
    yield pr
    pr.stop_all()


@pytest.fixture
def namespace():
    return f"t{uuid.uuid4().hex[:10]}"


def wait_ready_line(p: subprocess.Popen, log: Path, timeout: float = 30.0) -> str:
    """Wait for a router's "ready" line in the file its stdout goes to (Zenoh logs there as long as it runs,
    so never to a pipe nobody drains); returns the file's text."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        text = log.read_text() if log.exists() else ""
        if "mavswarm router ready" in text:
            return text
        if p.poll() is not None:
            raise AssertionError(f"router exited {p.returncode}: {text} {p.stderr.read().decode() if p.stderr else ''}")
        time.sleep(0.02)
    raise AssertionError(f"router not ready within {timeout} s")


def start_router(procs: Procs, args: list[str] | None = None, log: Path | None = None) -> str:
    """Start a router (on a free loopback port unless ``args`` say otherwise) and wait for its ready line;
    returns the endpoint it listens on."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = log or procs.scratch("router") / "router.log"
    with open(log, "wb") as out:
        p = procs.start(["router", *(args or ["--listen", endpoint])], stdout=out)
    text = wait_ready_line(p, log)
    return text.split("listening on ", 1)[1].split(";", 1)[0] if args else endpoint


def newest(inbox, kind: str, parse, last=None, quiet_s: float = 1.0):
    """Drain ``inbox`` (a queue of (kind, payload)) until it stays empty for ``quiet_s``; the newest payload
    of ``kind`` parsed with ``parse``, or ``last`` when none came."""
    import queue

    try:
        while True:
            k, payload = inbox.get(timeout=quiet_s)
            if k == kind:
                last = parse(payload)
    except queue.Empty:
        return last


def leftover(tag: str) -> list[str]:
    """Processes whose command line holds ``tag``, and agents' fork servers and forked agents whose
    environment does (deploy.spawn puts the run's namespace and folder in ``MAVSWARM_RUN``: their command
    line is the server's, the same for every run)."""
    out = subprocess.run(["pgrep", "-af", tag], capture_output=True, text=True).stdout.splitlines()
    out = [line for line in out if "pgrep" not in line]
    pids = subprocess.run(["pgrep", "-f", "multiprocessing.forkserver"], capture_output=True, text=True).stdout.split()
    for pid in pids:
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        run = next((e[len(b"MAVSWARM_RUN="):].decode() for e in env if e.startswith(b"MAVSWARM_RUN=")), "")
        if tag in run:
            out.append(f"{pid} forked: MAVSWARM_RUN={run}")
    return out


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """`mavswarm ARGS` from the repository root, output captured as text."""
    return subprocess.run(MAVSWARM + list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def fly(out: Path, namespace: str, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    """`mavswarm run ARGS --out OUT --namespace NS --quiet`; asserts it completed, returns the process."""
    r = run_cli("run", *args, "--out", str(out), "--namespace", namespace, "--quiet", timeout=timeout)
    assert r.returncode == 0, r.stderr[-2000:]
    return r


@pytest.fixture(scope="session")
def exp4_run(tmp_path_factory):
    """One short recorded run (exp4, 3 agents, 3 s) shared by the tests that read it: (OUT, namespace, process)."""
    ns = f"t{uuid.uuid4().hex[:10]}"
    out = tmp_path_factory.mktemp("exp4") / "run"
    r = fly(out, ns, "--scenario", "exp4", "--agents", "3", "--duration", "3")
    return out, ns, r


@pytest.fixture
def small_disk(tmp_path):
    """A function that mounts a tmpfs of ``size_mb`` (a disk that fills in seconds) and returns its folder;
    all are unmounted at teardown. Skipped where mounting is not permitted (not root)."""
    if os.geteuid() != 0:
        pytest.skip("a small disk is a tmpfs mount: needs root")
    mounted: list[Path] = []

    def mount(size_mb: int) -> Path:
        where = tmp_path / f"disk{len(mounted)}"
        where.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(where)], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
        mounted.append(where)
        return where

    yield mount
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)
