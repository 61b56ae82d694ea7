"""The router unit `mavswarm deploy render` writes, run by a real systemd: SIGKILLed, systemd's ``Restart=``
starts it again and a client with its rendered mutual-TLS config reaches it; ``systemctl stop`` ends it
cleanly (its ``KillSignal=SIGINT``).

systemd runs as PID 1 of a PID, mount and cgroup namespace of the test's own (``unshare``), managing this
one unit: nothing of the machine's boot (no ``sysinit.target``), its /run a tmpfs of its own. The unit runs
with its rendered hardening (read-only system, private /tmp and devices, its own user namespace, the
system-call filter, no capabilities); the test's drop-in changes only what this machine needs:

- ``DefaultDependencies=no``: this systemd manages one unit, not a machine;
- ``DynamicUser=no``: on this VM systemd 252 hands ``LoadCredential=`` files to no service user but root
  (a plain ``User=nobody`` unit cannot open its credentials directory either), so the unit runs as root in
  its own user namespace (``PrivateUsers=yes``) with no capabilities;
- ``ProtectHome=tmpfs`` with ``BindReadOnlyPaths=`` of the Python, the checkout and the host folder: the
  test's Python lives under /root and the checkout may be under /tmp, where a real install puts neither;
- the output to a file the test reads (no journald here).

Skipped, with the reason, where systemd or namespaces are not to be had (not root, no systemd binary)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from mavswarm.wire import zconf
from tests.conftest import ROOT, free_port, run_cli

SYSTEMD = next((p for p in ("/usr/lib/systemd/systemd", "/lib/systemd/systemd", "/usr/bin/systemd") if Path(p).exists()), None)
INV = """\
version = 1
namespace = "{ns}"
scenario = "exp4"
port = {port0}

[[host]]
name = "ground"
address = "127.0.0.1"
world = true
recorder = true

