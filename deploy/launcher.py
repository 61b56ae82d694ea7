"""``mavswarm run``: router, world and one OS process per MAV on this machine, a progress bar, metrics.

The launcher starts every process with ``subprocess`` before it opens its own Zenoh session, waits for
their liveliness tokens, follows the run on the world's clock, and on completion or Ctrl-C stops every
process it started (SIGINT, then SIGKILL after a grace period), so none is left behind.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing import connection
from pathlib import Path

import zenoh

from mavswarm import __version__
from mavswarm.deploy import spawn
from mavswarm.deploy.cpu import CPU_KEYS, SAMPLING_BUDGET, CpuSampler
from mavswarm.deploy.cpu import summary_line as cpu_line
from mavswarm.perception.images import wire_format
from mavswarm.recorder.node import EXIT_CUT
from mavswarm.recorder.observer import FLYING_PHASES, RunObserver
from mavswarm.recorder.report import write_report
from mavswarm.scenario import BUILTIN, Scenario, load, parse_setting, with_settings
from mavswarm.wire import codec, keys, zconf
from mavswarm.wire.channel import drain, fifo


class LaunchError(Exception):
    """Something the user can fix (a port in use, a process that did not come up)."""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_ports(n: int, host: str = "127.0.0.1", tries: int = 50) -> int:
    """A base port B such that UDP B .. B+n-1 are free on ``host`` now (MAVLink vehicle i uses B + i)."""
    import random

    rng = random.Random()
    for _ in range(tries):
        base = rng.randrange(20000, 60000 - n)
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise LaunchError(f"no {n} consecutive free UDP ports found on {host}")


def check_endpoint_free(endpoint: str) -> None:
    proto, _, addr = endpoint.partition("/")
    if proto != "tcp":
        return
    host, _, port = addr.rpartition(":")
    host = host.strip("[]")
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, int(port)))
    except OSError as exc:
        raise LaunchError(f"--listen {endpoint}: cannot listen there ({exc.strerror}); choose a free port") from None
    except ValueError:
        raise LaunchError(f"--listen {endpoint}: {port!r} is not a port number") from None


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path | None


@dataclass
class ProcessGroup:
    """The processes a run started; ``stop_all`` leaves none behind."""

    children: list[Child] = field(default_factory=list)

    def start(self, name: str, argv: list[str], log: Path | None, *, boost: bool = False) -> Child:
        out = open(log, "wb") if log else subprocess.DEVNULL
        err = open(log.with_suffix(".err.log"), "wb") if log else subprocess.DEVNULL
        # a process group of its own (Ctrl-C reaches the launcher, which stops the children in order) but the
        # launcher's session: with autogroup scheduling (most desktop kernels) every new session is a CPU
        # group of its own, and the agents' nice value would count for nothing against the world
        proc = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL, process_group=0)
        if boost:
            # the world and the router carry the serial part of every lockstep tick: raise them above
            # nice 0 where permitted (root); otherwise they keep nice 0, still above the agents' nice 10
            try:
                os.setpriority(os.PRIO_PROCESS, proc.pid, -5)
            except (PermissionError, OSError):
                pass
        for f in (out, err):
            if hasattr(f, "close") and f not in (subprocess.PIPE, subprocess.DEVNULL):
                f.close()
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def fork(self, spawner, name: str, argv: list[str], log: Path | None, nice: int) -> Child:
        """An agent forked from the preloaded server (deploy.spawn): ``argv`` as for ``mavswarm``."""
        child = Child(name, spawner.start(argv, log, nice, name), log)
        self.children.append(child)
        return child

    def exited(self) -> list[Child]:
        """The children that have ended. A forked child's ``poll`` (multiprocessing's) builds a selector of its
        own for its one descriptor: 100 agents polled at every pump of the launcher's loop were ~1.5 % of a
        core; here one wait on every forked child's descriptor finds the few to poll."""
        forked = [c for c in self.children if isinstance(c.proc, spawn.Forked)]
        ready = set(connection.wait([c.proc.sentinel for c in forked], timeout=0)) if forked else set()
        return [c for c in self.children
                if (not isinstance(c.proc, spawn.Forked) or c.proc.sentinel in ready) and c.proc.poll() is not None]

    def stop_all(self, grace_s: float = 5.0) -> None:
        for c in reversed(self.children):  # agents first, router last
            if c.proc.poll() is None:
                try:
                    c.proc.send_signal(signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace_s
        for c in self.children:
            left = deadline - time.monotonic()
            try:
                c.proc.wait(timeout=max(left, 0.05))
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.proc.wait()
        for c in self.children:
            if c.proc.stdout:
                c.proc.stdout.close()


def _python_cmd() -> list[str]:
    return [sys.executable, "-m", "mavswarm"]


def wait_router(child: Child, timeout: float) -> None:
    """Wait for the router's ready line in its log (its stdout goes to the log file, never to a pipe that
    nobody drains: Zenoh logs there for as long as it runs)."""
    assert child.log is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if child.log.exists() and b"mavswarm router ready" in child.log.read_bytes():
            return
        if child.proc.poll() is not None:
            err = child.log.with_suffix(".err.log").read_text().strip()
            raise LaunchError(err.splitlines()[-1] if err else "the router exited at start")
        time.sleep(0.02)
    raise LaunchError(f"the router did not come up within {timeout:.0f} s")


class Progress:
    def __init__(self, duration: float, quiet: bool):
        self.duration = duration
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self.last_print = 0.0
        self.last_decile = -1

    def show(self, t: float, rtf: float, collisions: int, alive: int, agents: int) -> None:
        if self.quiet:
            return
        frac = min(max(t / self.duration, 0.0), 1.0) if self.duration > 0 else 0.0
        line = (f"[{'#' * int(frac * 30):<30}] t={t:6.1f}/{self.duration:.1f} s  rtf {rtf:4.2f}  "
                f"collisions {collisions}  agents {alive}/{agents}")
        if self.tty:
            now = time.monotonic()
            if now - self.last_print > 0.2 or frac >= 1.0:
                sys.stderr.write("\r" + line)
                sys.stderr.flush()
                self.last_print = now
        elif int(frac * 10) > self.last_decile:
            self.last_decile = int(frac * 10)
            print(line, file=sys.stderr, flush=True)

    def done(self) -> None:
        if not self.quiet and self.tty:
            sys.stderr.write("\n")


def parse_kill(spec: str | None, n: int) -> tuple[int, float] | None:
    if spec is None:
        return None
    i, sep, t = spec.partition("@")
    try:
        ii, tt = int(i), float(t)
    except ValueError:
        ii, tt = -1, -1.0
    if not sep or not 0 <= ii < n or not (tt > 0 and math.isfinite(tt)):
        raise LaunchError(f"--kill-agent {spec!r}: expected I@T with 0 <= I < {n} and T > 0 seconds, e.g. 3@10")
    return ii, tt


def summary_table(metrics: dict) -> str:
    rows = [(k, "null" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))) for k, v in metrics.items()
            if not isinstance(v, (dict, list))]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{w}}  {v}" for k, v in rows)


