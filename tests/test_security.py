"""The generated security, enforced by a real Zenoh router: mutual TLS refuses whoever has no valid
certificate from the deployment's authority, and access control keeps each identity to its role (an agent
reads only its own sensors and commands only its own vehicle; the recorder publishes nothing).

Every session here is opened with the configs `mavswarm deploy render` wrote, not hand-written ones."""

from __future__ import annotations

import datetime as dt
import json
import queue
import re
import time
from pathlib import Path

import pytest
import zenoh

from mavswarm.deploy import pki
from tests.conftest import free_port, run_cli, start_router

WAIT_S = 20.0  # the longest a message that must arrive may take (a loaded 2-core machine)


def json5(path: Path) -> dict:
    return json.loads("\n".join(line for line in path.read_text().splitlines() if not line.startswith("//")))


class Deployment:
    def __init__(self, out: Path, ns: str, router_log: Path):
        self.out, self.ns, self.router_log = out, ns, router_log
        self.host = out / "hosts" / "solo"

    def config(self, ident: str, cert: Path | None = None, key: Path | None = None, *, no_cert: bool = False) -> zenoh.Config:
        folder = self.out / "operator" if ident == "operator" else self.host
        d = json5(folder / "zenoh" / f"{ident}.json5")
        tls = d["transport"]["link"]["tls"]
        if cert is not None:
            tls["connect_certificate"], tls["connect_private_key"] = str(cert), str(key)
        if no_cert:  # a plain TLS client: it checks the router, but has nothing to show
            del tls["connect_certificate"], tls["connect_private_key"]
            tls["enable_mtls"] = False
        d["connect"]["timeout_ms"] = 5000
        return zenoh.Config.from_json5(json.dumps(d))

    def authority(self) -> pki.Authority:
        return pki.load_authority(self.out / "authority" / "ca.pem", self.out / "authority" / "ca.key")


@pytest.fixture
def deployment(tmp_path, namespace, procs):
    port = free_port()
    inv = tmp_path / "solo.toml"
    inv.write_text(f'version = 1\nnamespace = "{namespace}"\nscenario = "exp4"\nagents = 3\n'
                   f'[[host]]\nname = "solo"\naddress = "127.0.0.1"\nport = {port}\nworld = true\nrecorder = true\n'
                   f'agents = [0, 1, 2]\n')
    out = tmp_path / "out"
    r = run_cli("deploy", "render", str(inv), "--out", str(out))
    assert r.returncode == 0, r.stderr
    log = tmp_path / "router.log"
    start_router(procs, ["--config", str(out / "hosts" / "solo" / "router.json5"), "--log-denied"], log)
    return Deployment(out, namespace, log)