[[host]]
name = "mav-a"
address = "127.0.0.1"
port = {port1}
agents = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
"""


def _why_not() -> str | None:
    if os.geteuid() != 0:
        return "not root: systemd cannot be PID 1 of a namespace"
    if SYSTEMD is None:
        return "no systemd binary on this machine"
    for tool in ("unshare", "nsenter"):
        if shutil.which(tool) is None:
            return f"{tool} (util-linux) is not installed"
    r = subprocess.run(["unshare", "--pid", "--fork", "--mount", "--cgroup", "true"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot make PID, mount and cgroup namespaces here: {r.stderr.strip()}"
    return None


def _cgroups() -> set[Path]:
    return {p for p in Path("/sys/fs/cgroup").glob("*/**") if p.is_dir()}


class Systemd:
    """systemd as PID 1 of namespaces of its own, managing the units given; ``ctl`` runs systemctl in them."""

    def __init__(self, folder: Path, units: dict[str, str], start: str):
        self.folder = folder
        boot = folder / "boot.sh"
        lines = ["#!/bin/sh", "set -eu", "mount --make-rprivate /", "mount -t tmpfs -o mode=755 tmpfs /run",
                 "mkdir -p /run/systemd/system"]
        for name, text in units.items():
            src = folder / "units" / name
            src.parent.mkdir(parents=True, exist_ok=True)
            src.write_text(text)
            lines += [f"mkdir -p {(Path('/run/systemd/system') / name).parent}", f"cp {src} /run/systemd/system/{name}"]
        lines += ["export container=other", f"exec {SYSTEMD} --system --unit={start} --log-target=null"]
        boot.write_text("\n".join(lines) + "\n")
        boot.chmod(0o755)
        self.before = _cgroups()
        # --kill-child: should the test die, the namespace's PID 1 dies with it, and everything in it
        self.proc = subprocess.Popen(["unshare", "--pid", "--kill-child", "--mount", "--mount-proc", "--cgroup", str(boot)],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     start_new_session=True)
        self.pid = self._child()

    def _child(self) -> int:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            for task in Path(f"/proc/{self.proc.pid}/task").glob("*"):
                with contextlib.suppress(OSError):
                    kids = (task / "children").read_text().split()
                    if kids:
                        return int(kids[0])
            if self.proc.poll() is not None:
                raise AssertionError(f"systemd did not start: {self.proc.stderr.read().decode()}")
            time.sleep(0.02)
        raise AssertionError("systemd did not start within 20 s")

    def ctl(self, *args: str) -> str:
        r = subprocess.run(["nsenter", "-t", str(self.pid), "-m", "-p", "systemctl", *args],
                           capture_output=True, text=True, timeout=30)
        return r.stdout

    def show(self, unit: str, prop: str) -> str:
        return self.ctl("show", unit, "-p", prop, "--value").strip()

    def wait(self, what: str, ok, timeout: float = 60.0, log: Path | None = None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = ok()
            if value:
                return value
            time.sleep(0.05)
        tail = log.read_text()[-3000:] if log and log.exists() else ""
        raise AssertionError(f"{what} within {timeout} s; {tail}")

    def close(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGKILL)  # PID 1 of the namespace: all in it die too
        try:
            self.proc.wait(timeout=30)  # unshare reaps it, then exits
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)
        self.proc.stderr.close()
        # the cgroups this systemd made (empty once its processes are gone), deepest first
        for cg in sorted(_cgroups() - self.before, key=lambda p: len(p.parts), reverse=True):
            for _ in range(50):
                try:
                    cg.rmdir()
                    break
                except FileNotFoundError:
                    break
                except OSError:  # its last process is still being reaped
                    time.sleep(0.02)


@pytest.fixture
def systemd_host(tmp_path, namespace):
    why = _why_not()
    if why:
        pytest.skip(why)
    inv = tmp_path / "swarm.toml"
    ports = free_port(), free_port()
    inv.write_text(INV.format(ns=namespace, port0=ports[0], port1=ports[1]))
    exe = Path(sys.executable).with_name("mavswarm")
    r = run_cli("deploy", "render", str(inv), "--out", str(tmp_path / "out"), "--mavswarm", str(exe))
    assert r.returncode == 0, r.stderr
    host = tmp_path / "out" / "hosts" / "mav-a"
    log = tmp_path / "router.log"
    log.touch()
    seen = sorted({str(Path(sys.base_prefix).resolve()), str(Path(sys.prefix).resolve()), str(ROOT), str(host)})
    dropin = "\n".join(["[Unit]", "DefaultDependencies=no", "[Service]", "DynamicUser=no", "ProtectHome=tmpfs",
                        "BindReadOnlyPaths=" + " ".join(seen), f"StandardOutput=append:{log}", f"StandardError=append:{log}"])
    unit = "mavswarm-router.service"
    sd = Systemd(tmp_path / "systemd", {unit: (host / "systemd" / unit).read_text(), f"{unit}.d/test.conf": dropin + "\n"},
                 start=unit)
    try:
        yield sd, unit, host, log, ports[1]
    finally:
        sd.close()


def _routers_seen(config: Path, timeout: float) -> list[str]:
    """The routers a client with ``config`` is connected to, once it is connected to any (or none)."""
    with zenoh.open(zconf.make_config("client", None, None, config)) as s:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            zids = [str(z) for z in s.info.routers_zid()]
            if zids:
                return zids
            time.sleep(0.05)
    return []


def test_systemd_restarts_the_router_unit_after_sigkill_and_stops_it_cleanly(systemd_host):
    sd, unit, host, log, port = systemd_host
    sd.wait("the router unit running and listening", lambda: "mavswarm router ready" in log.read_text(), log=log)
    first = int(sd.show(unit, "MainPID"))
    assert first > 0 and sd.show(unit, "ActiveState") == "active"
    agent = host / "zenoh" / "agent-0.json5"
    zid = log.read_text().split("; zid ", 1)[1].split()[0]
    assert _routers_seen(agent, 20.0) == [zid]

    os.kill(_host_pid(sd, first), signal.SIGKILL)
    second = sd.wait("systemd restarting the killed router",
                     lambda: (p := int(sd.show(unit, "MainPID") or 0)) not in (0, first) and p, log=log)
    sd.wait("the restarted router listening again", lambda: log.read_text().count("mavswarm router ready") == 2, log=log)
    assert sd.show(unit, "NRestarts") == "1"
    assert _routers_seen(agent, 20.0) == [zid], "the restarted router is not the pinned one, or refuses the agent"

    sd.ctl("stop", unit)  # SIGINT (KillSignal=), then up to TimeoutStopSec
    sd.wait("the router stopped", lambda: sd.show(unit, "ActiveState") in ("inactive", "failed"), log=log)
    assert sd.show(unit, "Result") == "success", log.read_text()[-3000:]
    assert sd.show(unit, "SubState") == "dead" and sd.show(unit, "MainPID") == "0"  # a stop is no crash: no restart due
    assert second != first


def _host_pid(sd: Systemd, ns_pid: int) -> int:
    """The PID in this test's namespace of the process that is ``ns_pid`` in systemd's."""
    for status in Path("/proc").glob("[0-9]*/status"):
        with contextlib.suppress(OSError):
            for line in status.read_text().splitlines():
                if line.startswith("NSpid:"):
                    pids = line.split()[1:]
                    if len(pids) >= 2 and int(pids[-1]) == ns_pid and _in_ns(int(status.parent.name), sd.pid):
                        return int(status.parent.name)
    raise AssertionError(f"no process {ns_pid} in systemd's namespace")


def _in_ns(pid: int, init: int) -> bool:
    try:
        return os.readlink(f"/proc/{pid}/ns/pid") == os.readlink(f"/proc/{init}/ns/pid")
    except OSError:
        return False
