"""Several hosts on one machine: Linux network namespaces joined by veth pairs and a bridge, each running
`mavswarm host` with its own router, secured by the configs `mavswarm deploy render` wrote.

The world and the recorder run on host 1, agents 0-4 on host 2 and 5-9 on host 3. The addresses are the
benchmarking range 198.18.0.0/15 (a /24 of it no interface here uses) on a bridge this test creates and deletes; nothing leaves the machine.
Where namespaces cannot be made (not root, no CAP_NET_ADMIN) the tests skip and say why."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from mavswarm.recorder.mcap_writer import parse_counts
from mavswarm.wire.gen.mavswarm.v1 import messages_pb2 as pb
from tests.conftest import ROOT, Procs, run_cli


def _subnet(tag: str) -> str:
    """A /24 of 198.18.0.0/15 that no interface here has an address in (two suites side by side, or what a
    killed run left, would otherwise share the bridge's address and route)."""
    used = _ip("-o", "-4", "addr", "show").stdout
    start = int(tag, 16) % 512
    for k in range(512):
        n = (start + k) % 512
        prefix = f"198.{18 + n // 256}.{n % 256}"
        if f" {prefix}." not in used:
            return prefix
    raise RuntimeError("no free /24 in 198.18.0.0/15")


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


class Net:
    """Namespaces ms<tag>1..N with eth0 = <subnet>.k, bridged in the root namespace (<subnet>.254), the
    subnet a free /24 of the benchmarking range 198.18.0.0/15."""

    def __init__(self, hosts: int, relayed: tuple[int, ...] = ()):
        self.tag = uuid.uuid4().hex[:4]
        self.subnet = _subnet(self.tag)
        self.names = [f"ms{self.tag}{k}" for k in range(1, hosts + 1)]
        self.bridge = f"msb{self.tag}"
        self.made: list[str] = []
        self.relayed = relayed  # hosts whose link runs through tests.linkfault (loss, delay, jitter)
        self.relays: dict[int, subprocess.Popen] = {}
        self.shaped: list[tuple[str, ...]] = []  # tc qdiscs set (to remove)

    def address(self, k: int) -> str:
        return f"{self.subnet}.{k}"

    def up(self) -> None:
        steps = [("link", "add", self.bridge, "type", "bridge"), ("addr", "add", f"{self.subnet}.254/24", "dev", self.bridge),
                 ("link", "set", self.bridge, "up")]
        for args in steps:
            self._do(*args)
        for k, ns in enumerate(self.names, 1):
            self._do("netns", "add", ns)
            self.made.append(ns)
            veth = f"msv{self.tag}{k}"
            if k in self.relayed:  # two TAPs and the relay between them, where the veth pair would be
                inner = f"mst{self.tag}{k}"
                relay = subprocess.Popen([sys.executable, "-m", "tests.linkfault", "--seed", str(k), "tap", inner, veth],
                                         cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                         start_new_session=True)
                self.relays[k] = relay
                if relay.stdout.readline().strip() != "ready":
                    raise RuntimeError(f"the link relay of host {k} did not start")
                self._do("link", "set", inner, "netns", ns)
                self._do("-n", ns, "link", "set", inner, "name", "eth0")
            else:
                self._do("link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", ns)
            self._do("link", "set", veth, "master", self.bridge)
            self._do("link", "set", veth, "up")
            self._do("-n", ns, "addr", "add", f"{self.address(k)}/24", "dev", "eth0")
            self._do("-n", ns, "link", "set", "eth0", "up")
            self._do("-n", ns, "link", "set", "lo", "up")

    def _do(self, *args: str) -> None:
        r = _ip(*args)
        if r.returncode != 0:
            raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")

    def link(self, k: int, up: bool) -> None:
        self._do("-n", self.names[k - 1], "link", "set", "eth0", "up" if up else "down")

    def fault(self, k: int, line: str) -> str:
        """Set host ``k``'s link relay to ``line`` (tests.linkfault: "loss=0.05 delay=0.1 jitter=0.03", "clear")."""
        relay = self.relays[k]
        relay.stdin.write(line + "\n")
        relay.stdin.flush()
        answer = relay.stdout.readline().strip()
        if not answer.startswith("ok"):
            raise RuntimeError(f"link relay of host {k}: {line!r}: {answer}")
        return answer

    def shape(self, k: int, rate: str | None) -> None:
        """Host ``k``'s link limited to ``rate`` (e.g. "200kbit") both ways by a token bucket (tc tbf), or
        unlimited again (None)."""
        ends = [("-n", self.names[k - 1], "eth0"), ("", "", f"msv{self.tag}{k}")]
        for netns, ns, dev in ends:
            where = ["-n", ns] if netns else []
            if rate is None:
                subprocess.run(["tc", *where, "qdisc", "del", "dev", dev, "root"], capture_output=True, timeout=30)
                continue
            r = subprocess.run(["tc", *where, "qdisc", "replace", "dev", dev, "root", "tbf", "rate", rate, "burst", "16kb",
                                "latency", "400ms"], capture_output=True, text=True, timeout=30)
            if r.returncode != 0:
                raise RuntimeError(f"tc tbf on {dev}: {r.stderr.strip()}")

    def down(self) -> None:
        for relay in self.relays.values():
            with contextlib.suppress(OSError):
                relay.stdin.close()
            try:
                relay.wait(timeout=5)
            except subprocess.TimeoutExpired:
                relay.kill()
                relay.wait()
        for ns in self.made:
            _ip("netns", "del", ns)  # its veth end goes with it, and the peer in the bridge too
        _ip("link", "del", self.bridge)


def _made(n: Net):
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (CAP_NET_ADMIN); run as root to test several hosts")
    try:
        n.up()
    except (RuntimeError, FileNotFoundError, OSError, subprocess.TimeoutExpired) as exc:
        n.down()
        pytest.skip(f"network namespaces are not permitted here: {exc}")
    return n


@pytest.fixture(scope="module")
def net():
    n = _made(Net(3))
    yield n
    n.down()


@pytest.fixture(scope="module")
def lossy_net():
    """Three hosts; host 2's link runs through a user-space relay that can lose and delay frames (this kernel
    may have no netem) and can be shaped by tc tbf."""
    n = _made(Net(3, relayed=(2,)))
    yield n
    n.down()


class Hosts:
    """`mavswarm host` processes, one per namespace; all are stopped at teardown."""

    def __init__(self):
        self.group = Procs()
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, net: Net, k: int, name: str, inv: Path, out: Path, runs: Path, err_dir: Path | None = None) -> None:
        err = (err_dir or runs) / f"host-{name}.err"
        runs.mkdir(parents=True, exist_ok=True)
        with open(err, "wb") as f:
            p = self.group.start(["host", "--inventory", str(inv), "--name", name, "--dir", str(out), "--runs", str(runs)],
                                 wrap=["ip", "netns", "exec", net.names[k - 1]], stderr=f)
        self.procs.append((name, p, err))

    def wait(self, timeout: float) -> dict[str, int]:
        deadline = time.monotonic() + timeout
        codes = {}
        for name, p, err in self.procs:
            try:
                codes[name] = p.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                raise AssertionError(f"host {name} still running after {timeout} s: {err.read_text()[-2000:]}") from None
        return codes


