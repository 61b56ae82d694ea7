"""``mavswarm host``: start and supervise one host's share of an inventory (the quick path without systemd).

The host's router comes first (the supervisor waits for its "ready" line), then its world, recorder and
agents, each with its own identity's client config. A process that crashes (non-zero exit or a signal) is
restarted after a back-off, as systemd's ``Restart=on-failure`` would; one that exits 0 (an agent whose
world finished) is done. When every world and agent process of the host is done, the recorder and the
router are stopped and the host exits; Ctrl-C stops everything, agents first and the router last.
"""

from __future__ import annotations

import datetime as dt
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from mavswarm import console
from mavswarm.deploy import pki, spawn
from mavswarm.deploy.inventory import Host, Inventory, InventoryError, router_identity
from mavswarm.deploy.launcher import Child, LaunchError, ProcessGroup, _python_cmd, last_line, wait_router
from mavswarm.deploy.render import commands
from mavswarm.recorder.node import EXIT_CUT

BACKOFF_S = (1.0, 2.0, 5.0, 10.0)


def check_host(inv: Inventory, host: Host, folder: Path) -> None:
    """Everything ``host`` needs is rendered, from this inventory, with valid credentials; else raise naming
    the file."""
    if not folder.is_dir():
        raise InventoryError(f"{folder}: host {host.name!r} is not rendered; run: mavswarm deploy render {inv.path}")
    rendered = folder.parent.parent / "inventory.toml"
    if not rendered.is_file() or rendered.read_text() != inv.source:
        raise InventoryError(f"{folder}: rendered from another version of {inv.path}; run: mavswarm deploy render {inv.path}")
    ca = folder / "ca.pem"
    pki.load_cert(ca)
    needed = [folder / "router.json5"] + [folder / "zenoh" / f"{i}.json5" for i in host.identities()]
    for f in needed:
        if not f.is_file():
            raise pki.CredentialError(f"{f}: missing config file (run mavswarm deploy render again)")
    for ident in [router_identity(host.name), *host.identities()]:
        pki.check_identity(folder / "certs" / f"{ident}.pem", folder / "certs" / f"{ident}.key", ca, ident)


@dataclass
class Supervised:
    name: str
    argv: list[str]
    child: Child | None = None
    restarts: int = 0
    restart_at: float | None = None
    done: bool = False  # exited 0: not restarted
    failed: bool = False  # crashed with restarts off


def say(host: Host, text: str) -> None:
    console.say(f"mavswarm host {host.name}: {text}")


def main(inv: Inventory, host: Host, folder: Path, runs: Path, *, entry: str, restart: bool = True) -> int:  # noqa: C901 - a host's life in one supervision loop: start, restart per role (router, world, recorder, agents), stop
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    runs = runs.resolve()
    logs = runs / "logs" / f"{host.name}-{stamp}"
    logs.mkdir(parents=True, exist_ok=True)
    record_out = str(runs / f"{inv.path.stem}-{stamp}.mcap")
    recordings = [record_out]
    cmds = commands(inv, host, folder.resolve(), _python_cmd(), record_out=record_out)
    group = ProcessGroup()
    stop = False

    def on_signal(signum, frame):
        nonlocal stop
        stop = True

    prev = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    procs = [Supervised(name, argv) for name, argv in cmds.items() if name != "router"]
    router = Supervised("router", cmds["router"])
    # a host's agents are forked from one preloaded server, as `mavswarm run` does: they share its pages
    spawner = spawn.Spawner(entry, f"{inv.namespace} {folder.resolve()}") if spawn.supported() else None
    head = len(_python_cmd())

    def start(p: Supervised) -> Child:
        if p.name == "recorder" and p.restarts:
            # a new file per start: what the one before wrote (finished, or .active for mavswarm recover) stays
            i = p.argv.index("--out") + 1
            p.argv[i] = str(Path(record_out).with_name(f"{Path(record_out).stem}-{p.restarts}.mcap"))
            recordings.append(p.argv[i])
        if spawner is not None and p.argv[head:head + 1] == ["agent"]:
            return group.fork(spawner, p.name, p.argv[head:], logs / f"{p.name}.log", 0)
        return group.start(p.name, p.argv, logs / f"{p.name}.log")

    code = 0
    try:
        def start_router() -> None:
            router.child = group.start("router", router.argv, logs / "router.log")
            wait_router(router.child, 30.0)

        try:
            start_router()
        except LaunchError as exc:
            say(host, f"error: the router did not start: {exc}")
            return 2
        say(host, f"router up on {host.endpoint}; logs in {logs}")
        for p in procs:
            p.child = start(p)
        say(host, "started " + ", ".join(p.name for p in procs) if procs else "relaying only (no processes here)")
        while not stop:
            time.sleep(0.2)
            now = time.monotonic()
            if router.child is not None and router.child.proc.poll() is not None:
                say(host, f"the router exited with status {router.child.proc.returncode}; restarting it")
                try:
                    start_router()
                except LaunchError as exc:
                    say(host, f"error: the router did not restart: {exc}")
                    code = 1
                    break
            for p in procs:
                if p.done or p.failed:
                    continue
                if p.child is None:
                    if p.restart_at is not None and now >= p.restart_at:
                        p.child = start(p)
                        p.restart_at = None
                    continue
                rc = p.child.proc.poll()
                if rc is None:
                    continue
                if rc == 0:
                    p.done = True
                    say(host, f"{p.name} finished")
                elif p.name == "recorder" and rc == EXIT_CUT:
                    # a full disk: restarting cannot help, and the flight goes on without it
                    p.done = True
                    code = 1
                    say(host, f"the recorder stopped: {last_line(logs / 'recorder.err.log')}")
                elif restart:
                    delay = BACKOFF_S[min(p.restarts, len(BACKOFF_S) - 1)]
                    p.restarts += 1
                    p.child, p.restart_at = None, now + delay
                    say(host, f"{p.name} exited with status {rc}; restarting it in {delay:.0f} s (restart {p.restarts}; "
                              f"log {logs / (p.name + '.err.log')})")
                else:
                    p.failed = True
                    code = 1
                    say(host, f"{p.name} exited with status {rc}; not restarted (--no-restart); log "
                              f"{logs / (p.name + '.err.log')}")
            runners = [p for p in procs if p.name != "recorder"]
            if runners and all(p.done or p.failed for p in runners):
                break
        if stop:
            say(host, "interrupted; stopping everything")
            code = 130
        else:
            say(host, "the run is over here; stopping the recorder and the router" if host.recorder
                else "the run is over here; stopping the router")
    finally:
        # the recorder records what is still arriving when it is asked to stop, then finalises its file: the
        # router it hears through goes last
        others = [c for c in group.children if c.name != "router" and c.proc.poll() is None]
        for c in others:
            c.proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 10.0
        while any(c.proc.poll() is None for c in others) and time.monotonic() < deadline:
            time.sleep(0.05)
        group.stop_all(grace_s=5.0)
        if spawner is not None:
            spawner.close()
        for s, h in prev.items():
            signal.signal(s, h)
    if host.recorder:
        say(host, f"recording: {', '.join(recordings)}")
    return code