def default_out(name: str) -> Path:
    """Where a run of scenario ``name`` goes unless told: runs/<name>-<UTC time>."""
    return Path("runs") / f"{name}-{dt.datetime.now(dt.UTC).strftime('%Y%m%dT%H%M%SZ')}"


def choose_transport(requested: str, secure: bool, vehicles: str, sensors: str) -> str:
    """``--transport``: "router" or "peers" as asked (peers only for one host's simulated, unsecured run), or
    for "auto" peers where they were measured to pay (x1.10 rtf in lockstep sim1) and the router where they do
    not or cannot: mutual TLS and access control are the router's, MAVLink bridges stay its clients, and in
    image mode the world would send each image twice (to its agent, and to the router for the recorder: x0.97)."""
    if requested == "peers" and (secure or vehicles == "mavlink"):
        raise LaunchError("--transport peers is for one host's simulated run: not with "
                          + ("--secure (peers' links have no access control here)" if secure else "--vehicles mavlink"))
    if requested == "auto":
        return "router" if secure or vehicles == "mavlink" or sensors == "images" else "peers"
    if requested not in ("router", "peers"):
        raise LaunchError(f"--transport: must be one of auto, router, peers, got {requested!r}")
    return requested


def main(args, entry: str) -> int:
    """``mavswarm run``; ``entry`` ("module:function") is the CLI's main, which forked agents run."""
    settings = [parse_setting(t) for t in getattr(args, "set", None) or []]
    if getattr(args, "sensors", None):  # into the scenario file itself: every process (and a recording) flies it
        settings.append(("sensors", "mode", args.sensors))
    sc: Scenario = with_settings(load(args.scenario), settings).with_overrides(
        agents=args.agents, duration_s=args.duration, seed=args.seed)
    n = sc.swarm.agents
    ns = args.namespace
    try:
        if args.vehicles == "mavlink":
            if sc.sensors.mode == "images":
                raise LaunchError("--sensors images with --vehicles mavlink: the bridges take their detections from the "
                                  "world's camera keys (or a real camera: mavswarm vehicle --camera SOURCE); fly image "
                                  "mode with --vehicles sim")
            if args.mode == "lockstep":
                raise LaunchError("--mode lockstep: MAVLink vehicles fly on the wall clock; use --mode realtime or leave it out")
            args.mode = "realtime"
        args.transport = choose_transport(getattr(args, "transport", "router"), args.secure, args.vehicles,
                                          sc.sensors.mode)
        args.mode = args.mode or "lockstep"
        if args.agent_nice is None:
            # lockstep: the world's serial part of each tick must not wait behind the agents; realtime: an
            # agent starved behind the others skips frames and flies late, and nothing waits for it
            args.agent_nice = 10 if args.mode == "lockstep" else 0
        kill = parse_kill(args.kill_agent, n)
        if args.listen:
            check_endpoint_free(args.listen)
        listen = args.listen or f"tcp/127.0.0.1:{free_port()}"
        out: Path = args.out or default_out(sc.name)
        logs = out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        (out / "scenario.toml").write_text(sc.source)
        scenario_arg = args.scenario if args.scenario in BUILTIN else str(Path(args.scenario).resolve())
        if settings:  # world and agents fly the scenario as changed: the file written here
            scenario_arg = str((out / "scenario.toml").resolve())
        return _run(args, sc, scenario_arg, listen, ns, out, logs, kill, entry)
    except LaunchError as exc:
        print(f"mavswarm run: error: {exc}", file=sys.stderr)
        return 2