@pytest.fixture
def hosts():
    h = Hosts()
    yield h
    h.group.stop_all(grace_s=20.0)


def inventory(tmp_path: Path, net: Net, ns: str, mode: str, port: int, extra: str = "", *, scenario: str = "exp4",
              agents: int = 10) -> tuple[Path, Path]:
    """A rendered three-host inventory: the ground host (world, recorder) and two MAV hosts with half the
    ``agents`` each (bench/multi_host.py flies it too)."""
    inv = tmp_path / "swarm.toml"
    count = "" if agents == 10 else f"agents = {agents}\n"  # exp4's own 10 unless told
    half = agents // 2
    inv.write_text(f"""version = 1
namespace = "{ns}"
scenario = "{scenario}"
{count}mode = "{mode}"
port = {port}
{extra}

[[host]]
name = "ground"
address = "{net.address(1)}"
world = true
recorder = true

[[host]]
name = "mav-a"
address = "{net.address(2)}"
agents = {list(range(half))}

[[host]]
name = "mav-b"
address = "{net.address(3)}"
agents = {list(range(half, agents))}
""")
    out = tmp_path / "deploy"
    r = run_cli("deploy", "render", str(inv), "--out", str(out))
    assert r.returncode == 0, r.stderr
    return inv, out


def start_all(hosts: Hosts, net: Net, inv: Path, out: Path, runs: Path) -> None:
    for k, name in enumerate(("ground", "mav-a", "mav-b"), 1):
        hosts.start(net, k, name, inv, out, runs)