def subscribe(session: zenoh.Session, key: str) -> queue.Queue:
    q: queue.Queue = queue.Queue()
    session.declare_subscriber(key, lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
    return q


def put_until_received(pub: zenoh.Session, key: str, got: queue.Queue) -> None:
    """Put on ``key`` until it arrives at ``got`` (subscriptions take a moment to reach the router)."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        pub.put(key, b"probe")
        try:
            k, _ = got.get(timeout=0.2)
            if k == key:
                return
        except queue.Empty:
            pass
    raise AssertionError(f"{key} never arrived: the allowed path is broken")


def drain(q: queue.Queue, payloads: bool = False) -> list:
    out = []
    while True:
        try:
            item = q.get_nowait()
        except queue.Empty:
            return out
        out.append(item if payloads else item[0])


def denied(d: Deployment, ident: str, what: str, key: str) -> bool:
    """Whether the router logged that ``ident`` was denied ``what`` (a regex: Zenoh names the decision per
    message or per cached resource) on ``key``: the condensed line, naming the peer's address, and a count."""
    pattern = re.compile(rf"^mavswarm router: denied {re.escape(ident)} \(tls/127\.0\.0\.1:\d+, zid [0-9a-f]+\) "
                         rf"{what} on {re.escape(key)}: \d+ times? in [\d.]+ s$", re.M)
    deadline = time.monotonic() + WAIT_S  # the router writes its denials once a second
    while time.monotonic() < deadline:
        if pattern.search(d.router_log.read_text()):
            return True
        time.sleep(0.1)
    return False


SUBSCRIBE = r"Declare(/Undeclare)? Subscriber \(ingress\)"
PUT = r"Put \(ingress\)"


def test_an_agent_reads_only_its_own_sensors(deployment):
    d, ns = deployment, deployment.ns
    with zenoh.open(d.config("world")) as world, zenoh.open(d.config("agent-1")) as a1:
        own = subscribe(a1, f"{ns}/agent/1/sensors")
        other = subscribe(a1, f"{ns}/agent/2/**")
        truth = subscribe(a1, f"{ns}/world/truth")
        put_until_received(world, f"{ns}/agent/1/sensors", own)
        for _ in range(20):
            world.put(f"{ns}/agent/2/sensors", b"not yours")
            world.put(f"{ns}/agent/2/camera/0", b"not yours")
            world.put(f"{ns}/world/truth", b"not yours")
        put_until_received(world, f"{ns}/agent/1/sensors", own)  # sent after the others on the same link
        assert drain(other) == [] and drain(truth) == []
    # Zenoh's router refused the subscriptions themselves
    assert denied(d, "agent-1", SUBSCRIBE, f"{ns}/agent/2/**")
    assert denied(d, "agent-1", SUBSCRIBE, f"{ns}/world/truth")


def test_an_agent_cannot_command_another_vehicle(deployment):
    d, ns = deployment, deployment.ns
    with zenoh.open(d.config("world")) as world, zenoh.open(d.config("recorder")) as rec, \
            zenoh.open(d.config("agent-1")) as a1:
        at_world = subscribe(world, f"{ns}/agent/*/setpoint")
        at_recorder = subscribe(rec, f"{ns}/**")
        put_until_received(a1, f"{ns}/agent/1/setpoint", at_world)
        for _ in range(10):
            a1.put(f"{ns}/agent/2/setpoint", b"crash")
            a1.put(f"{ns}/world/truth", b"forged")
        put_until_received(a1, f"{ns}/agent/1/setpoint", at_world)
        seen = drain(at_world)
        assert f"{ns}/agent/2/setpoint" not in seen
        deadline = time.monotonic() + WAIT_S
        while f"{ns}/agent/1/setpoint" not in drain(at_recorder) and time.monotonic() < deadline:
            time.sleep(0.05)
        a1.put(f"{ns}/agent/1/setpoint", b"last")
        put_until_received(a1, f"{ns}/agent/1/setpoint", at_recorder)
        assert not {f"{ns}/agent/2/setpoint", f"{ns}/world/truth"} & set(drain(at_recorder))
    assert denied(d, "agent-1", PUT, f"{ns}/agent/2/setpoint")
    assert denied(d, "agent-1", PUT, f"{ns}/world/truth")


def test_the_recorder_cannot_publish(deployment):
    d, ns = deployment, deployment.ns
    with zenoh.open(d.config("world")) as world, zenoh.open(d.config("operator")) as op, \
            zenoh.open(d.config("recorder")) as rec, zenoh.open(d.config("agent-0")) as a0:
        at_world = subscribe(world, f"{ns}/agent/*/setpoint")
        at_agent = subscribe(a0, f"{ns}/agent/0/sensors")
        put_until_received(op, f"{ns}/agent/0/setpoint", at_world)  # the operator may: the path works
        put_until_received(op, f"{ns}/agent/0/sensors", at_agent)
        for _ in range(10):
            rec.put(f"{ns}/agent/0/setpoint", b"x")
            rec.put(f"{ns}/agent/0/sensors", b"x")
        put_until_received(op, f"{ns}/agent/0/sensors", at_agent)
        put_until_received(op, f"{ns}/agent/0/setpoint", at_world)
        assert b"x" not in [p for _, p in drain(at_world, payloads=True) + drain(at_agent, payloads=True)]
    assert denied(d, "recorder", PUT, f"{ns}/agent/0/setpoint")


def test_sessions_without_valid_credentials_are_refused_and_the_router_lives_on(deployment, tmp_path):
    d, ns = deployment, deployment.ns
    now = dt.datetime.now(dt.UTC)
    ca = d.authority()
    pki.issue(ca, "agent-1", tmp_path / "old.pem", tmp_path / "old.key", not_before=now - dt.timedelta(days=30),
              not_after=now - dt.timedelta(days=1))
    other = pki.new_authority("somebody else's authority")
    pki.issue(other, "agent-1", tmp_path / "rogue.pem", tmp_path / "rogue.key")
    cases = {
        "no certificate": d.config("agent-1", no_cert=True),
        "expired": d.config("agent-1", tmp_path / "old.pem", tmp_path / "old.key"),
        "another authority": d.config("agent-1", tmp_path / "rogue.pem", tmp_path / "rogue.key"),
    }
    for conf in cases.values():
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(conf).close()
    log = d.router_log.read_text()
    assert "peer sent no certificates" in log
    assert "certificate expired" in log
    assert "UnknownIssuer" in log
    # the router took no harm: a valid identity still flies
    with zenoh.open(d.config("world")) as world, zenoh.open(d.config("agent-1")) as a1:
        put_until_received(world, f"{ns}/agent/1/sensors", subscribe(a1, f"{ns}/agent/1/sensors"))


def test_an_identity_the_policy_does_not_name_gets_nothing(deployment, tmp_path):
    """A certificate from the deployment's own authority with a name the inventory does not know (a spare
    vehicle, a stolen signing step) may connect, and is denied everything."""
    d = deployment
    pki.issue(d.authority(), "mallory", tmp_path / "m.pem", tmp_path / "m.key")
    gets_nothing(d, tmp_path / "m.pem", tmp_path / "m.key", [f"{d.ns}/agent/0/setpoint"])


def gets_nothing(d: Deployment, cert: Path, key: Path, forged: list[str]) -> None:
    """A session with ``cert`` and ``key`` (agent 0's config otherwise), subscribed to everything and putting
    on the ``forged`` keys while the world and agent 0 talk through the router: it receives only its own
    puts (delivered inside its own session), and none of them reaches the world."""
    ns = d.ns
    with zenoh.open(d.config("world")) as world, zenoh.open(d.config("agent-0", cert, key)) as s, \
            zenoh.open(d.config("agent-0")) as a0:
        everything = subscribe(s, f"{ns}/**")
        own = subscribe(a0, f"{ns}/agent/0/sensors")
        at_world = subscribe(world, f"{ns}/agent/*/setpoint")
        put_until_received(world, f"{ns}/agent/0/sensors", own)
        for _ in range(5):
            for k in forged:
                s.put(k, b"forged")
        put_until_received(a0, f"{ns}/agent/0/setpoint", at_world)
        put_until_received(world, f"{ns}/agent/0/sensors", own)
        assert set(drain(everything, payloads=True)) <= {(k, b"forged") for k in forged}
        assert not any(p == b"forged" for _, p in drain(at_world, payloads=True))


def test_a_refused_process_says_who_it_was_and_exits_2(deployment, tmp_path):
    d = deployment
    conf = json5(d.host / "zenoh" / "agent-1.json5")
    conf["transport"]["link"]["tls"]["root_ca_certificate"] = str(tmp_path / "nothing.pem")
    bad = tmp_path / "bad.json5"
    bad.write_text(json.dumps(conf))
    r = run_cli("agent", "--id", "1", "--scenario", "exp4", "--config", str(bad), "--namespace", d.ns, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "mavswarm agent: error:" in r.stderr and "as agent-1" in r.stderr, r.stderr


def test_run_secure_flies_with_a_certificate_per_process(tmp_path, namespace):
    from tests.conftest import fly

    out = tmp_path / "run"
    r = fly(out, namespace, "--scenario", "exp4", "--agents", "3", "--duration", "3", "--secure")
    m = json.loads((out / "metrics.json").read_text())
    assert m["agents"] == 3 and m["collisions"] == 0 and m["localization_samples"] > 0, m
    assert "0 dropped, 0 gaps" in r.stdout
    host = out / "secure" / "deploy" / "hosts" / "local"
    router = json5(host / "router.json5")
    assert router["listen"]["endpoints"][0].startswith("tls/127.0.0.1:")
    assert router["access_control"]["enabled"] is True
    assert sorted(p.stem for p in (host / "zenoh").iterdir()) == ["agent-0", "agent-1", "agent-2", "recorder", "world"]
    agent_log = (out / "logs" / "agent1.log").parent / "agent1.err.log"
    assert "frames 90" in agent_log.read_text()  # 3 s at 30 Hz, every frame through mutual TLS


def test_a_process_with_an_expired_certificate_says_so(deployment, tmp_path):
    d = deployment
    now = dt.datetime.now(dt.UTC)
    pki.issue(d.authority(), "agent-1", tmp_path / "old.pem", tmp_path / "old.key", not_before=now - dt.timedelta(days=30),
              not_after=now - dt.timedelta(days=1))
    conf = json5(d.host / "zenoh" / "agent-1.json5")
    tls = conf["transport"]["link"]["tls"]
    tls["connect_certificate"], tls["connect_private_key"] = str(tmp_path / "old.pem"), str(tmp_path / "old.key")
    bad = tmp_path / "expired.json5"
    bad.write_text(json.dumps(conf))
    r = run_cli("agent", "--id", "1", "--scenario", "exp4", "--config", str(bad), "--namespace", d.ns, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "as agent-1" in r.stderr and "not now (expired" in r.stderr, r.stderr
    assert "certificate expired" in d.router_log.read_text()  # and the router says why it refused


def test_a_routers_key_in_a_client_session_opens_nothing(deployment):
    """A router's rule allows everything, so it is bound to what a client session does not present: the
    router's certificate name together with the Zenoh ID pinned in the router's config. A client session with
    router-solo's certificate and key (stolen from the host folder) receives nothing and its puts reach
    nobody, while the world and the agents go on."""
    d, ns = deployment, deployment.ns
    gets_nothing(d, d.host / "certs" / "router-solo.pem", d.host / "certs" / "router-solo.key",
                 [f"{ns}/agent/3/setpoint", f"{ns}/agent/0/setpoint"])
    pattern = re.compile(r"^mavswarm router: refused router-solo \(tls/127\.0\.0\.1:\d+, zid [0-9a-f]+\): it matches no "
                         r"identity of the access-control policy", re.M)
    deadline = time.monotonic() + WAIT_S
    while not pattern.search(d.router_log.read_text()) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert pattern.search(d.router_log.read_text())  # the refusal names who and from where


def test_a_unit_reads_its_key_from_systemds_credentials_not_the_host_folder(deployment, tmp_path, monkeypatch):
    """The rendered units hand each process its own key through LoadCredential (a copy in
    $CREDENTIALS_DIRECTORY only its user reads): with the key gone from the host folder, agent 0's own
    config still connects, with the copies, and receives its sensors."""
    from mavswarm.wire import zconf

    d, ns = deployment, deployment.ns
    creds = tmp_path / "credentials"
    creds.mkdir()
    for src in (d.host / "ca.pem", d.host / "certs" / "agent-0.pem", d.host / "certs" / "agent-0.key"):
        (creds / src.name).write_bytes(src.read_bytes())
    (d.host / "certs" / "agent-0.key").rename(tmp_path / "moved.key")  # not readable where the config says
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    conf = zconf.load_file(d.host / "zenoh" / "agent-0.json5")
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["connect_private_key"] == str(creds / "agent-0.key") and tls["root_ca_certificate"] == str(creds / "ca.pem")
    with zenoh.open(d.config("world")) as world, zenoh.open(conf) as a0:
        own = subscribe(a0, f"{ns}/agent/0/sensors")
        put_until_received(world, f"{ns}/agent/0/sensors", own)


def test_the_routers_log_condenses_decisions_and_names_who_was_denied():
    """--log-denied: Zenoh traces every decision (~118 MB a minute of flight); the router writes each distinct
    denial once per period with its count, naming the identity and its address, drops the allowed ones,
    and passes Zenoh's warnings through. Driven with lines as Zenoh 1.10 writes them, on an injected clock."""
    import io

    from mavswarm.deploy.router import LogCondenser

    t = [0.0]
    out = io.StringIO()
    log = LogCondenser(out, clock=lambda: t[0])
    zid = "1227202015eb5edf4e7e7b4a28016573"
    pre = ("\x1b[2m2026-12-17T18:11:43.623305Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-1 ThreadId(10) "
           "\x1b[2mzenoh::net::routing::interceptor::access_control\x1b[0m\x1b[2m:\x1b[0m ")
    log.feed("2026-12-17T18:18:14.635745Z DEBUG acc-0 ThreadId(06) zenoh_link_tls::unicast: Accepted TLS connection on "
             "127.0.0.1:49217: 127.0.0.1:33090. Common Name: agent-1.")
    log.feed("2026-12-17T18:18:14.636631Z DEBUG acc-0 ThreadId(06) zenoh_transport::unicast::establishment::accept: New transport "
             f"link accepted from {zid} to 8e80dbb8bfaedfc1f28b9962dfced7fc: TransportLinkUnicast {{ link: Link {{ src: "
             "tls/127.0.0.1:49217, dst: tls/127.0.0.1:33090, mtu: 49152 }} }}")
    for _ in range(500):
        log.feed(pre + f"{zid} on Interface(lo)+CertCommonName(agent-1)+Transport(Tls)+{zid} is unauthorized to Put (ingress) "
                 "on ns/agent/2/setpoint")
        log.feed(pre + f"Using cached result: {zid} is authorized to Put (ingress) on ns/agent/1/setpoint")
        t[0] += 0.004  # 2 s in all: two periods
    log.feed("2026-12-17T18:11:44.690846Z  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: invalid peer certificate: UnknownIssuer.")
    log.flush()
    lines = out.getvalue().splitlines()
    assert lines[0] == f"mavswarm router: session from tls/127.0.0.1:33090 as agent-1 (zid {zid})"
    denials = [ln for ln in lines if ln.startswith("mavswarm router: denied")]
    assert len(denials) == 2 and all(
        ln.startswith(f"mavswarm router: denied agent-1 (tls/127.0.0.1:33090, zid {zid}) Put (ingress) on ns/agent/2/setpoint: ")
        for ln in denials)
    assert sum(int(re.search(r": (\d+) times", ln).group(1)) for ln in denials) == 500
    assert not any("is authorized" in ln for ln in lines)
    assert lines[-2].endswith("invalid peer certificate: UnknownIssuer.")  # a refusal's reason, as Zenoh gives it
    assert len(lines) == 4  # the session, two periods of denials, the warning