def _run(args, sc: Scenario, scenario_arg: str, listen: str, ns: str, out: Path, logs: Path, kill, entry: str) -> int:  # noqa: C901 - the run's start-up in order (router, recorder, world, agents, each awaited), then _follow
    n = sc.swarm.agents
    group = ProcessGroup()
    interrupted = False
    prev_handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum, frame):
        raise KeyboardInterrupt

    # both, explicitly (as every process of a run does): a launcher started where SIGINT is ignored (a
    # background job of a script inherits SIG_IGN) is still stopped in order by ``kill -INT``
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    secure = _secure(args, sc, listen, ns, out) if args.secure else None
    spawner: spawn.Spawner | None = None

    # image mode with raw images (or "auto": raw on one host): every process of this host takes and passes Zenoh
    # shared-memory buffers (the world's images reach the agents and the recorder without a copy through a socket)
    raw = wire_format(sc.sensors.image_format, shared_memory=True) == "raw"  # what "auto" is on one host
    shm = ["--shared-memory"] if sc.sensors.mode == "images" and raw else []

    def common(ident: str) -> list[str]:
        """How process ``ident`` reaches the router: plain TCP, or mutual TLS as its own identity."""
        if secure is None:
            return ["--connect", listen, "--namespace", ns, *shm]
        return ["--config", str(secure / "zenoh" / f"{ident}.json5"), "--namespace", ns]

    try:
        warm_up_kernels()
        router_args = ["router", "--listen", listen, *shm] if secure is None else ["router", "--config", str(secure / "router.json5")]
        router = group.start("router", _python_cmd() + router_args, logs / "router.log", boost=True)
        wait_router(router, 30.0)
        awaited = ["--await", "launcher"]
        if args.record:
            facts = {"scenario": sc.name, "seed": sc.run.seed, "agents": n, "mode": args.mode, "vehicles": args.vehicles,
                     "transport": args.transport,
                     "sensors": sc.sensors.mode,
                     "duration_s": sc.run.duration_s, "mavswarm_version": __version__, "host": socket.gethostname()}
            rec_cmd = _python_cmd() + ["record", "--out", str(out / "run.mcap"), "--attach", str(out / "scenario.toml"),
                                       "--camera-every", str(sc.record.camera_every), "--camera-jpeg", str(sc.record.camera_jpeg),
                                       "--compression", sc.record.compression]
            rec_cmd += [a for k, v in facts.items() for a in ("--meta", f"{k}={v}")]
            group.start("recorder", rec_cmd + common("recorder"), logs / "recorder.log")
            awaited += ["--await", "recorder"]
        if getattr(args, "live", None) is not None:
            # the live view, as a ground station would run it (in a secured run with the viewer's own identity)
            view_conn = common("viewer") if secure is None else [
                "--config", str(secure.parent.parent / "operator" / "zenoh" / "viewer.json5"), "--namespace", ns]
            group.start("viewer", _python_cmd() + ["view", "--port", str(args.live), "--scenario", str(out / "scenario.toml")]
                        + view_conn, logs / "viewer.log")
            awaited += ["--await", "viewer"]
            if args.live:
                print(f"mavswarm run: live in Foxglove: Open connection, ws://127.0.0.1:{args.live}", file=sys.stderr, flush=True)
        # --transport peers: the world listens for its agents, each agent links to it directly (the router
        # still carries what the recorder, the launcher and a viewer read)
        world_peer = f"tcp/127.0.0.1:{free_port()}" if getattr(args, "transport", "router") == "peers" else None
        peer_world = ["--zenoh-mode", "peer", "--listen", world_peer] if world_peer else []
        world_cmd = _python_cmd() + ["world", "--scenario", scenario_arg, "--agents", str(n),
                                     "--duration", repr(sc.run.duration_s), "--seed", str(sc.run.seed),
                                     "--mode", args.mode] + awaited + common("world") + peer_world
        mavlink = args.vehicles == "mavlink"
        if mavlink:
            mav_port = getattr(args, "mavlink_port", None) or free_udp_ports(n)
            bridge_port = getattr(args, "bridge_port", None) or mav_port
            world_cmd += ["--mavlink", "--flavour", args.flavour, "--mavlink-port", str(mav_port)]
            # MAVLink vehicles do not wait for agents by themselves; the run starts when every agent is up
            world_cmd += [a for i in range(n) for a in ("--await", f"agent/{i}")]
        world = group.start("world", world_cmd, logs / "world.log", boost=True)
        vehicles = []
        if mavlink:
            # one bridge per MAV, as on each MAV's companion computer: the world's autopilot i talks to UDP port + i.
            # Raised like the world and router (nice -5 where permitted): a bridge is the I/O between autopilot and
            # agent, its work per frame is small and its delay is every frame's age (10 bridges at nice 0 beside 10
            # agents: frame age p99 35 ms)
            vehicles = [group.start(f"vehicle{i}", _python_cmd() + [
                "vehicle", "--id", str(i), "--mavlink", f"udpin:127.0.0.1:{bridge_port + i}", "--flavour", args.flavour,
                "--scenario", scenario_arg, "--agents", str(n), "--heartbeat-timeout", str(args.ready_timeout)] + common(f"vehicle-{i}"),
                logs / f"vehicle{i}.log", boost=True) for i in range(n)]
        # agents run at a lower CPU priority than the world and the router: on one machine they share the
        # cores, and the world's serial part of each lockstep tick must not wait behind 27 agents
        def agent_argv(i: int) -> list[str]:
            null = ["--null"] if args.null_agents else []
            peer = ["--zenoh-mode", "peer", "--connect", world_peer] if world_peer else []
            every = ["--status-every", str(args.status_every)] if getattr(args, "status_every", 3) != 3 else []
            return (["agent", "--id", str(i), "--scenario", scenario_arg, "--agents", str(n), "--exit-with-world", *null,
                     *every] + common(f"agent-{i}") + peer)

        if args.agent_start == "preloaded" and spawn.supported():
            # forked from one server that imported everything once: the agents share those pages
            spawner = spawn.Spawner(entry, f"{ns} {out.resolve()}")
            agents = [group.fork(spawner, f"agent{i}", agent_argv(i), logs / f"agent{i}.log", args.agent_nice) for i in range(n)]
            server = spawner.server_pid()
        else:
            nice = ["nice", "-n", str(args.agent_nice)] if args.agent_nice else []
            agents = [group.start(f"agent{i}", nice + _python_cmd() + agent_argv(i), logs / f"agent{i}.log") for i in range(n)]
            server = None
        if args.pin and hasattr(os, "sched_setaffinity"):
            cpus = sorted(os.sched_getaffinity(0))
            if len(cpus) > 1:
                # each agent stays on one core: 27 processes hopping between cores keep every cache cold
                for i, a in enumerate(agents):
                    try:
                        os.sched_setaffinity(a.proc.pid, {cpus[i % len(cpus)]})
                    except OSError:
                        pass
        conf = zconf.make_config("client", [listen]) if secure is None else \
            zconf.make_config("client", None, None, secure.parent.parent / "operator" / "zenoh" / "operator.json5")
        with zenoh.open(conf) as session:
            result = _follow(args, sc, session, ns, group, world, agents, kill, vehicles, server)
        metrics, wall_ok, obs, died = result
    except KeyboardInterrupt:
        interrupted = True
        metrics = obs = None
    finally:
        group.stop_all()
        if spawner is not None:
            spawner.close()
        for s, h in prev_handlers.items():
            signal.signal(s, h)
    if interrupted:
        print("\nmavswarm run: interrupted; all processes stopped", file=sys.stderr)
        return 130
    rec = recorder_summary(logs / "recorder.log") if args.record else None
    metrics["recording_cut"] = (rec or {}).get("cut")  # the recorder's summary gives it as analyze reads it from the file
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    report = write_report(out, metrics, obs.metrics)
    print(f"\nmavswarm run: {sc.name}, {n} agents, {args.mode}, seed {sc.run.seed} -> {out}")
    print(summary_table(metrics))
    if (line := cpu_line(metrics)) is not None:
        print(line)
    print(f"  report: {report}")
    for line in died_lines(died, out, logs):
        print(line)
    grounded = vehicle_lines(metrics) if args.vehicles == "mavlink" else []
    for line in grounded:
        print(line)
    if args.record and "recorder" not in died:
        if rec is None:
            print("  recording: the recorder did not report (see logs/recorder.err.log)")
        else:
            print(f"  recording: {', '.join(rec['files'])}: {rec['messages']} messages on {rec['keys']} keys, "
                  f"{rec['dropped']} dropped, {rec['gaps']} gaps")
            for key, c in rec["lossy_keys"].items():
                print(f"    {key}: {c['dropped']} dropped, {c['gaps']} gaps")
    return 0 if wall_ok and not died and not grounded else 1