def analyze(runs: Path) -> tuple[Path, dict]:
    files = sorted(runs.glob("*.mcap"))
    assert len(files) == 1, list(runs.iterdir())
    r = run_cli("analyze", str(files[0]), "--out", str(runs / "analysis"), timeout=300)
    assert r.returncode == 0, r.stderr
    return files[0], json.loads((runs / "analysis" / "metrics.json").read_text())


def operator_session(out: Path, timeout: float = 60.0) -> zenoh.Session:
    """A session with the operator's identity to host 1's router, once that router is up."""
    deadline = time.monotonic() + timeout
    while True:
        conf = zenoh.Config.from_file(str(out / "operator" / "zenoh" / "operator.json5"))
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_three_hosts_fly_exp4_secured_and_the_first_records_every_agent(net, hosts, tmp_path, namespace):
    inv, out = inventory(tmp_path, net, namespace, "lockstep", 7447)
    runs = tmp_path / "runs"
    start_all(hosts, net, inv, out, runs)
    codes = hosts.wait(600)
    assert codes == {"ground": 0, "mav-a": 0, "mav-b": 0}, {n: e.read_text()[-1500:] for n, _, e in hosts.procs}
    mcap, m = analyze(runs)
    assert m["agents"] == 10 and m["collisions"] == 0 and m["final_components"] == 1, m
    with open(mcap, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    for i in range(10):  # every agent's keys, recorded on host 1 through the routers of hosts 2 and 3
        assert {f"{namespace}/agent/{i}/{k}" for k in ("sensors", "setpoint", "status")} <= topics, sorted(topics)


def test_a_host_cut_off_holds_and_rejoins_while_the_rest_flies_on(net, hosts, tmp_path, namespace):
    """Host 2's link goes down for 3 s mid-flight (lockstep, the inventory's default). Its routers' links
    expire after the 1.5 s lease, its agents' tokens go, and the world stops waiting for them: host 3's agents
    fly on while host 2's vehicles hold position (failsafe). When the link returns, host 2's agents rejoin
    and the swarm ends as one component, without a collision."""
    flight, m, _ = fly_with_fault(net, hosts, tmp_path, namespace, "lockstep", 7450, lambda: net.link(2, up=False),
                                  lambda: net.link(2, up=True), 3.0, at_s=8.0, finish_s=240.0)
    cut, back, log = flight.on, flight.off, flight.log
    setpoints = [(it[0], int(it[1].split("/")[-2])) for it in log if it[1].endswith("/setpoint")]
    clock = [(it[0], sim_time(it)) for it in log if it[1].endswith("/world/clock")]
    gaps = [(b[0] - a[0], b[0]) for a, b in zip(clock, clock[1:]) if cut - 1 < a[0] < back + 1]
    stall, resumed = max(gaps)
    assert stall < STALL_BOUND_S, f"the world stalled {stall:.2f} s"
    flown = [s for t, s in clock if resumed <= t < back]
    assert flown and max(flown) - min(flown) > 0.5, f"the world did not fly on during the cut: {flown}"
    # from when the world stopped waiting until the link came back: host 3's agents only
    during = {i for t, i in setpoints if resumed <= t < back}
    assert during == set(range(5, 10)), f"agents heard during the cut: {sorted(during)}"
    after = {i for t, i in setpoints if t > back}
    assert set(range(5)) <= after, f"host 2's agents did not rejoin: {sorted(after)}"
    rejoined = min(t for t, i in setpoints if t > back and i < 5) - back
    print(f"world stalled {stall:.2f} s after the cut; host 2's agents back {rejoined:.2f} s after the link")
    assert flight.held() == set(range(5)), f"failsafe: {sorted(flight.held())}"
    assert m["collisions"] == 0 and m["final_components"] == 1, m


# the longest a lockstep world waits for a host that was cut off: the routers' 1.5 s lease (render.LEASE_MS),
# then one re-send of the unanswered frames (1 s), with a margin for a loaded machine
STALL_BOUND_S = 4.5


def _wait_line(path: Path, text: str, timeout: float) -> str:
    """The first line of ``path`` holding ``text``, once a process wrote it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in path.read_text(errors="replace").splitlines() if path.exists() else []:
            if text in line:
                return line
        time.sleep(0.2)
    raise AssertionError(f"{path}: no line with {text!r} in {timeout} s: {path.read_text()[-2000:] if path.exists() else ''}")


@pytest.mark.slow
@pytest.mark.parametrize("mode, port", [("lockstep", 7460), ("realtime", 7463)])
def test_a_full_disk_cuts_the_recording_once_and_the_flight_goes_on_flown_once(net, hosts, tmp_path, namespace, mode, port,
                                                                                small_disk):
    """The recording host's runs folder on a disk with room for about half of exp4's recording above the
    recorder's 64 MiB margin. The recorder stops writing with one line (in its log, on that disk, and the
    host's) naming the sim time it was cut at; its file is complete; it is not restarted; the world flies
    on. Then the disk is filled to the last byte: the world, whose log is there too, still ends as finished
    (never flown twice). The ground host exits 1 (its recording is incomplete), the others 0."""
    disk = small_disk(96)
    filler = disk / "filler"
    free = shutil.disk_usage(disk).free
    filler.write_bytes(b"\0" * (free - (64 << 20) - (5 << 19)))  # 2.5 MiB above the margin: exp4 writes ~5.6 MB
    inv, out = inventory(tmp_path, net, namespace, mode, port)
    errs = tmp_path / "errs"
    errs.mkdir()
    hosts.start(net, 1, "ground", inv, out, disk / "runs", err_dir=errs)
    hosts.start(net, 2, "mav-a", inv, out, tmp_path / "runs")
    hosts.start(net, 3, "mav-b", inv, out, tmp_path / "runs")
    line = _wait_line(errs / "host-ground.err", "the recorder stopped", 600)
    with open(disk / "filler-2", "wb") as f, contextlib.suppress(OSError):  # now nothing is left for anybody's log
        while True:
            f.write(b"\0" * (1 << 16))
            f.flush()
    assert shutil.disk_usage(disk).free < 1 << 16
    codes = hosts.wait(600)
    err = (errs / "host-ground.err").read_text()
    assert codes == {"ground": 1, "mav-a": 0, "mav-b": 0}, err[-2000:]
    assert "recording cut at t = " in line and "--min-free-mb" in line, line
    at = float(line.split("recording cut at t = ")[1].split(" s")[0])
    assert 1.0 < at < 29.0, line
    assert err.count("world finished") == 1 and "world exited" not in err and "recorder exited" not in err, err[-3000:]
    files = sorted((disk / "runs").glob("*.mcap*"))
    assert len(files) == 1 and files[0].suffix == ".mcap", files
    a = run_cli("analyze", str(files[0]), "--out", str(tmp_path / "analysis"), timeout=300)
    assert a.returncode == 0, a.stderr
    m = json.loads((tmp_path / "analysis" / "metrics.json").read_text())
    assert m["recording_cut"]["at_s"] == pytest.approx(at, abs=0.05) and m["collisions"] == 0, m
    print(f"{mode}: recording cut at t = {at:.1f} s; the flight went on to the end, flown once")


# ---- faults on one host's link, its router, in lockstep and realtime ------------------------------------


class Flight:
    """What an operator on host 1 saw of a run (wall time of arrival, key, payload), and when the fault was on."""

    def __init__(self, log: list[tuple[float, str, bytes]], on: float, off: float):
        self.log, self.on, self.off = log, on, off

    def of(self, suffix: str) -> list[tuple[float, str, bytes]]:
        return [it for it in self.log if it[1].endswith(suffix)]

    def stall(self) -> float:
        """The longest the world's clock went unheard from the fault's start until 2 s after its end."""
        clock = [t for t, _, _ in self.of("/world/clock")]
        gaps = [b - a for a, b in zip(clock, clock[1:]) if self.on - 1 < a < self.off + 2]
        return max(gaps, default=float("inf"))

    def held(self) -> set[int]:
        return {i for _, _, p in self.of("/world/events") for e in [pb.WorldEvent.FromString(p)]
                if e.kind == pb.EVENT_KIND_FAILSAFE_ENTERED for i in e.agents}

    def rejoin(self, agents: range) -> float | None:
        """From the fault's end until each of ``agents`` flies with the swarm again: its setpoints heard after
        their longest silence since the fault began (if over 0.5 s), its vehicle out of its last hold. None if
        one was never heard after the fault, or still held at the end."""
        back = []
        exits = {}
        for t, _, p in self.of("/world/events"):
            e = pb.WorldEvent.FromString(p)
            for i in e.agents:
                if e.kind == pb.EVENT_KIND_FAILSAFE_ENTERED:
                    exits[i] = None
                elif e.kind == pb.EVENT_KIND_FAILSAFE_EXITED:
                    exits[i] = t
        for i in agents:
            ts = [t for t, k, _ in self.of("/setpoint") if int(k.split("/")[-2]) == i and t > self.on - 1]
            if not ts or ts[-1] <= self.off or (i in exits and exits[i] is None):
                return None
            gap, end = max(((b - a, b) for a, b in zip(ts, ts[1:])), default=(0.0, ts[0]))
            heard = end if gap > 0.5 else self.off
            back.append(max(heard, exits.get(i) or self.off) - self.off)
        return max(back)

    def holds(self) -> int:
        return sum(1 for _, _, p in self.of("/world/events") if pb.WorldEvent.FromString(p).kind == pb.EVENT_KIND_FAILSAFE_ENTERED)


def sim_time(item: tuple[float, str, bytes]) -> float:
    """The sim time a world clock message of the operator's log says (0 for any other message)."""
    return pb.Clock.FromString(item[2]).header.stamp_ns * 1e-9 if item[1].endswith("/world/clock") else 0.0


def fly_with_fault(net: Net, hosts: Hosts, tmp_path: Path, namespace: str, mode: str, port: int, apply, undo,
                   hold_s: float, at_s: float = 5.0, finish_s: float = 300.0) -> tuple[Flight, dict, dict]:
    """exp4 over the three hosts; ``apply()`` at sim time ``at_s``, ``undo()`` ``hold_s`` wall seconds later;
    the run to its end (within ``finish_s`` after). Returns what the operator saw, the recording's metrics, and the recording's losses
    (per key: dropped by the recorder, gaps in the publisher's sequence numbers)."""
    inv, out = inventory(tmp_path, net, namespace, mode, port)
    runs = tmp_path / "runs"
    start_all(hosts, net, inv, out, runs)
    got: queue.Queue = queue.Queue()
    log: list[tuple[float, str, bytes]] = []
    with operator_session(out) as op:
        subs = [op.declare_subscriber(k, lambda s: got.put((time.monotonic(), str(s.key_expr), s.payload.to_bytes())))
                for k in (f"{namespace}/world/clock", f"{namespace}/agent/*/setpoint", f"{namespace}/world/events")]

        def take(until: float, stop=lambda item: False) -> bool:
            while time.monotonic() < until:
                try:
                    item = got.get(timeout=0.1)
                except queue.Empty:
                    continue
                log.append(item)
                if stop(item):
                    return True
            return False

        assert take(time.monotonic() + 300, lambda it: sim_time(it) >= at_s), f"the run did not reach t = {at_s} s"
        on = time.monotonic()
        apply()
        take(on + hold_s)
        undo()
        off = time.monotonic()
        finished = take(off + finish_s, lambda it: it[1].endswith("/world/events")
                        and pb.WorldEvent.FromString(it[2]).kind == pb.EVENT_KIND_RUN_FINISHED)
        for s in subs:
            s.undeclare()
    assert finished, "the run did not finish"
    codes = hosts.wait(120)
    assert codes == {"ground": 0, "mav-a": 0, "mav-b": 0}, {n: e.read_text()[-1500:] for n, _, e in hosts.procs}
    mcap, m = analyze(runs)
    with open(mcap, "rb") as f:
        meta = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
    losses = {k: parse_counts(v) for k, v in meta["mavswarm.counts"].items()}
    return Flight(log, on, off), m, losses


def check(flight: Flight, m: dict, losses: dict, what: str, mode: str) -> None:
    """The fault's figures printed (docs/several-machines.md), then what must hold after any of them."""
    gaps = sum(c["gaps"] for c in losses.values())
    dropped = sum(c["dropped"] for c in losses.values())
    rejoin = flight.rejoin(range(5))
    print(f"\n{what}, {mode}: world stalled {flight.stall():.2f} s at most; held: {sorted(flight.held())} "
          f"({flight.holds()} holds); "
          f"host 2's agents all back {'never' if rejoin is None else f'{rejoin:.2f} s'} after the fault; recorded "
          f"{sum(c['received'] for c in losses.values())} messages, {gaps} missing upstream (counted as gaps), "
          f"{dropped} dropped by the recorder; closest pair {m['min_pair_distance_m']:.2f} m, "
          f"collisions {m['collisions']}, components at the end {m['final_components']}")
    events = [pb.WorldEvent.FromString(p) for _, _, p in flight.of("/world/events")]
    flips = {}
    for e in events:
        if e.kind in (pb.EVENT_KIND_FAILSAFE_ENTERED, pb.EVENT_KIND_FAILSAFE_EXITED):
            for i in e.agents:
                flips.setdefault(i, []).append(("hold" if e.kind == pb.EVENT_KIND_FAILSAFE_ENTERED else "fly",
                                                round(e.header.stamp_ns * 1e-9, 1)))
    hits = [(list(e.agents), round(e.header.stamp_ns * 1e-9, 1), round(e.distance_m, 2)) for e in events
            if e.kind == pb.EVENT_KIND_COLLISION]
    assert m["collisions"] == 0 and m["final_components"] == 1, (m, "collisions:", hits, "holds:", flips)
    assert dropped == 0, {k: c for k, c in losses.items() if c["dropped"]}
    assert rejoin is not None, "host 2's agents did not all set points again after the fault"


MODES = [("lockstep", 7470), ("realtime", 7473)]


@pytest.mark.slow
@pytest.mark.parametrize("mode, port", MODES)
@pytest.mark.parametrize("what, line", [("5 % loss, 100 +- 30 ms", "loss=0.05 delay=0.1 jitter=0.03"),
                                        ("200 +- 50 ms", "delay=0.2 jitter=0.05")])
def test_a_lossy_slow_link_for_20_s(lossy_net, hosts, tmp_path, namespace, mode, port, what, line):
    """Host 2's link (agents 0-4) loses and delays frames both ways for 20 s (the user-space relay: this
    kernel may lack netem). Lockstep waits for them; realtime flies on, those whose frames come late or not at
    all hold, and the rest keep clear of them ([rules] keep_clear). Then everyone rejoins: 0 collisions, one
    component, nothing dropped by the recorder (what the link lost upstream is counted as gaps)."""
    flight, m, losses = fly_with_fault(lossy_net, hosts, tmp_path, namespace, mode, port,
                                       lambda: lossy_net.fault(2, line), lambda: lossy_net.fault(2, "clear"), 20.0)
    check(flight, m, losses, what, mode)


@pytest.mark.slow
@pytest.mark.parametrize("mode, port", MODES)
def test_a_link_capped_at_200_kbit_for_10_s(lossy_net, hosts, tmp_path, namespace, mode, port):
    flight, m, losses = fly_with_fault(lossy_net, hosts, tmp_path, namespace, mode, port,
                                       lambda: lossy_net.shape(2, "200kbit"), lambda: lossy_net.shape(2, None), 10.0)
    check(flight, m, losses, "200 kbit/s", mode)


@pytest.mark.slow
@pytest.mark.parametrize("mode, port", MODES)
def test_a_router_killed_mid_flight_is_restarted_and_its_agents_rejoin(net, hosts, tmp_path, namespace, mode, port):
    """SIGKILL to host 2's router at t = 5 s: `mavswarm host` starts it again, host 2's agents' sessions
    reconnect, the flight goes on."""
    def kill() -> None:
        r = subprocess.run(["ip", "netns", "pids", net.names[1]], capture_output=True, text=True)
        routers = []
        for pid in r.stdout.split():
            with contextlib.suppress(OSError):
                if b"router.json5" in Path(f"/proc/{pid}/cmdline").read_bytes():
                    routers.append(int(pid))
        assert len(routers) == 1, routers
        os.kill(routers[0], 9)

    flight, m, losses = fly_with_fault(net, hosts, tmp_path, namespace, mode, port, kill, lambda: None, 0.0)
    err = next(e for n, _, e in hosts.procs if n == "mav-a").read_text()
    assert "the router exited with status -9; restarting it" in err, err[-2000:]
    check(flight, m, losses, "router SIGKILLed", mode)