def vehicle_lines(metrics: dict) -> list[str]:
    """A line for each vehicle that never flew or was not flying when the run ended (given up by its bridge to
    a pilot, the link lost, ...): such a run did not fly as asked, whatever its collisions say."""
    lines = []
    for i, v in sorted(metrics.get("vehicles", {}).items(), key=lambda kv: int(kv[0])):
        if not v.get("flew"):
            lines.append(f"  vehicle {i} never flew: its bridge ended in phase {v['phase_at_end']} ({v['detail']})")
        elif v["phase_at_end"] not in FLYING_PHASES:
            lines.append(f"  vehicle {i} was not flying when the run ended: phase {v['phase_at_end']} ({v['detail']})")
    if metrics.get("vehicles") and len(metrics["vehicles"]) < metrics.get("agents", 0):
        lines.append(f"  only {len(metrics['vehicles'])} of {metrics['agents']} vehicle bridges reported")
    return lines


def _secure(args, sc: Scenario, listen: str, ns: str, out: Path) -> Path:
    """``--secure``: the run as a one-host deployment (``OUT/secure``): mutual TLS on the router's port,
    a certificate per process and the access control of ``mavswarm deploy render``. Returns the host's
    folder of generated files."""
    from mavswarm.deploy.inventory import InventoryError, load_inventory
    from mavswarm.deploy.render import render

    if args.vehicles == "mavlink":
        raise LaunchError("--secure flies simulated vehicles only for now: vehicle bridges have no identities in "
                          "the inventory yet; leave out --secure or --vehicles mavlink")
    proto, _, addr = listen.partition("/")
    host, _, port = addr.rpartition(":")
    if proto != "tcp" or host.strip("[]") not in ("127.0.0.1", "localhost", "::1"):
        raise LaunchError(f"--listen {listen}: with --secure give a loopback tcp/127.0.0.1:PORT (the router "
                          f"listens with mutual TLS there)")
    folder = out / "secure"
    folder.mkdir(parents=True, exist_ok=True)
    inv_path = folder / "inventory.toml"
    agents = ", ".join(str(i) for i in range(sc.swarm.agents))
    inv_path.write_text(
        f"# mavswarm run --secure: this run as a one-host deployment\nversion = 1\nnamespace = \"{ns}\"\n"
        f"scenario = \"{(out / 'scenario.toml').resolve()}\"\nagents = {sc.swarm.agents}\nmode = \"{args.mode}\"\n"
        f"cert_days = 1\n\n[[host]]\nname = \"local\"\naddress = \"127.0.0.1\"\nport = {int(port)}\nworld = true\n"
        f"recorder = {'true' if args.record else 'false'}\nagents = [{agents}]\n")
    try:
        render(load_inventory(inv_path), folder / "deploy")
    except InventoryError as exc:
        raise LaunchError(str(exc)) from None
    return folder / "deploy" / "hosts" / "local"


def died_lines(died: dict[str, tuple[float | None, int]], out: Path, logs: Path) -> list[str]:
    """What to tell the user of each process that died during the run, and what to do about it."""
    lines = []
    for name, (t, code) in died.items():
        when = "before the first tick" if t is None else f"at t = {t:.1f} s"
        where = logs / f"{name}.err.log"
        if name == "recorder":
            active = out / "run.mcap.active"
            if code == EXIT_CUT:  # it said where and why, and closed the file
                lines.append(f"  recording: the recorder stopped {when}: {last_line(where)}")
            elif active.exists():
                lines.append(f"  recording: the recorder exited with status {code} {when}: {active} stops there; "
                             f"make it a valid recording with: mavswarm recover {active}   (its log: {where})")
            else:
                lines.append(f"  recording: the recorder exited with status {code} {when} and left no file (see {where})")
        elif name.startswith("agent"):
            lines.append(f"  {name} exited with status {code} {when}: its vehicle held position from then on "
                         f"(failsafe); see {where}")
        elif name.startswith("vehicle"):
            lines.append(f"  {name} (its vehicle bridge) exited with status {code} {when}: the autopilot's own "
                         f"offboard-loss failsafe took over; see {where}")
        else:
            lines.append(f"  {name} exited with status {code} {when}; see {where}")
    return lines


def recorder_summary(log: Path) -> dict | None:
    """The recorder's summary (its last line on stdout), or None where it wrote none."""
    try:
        rec = json.loads(log.read_text().strip().splitlines()[-1])
    except (OSError, IndexError, ValueError):
        return None
    return rec if isinstance(rec, dict) and {"files", "messages", "keys", "dropped", "gaps", "lossy_keys"} <= rec.keys() else None


def last_line(log: Path) -> str:
    """The last line a process wrote to ``log`` (what it said before it stopped)."""
    try:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError as exc:
        return f"(its log {log} cannot be read: {exc})"
    return lines[-1] if lines else f"(nothing in {log})"


def pss_mb(pid: int) -> float | None:
    """A process's proportional set size [MB] (its private pages plus its share of the pages it shares),
    from /proc/PID/smaps_rollup; None where that cannot be read (not Linux, the process gone)."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


MEMORY_KEYS = ("agent_pss_mb_mean", "agent_pss_mb_max", "processes_pss_mb_total", "processes_measured", "processes_pss_mb")
# the launcher's own measurements of its processes (memory, CPU): in metrics.json, not in a recording, and the
# host's rather than the flight's (a short run may have too few CPU samples for figures)
MEASURED_KEYS = (*MEMORY_KEYS, *CPU_KEYS)


@dataclass
class MemorySampler:
    """Every process's PSS, sampled together while the run flies; the newest sample in which every agent
    answered is the run's figure (PSS depends on who else maps the shared pages: a sample taken while
    processes exit would say less than the flight held). Reading smaps_rollup walks a process's mappings
    (~3.5 ms of the launcher's CPU an agent, whose Numba and LLVM map 1.2 GB), so after a pass the next waits
    until that pass is at most ``budget`` of a core (sim1's 31 processes: ~2 minutes); one more is taken when the
    flight passes half its simulated duration, so that every run's figure comes from inside the flight."""

    budget: float = SAMPLING_BUDGET
    min_period_s: float = 5.0
    cost_clock: Callable[[], float] = time.thread_time
    reader: Callable[[int], float | None] = pss_mb
    due: float = -math.inf  # [s] wall time of the next pass
    halfway_taken: bool = False
    agents: list[float] = field(default_factory=list)
    others: dict[str, float] = field(default_factory=dict)

    def maybe_sample(self, now: float, agents: list[Child], others: dict[str, int], halfway: bool = False) -> None:
        """A pass when one is due, or the first time ``halfway`` (the flight is past half its duration)."""
        if now < self.due and not (halfway and not self.halfway_taken):
            return
        self.halfway_taken = self.halfway_taken or halfway
        c0 = self.cost_clock()
        try:
            got = [self.reader(a.proc.pid) for a in agents]
            if not got or any(v is None for v in got):
                return
            self.agents = got
            self.others = {name: v for name, pid in others.items() if (v := self.reader(pid)) is not None}
        finally:
            self.due = now + max(self.min_period_s, (self.cost_clock() - c0) / self.budget)

    def metrics(self) -> dict[str, float]:
        if not self.agents:
            return {}
        return {"agent_pss_mb_mean": round(sum(self.agents) / len(self.agents), 1),
                "agent_pss_mb_max": round(max(self.agents), 1),
                "processes_pss_mb_total": round(sum(self.agents) + sum(self.others.values()), 1),
                "processes_measured": len(self.agents) + len(self.others),
                "processes_pss_mb": {k: round(v, 1) for k, v in self.others.items()}}  # all but the agents


FINISH_WAIT_S = 5.0  # [s] how long the world's last messages may take after it exited


def warm_up_kernels() -> None:
    """Compile the agent's and the world's Numba kernels once, here, before any process starts (and before
    this process opens Zenoh): with an empty cache 27 agents would otherwise each compile the same code at
    the same time; with a warm cache this only loads it. An empty cache's compile runs on two cores
    (``agent.kernel.warm_up_all``: the image detector in a child process, the rest and the world's here)."""
    from mavswarm.agent import kernel as agent_kernel
    from mavswarm.world import kernel as world_kernel

    agent_kernel.warm_up_all(also=world_kernel.warm_up)


def _follow(args, sc: Scenario, session: zenoh.Session, ns: str, group: ProcessGroup, world: Child, agents: list[Child], kill,  # noqa: C901 - the run's stages in one loop over one set of pumps (start-up, flight, the bridges' exit, the last messages)
            vehicles: list[Child], server: int | None = None):
    n = sc.swarm.agents
    memory = MemorySampler()
    cpu = CpuSampler(duration_s=sc.run.duration_s)
    others = {c.name: c.proc.pid for c in group.children if c not in agents}
    if server is not None:
        others["agent-server"] = server
    everyone = {**{a.name: a.proc.pid for a in agents}, **others, "launcher": os.getpid()}  # this process competes for the cores too
    obs = RunObserver(sc, ns)
    alive: set[str] = set()  # every process whose liveliness token was ever seen (a short run's may be gone again)
    data = [session.declare_subscriber(k, fifo(1 << 17)) for k in
            (keys.truth(ns), keys.status_any(ns), keys.events(ns), keys.clock(ns), keys.vehicle_status_any(ns))]
    lively = session.liveliness().declare_subscriber(keys.alive_any(ns), fifo(4096), history=True)
    subs = [*data, lively]
    token = session.liveliness().declare_token(f"{ns}/alive/launcher")
    progress = Progress(sc.run.duration_s, args.quiet)
    want = {keys.alive_world(ns)} | {keys.alive_agent(ns, i) for i in range(n)}
    if vehicles:
        want |= {keys.alive_vehicle(ns, i) for i in range(n)}
    deadline = time.monotonic() + args.ready_timeout
    t_start = t_end = None
    killed = False
    died: dict[str, tuple[float | None, int]] = {}  # name -> (sim time [s] when seen dead, exit status)
    deferred: list[tuple[str, bytes, str]] = []
    live_keys = {keys.events(ns), keys.clock(ns)}  # what progress and the run's start and end need now

    def pump(wait: float) -> int:
        """Sleep ``wait`` seconds, then handle everything that arrived; returns how many messages."""
        nonlocal t_start, t_end
        time.sleep(wait)
        n = 0
        for sample in drain(lively):
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(key)
        for sub in data:
            for sample in drain(sub):
                n += 1
                key = str(sample.key_expr)
                item = (key, sample.payload.to_bytes(), codec.schema_of(sample.encoding))
                if key not in live_keys:
                    deferred.append(item)  # truth and tracks: metrics after the run, off the run's CPU
                    continue
                was_started, was_finished = obs.started, obs.finished
                obs.feed(*item)
                if obs.started and not was_started:
                    t_start = time.monotonic()
                if obs.finished and not was_finished:
                    t_end = time.monotonic()
        return n

    try:
        # 1. everyone up (or the run already started: its processes were up)
        def up() -> bool:
            return want <= alive or obs.started

        def gone_before_start() -> None:
            """Any process of the run gone before it started (the recorder or a viewer included: the world
            awaits them, and would wait for ever) ends the launch with that process's last line."""
            gone = group.exited()
            if gone:
                pump(0.0)  # what already arrived: a short run on a loaded machine may have started and ended
                if obs.started:
                    return
                c = gone[0]
                err = c.log.with_suffix(".err.log").read_text().strip().splitlines() if c.log else []
                raise LaunchError(f"{c.name} exited with status {c.proc.returncode} before the run started"
                                  + (f": {err[-1]}" if err else ""))

        while not up():
            gone_before_start()
            if up():
                break
            if time.monotonic() > deadline:
                missing = sorted(want - alive)
                raise LaunchError(f"{len(missing)} processes did not come up within {args.ready_timeout:.0f} s: {', '.join(missing[:5])}")
            pump(0.1)
        # 2. the run, until the world is done; a process that dies meanwhile is noted with the sim time
        while world.proc.poll() is None or not obs.finished:
            pump(0.05)
            if not obs.started:
                gone_before_start()
            c = obs.clock
            t = None if c is None else c.header.stamp_ns * 1e-9
            if obs.started and not obs.finished and not died:
                memory.maybe_sample(time.monotonic(), agents, others, halfway=t is not None and t >= 0.5 * sc.run.duration_s)
            if obs.started and not obs.finished:
                cpu.maybe_sample(time.monotonic(), t, everyone)
            if c is not None:
                progress.show(t, c.rtf, c.collisions, c.agents_alive, n)
                if kill and not killed and t >= kill[1]:
                    agents[kill[0]].proc.kill()
                    killed = True
            for child in group.exited():
                if child is not world and child.name not in died \
                        and not (killed and child is agents[kill[0]]) and not obs.finished and world.proc.poll() is None:
                    died[child.name] = (t, child.proc.returncode)
            if world.proc.poll() is not None and not obs.finished:
                # its last messages may still be on their way (a loaded machine: 0.5 s was once not enough)
                until = time.monotonic() + FINISH_WAIT_S
                while not obs.finished and time.monotonic() < until:
                    pump(0.1)
                if not obs.finished:
                    raise LaunchError(f"the world exited with status {world.proc.returncode} before the run finished "
                                      f"(see {world.log.with_suffix('.err.log') if world.log else 'its log'})")
        c = obs.clock  # the run's end: every process still there sampled once more, its figures up to here
        cpu.maybe_sample(time.monotonic(), None if c is None else c.header.stamp_ns * 1e-9, everyone, force=True)
        # 3. the vehicle bridges leave first, so their final status (counters, how each flight ended) is
        #    part of the run for the launcher and the recorder alike
        for v in vehicles:
            if v.proc.poll() is None:
                v.proc.send_signal(signal.SIGINT)
        bridges_gone = time.monotonic() + 10.0
        while any(v.proc.poll() is None for v in vehicles) and time.monotonic() < bridges_gone:
            pump(0.1)
        # 4. the last messages in flight: until 0.5 s pass without any (at most 10 s)
        quiet_until = time.monotonic() + 10.0
        while pump(0.5) and time.monotonic() < quiet_until:
            pass
        progress.done()
    finally:
        token.undeclare()
        for s in subs:
            s.undeclare()
    wall = (t_end - t_start) if (t_start and t_end) else None
    for item in deferred:  # in arrival order, as a recording is read back
        obs.feed(*item)
    metrics = obs.report(wall)
    metrics.update(memory.metrics())
    metrics.update(cpu.metrics())
    return metrics, world.proc.wait() == 0, obs, real_deaths(died, obs.finished)


def real_deaths(died: dict[str, tuple[float | None, int]], finished: bool) -> dict[str, tuple[float | None, int]]:
    """The processes that failed the run, of those seen gone before the launcher saw it end: once the world
    finished the run (its end-of-run event), a process that exited with status 0 had left with it (agents
    leave when the world's token goes, which under load can come before its last events reach the launcher);
    a non-zero status (a crash, a kill) is a failure whenever it came."""
    if not finished:
        return died
    return {name: (t, code) for name, (t, code) in died.items() if code != 0}
