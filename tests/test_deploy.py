"""Inventory -> generated files: Zenoh configs Zenoh itself accepts, certificates, access control, systemd
units systemd accepts, a compose file a YAML parser reads; bad inventories and credentials refused."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml
import zenoh
from conftest import leftover, run_cli
from cryptography import x509

from mavswarm.deploy import pki
from mavswarm.deploy.inventory import load_inventory
from mavswarm.deploy.render import access_control, roles, router_zid

INV = """\
version = 1
namespace = "{ns}"
scenario = "exp4"
port = 7447

[[host]]
name = "ground"
address = "192.0.2.10"
world = true
recorder = true

[[host]]
name = "mav-a"
address = "192.0.2.11"
agents = [0, 1, 2, 3, 4]

[[host]]
name = "mav-b"
address = "192.0.2.12"
port = 7448
agents = [5, 6, 7, 8, 9]
"""


def json5(path: Path) -> dict:
    return json.loads("\n".join(line for line in path.read_text().splitlines() if not line.startswith("//")))


@pytest.fixture
def rendered(tmp_path, namespace):
    inv = tmp_path / "swarm.toml"
    inv.write_text(INV.format(ns=namespace))
    r = run_cli("deploy", "render", str(inv), "--out", str(tmp_path / "out"), "--mavswarm", shutil.which("true") or "/bin/true")
    assert r.returncode == 0, r.stderr
    return inv, tmp_path / "out"


def test_init_writes_an_inventory_that_renders(tmp_path):
    inv = tmp_path / "inventory.toml"
    r = run_cli("deploy", "init", str(inv))
    assert r.returncode == 0, r.stderr
    assert load_inventory(inv).agents == 10
    assert run_cli("deploy", "init", str(inv)).returncode == 2  # never overwrites silently
    r = run_cli("deploy", "render", str(inv))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "inventory.deploy" / "hosts" / "mav-b" / "router.json5").is_file()


def test_render_writes_configs_zenoh_accepts_with_mutual_tls_and_links(rendered):
    inv, out = rendered
    hosts = out / "hosts"
    assert sorted(p.name for p in hosts.iterdir()) == ["ground", "mav-a", "mav-b"]
    for h in ("ground", "mav-a", "mav-b"):
        routed = zenoh.Config.from_file(str(hosts / h / "router.json5"))  # Zenoh's own parser and validation
        # the router's links hold a tick's burst of express frames (wire.zconf.REAL_TIME_QUEUE)
        assert json.loads(routed.get_json("transport/link/tx/queue/size/real_time")) == 16
        for f in (hosts / h / "zenoh").iterdir():
            conf = zenoh.Config.from_file(str(f))
            # shared memory off, as in every config mavswarm makes (wire.zconf.SHARED_MEMORY)
            assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
    # a mesh: each router connects to those listed before it, over mutual TLS on its address
    assert json5(hosts / "ground" / "router.json5")["connect"]["endpoints"] == []
    assert json5(hosts / "mav-a" / "router.json5")["connect"]["endpoints"] == ["tls/192.0.2.10:7447"]
    b = json5(hosts / "mav-b" / "router.json5")
    assert b["connect"]["endpoints"] == ["tls/192.0.2.10:7447", "tls/192.0.2.11:7447"]
    assert b["listen"]["endpoints"] == ["tls/192.0.2.12:7448"]
    tls = b["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert b["access_control"]["enabled"] and b["access_control"]["default_permission"] == "deny"
    # each process on a host is a client of that host's router, under its own identity
    a3 = json5(hosts / "mav-a" / "zenoh" / "agent-3.json5")
    assert a3["mode"] == "client" and a3["connect"]["endpoints"] == ["tls/192.0.2.11:7447"]
    assert a3["transport"]["link"]["tls"]["connect_certificate"].endswith("mav-a/certs/agent-3.pem")
    assert not (hosts / "mav-a" / "zenoh" / "agent-5.json5").exists()
    assert not (hosts / "mav-a" / "certs" / "world.key").exists()
    # the operator connects to the world's host
    op = json5(out / "operator" / "zenoh" / "operator.json5")
    assert (out / "operator" / "zenoh" / "viewer.json5").is_file() and (out / "operator" / "certs" / "viewer.pem").is_file()
    assert op["connect"]["endpoints"] == ["tls/192.0.2.10:7447"]


def test_certificates_name_their_identity_and_routers_their_address(rendered):
    inv, out = rendered
    ca = out / "authority" / "ca.pem"
    certs = out / "hosts" / "mav-a" / "certs"
    for ident in ("router-mav-a", "agent-0", "agent-4"):
        pki.check_identity(certs / f"{ident}.pem", certs / f"{ident}.key", ca, ident)
    router = x509.load_pem_x509_certificate((certs / "router-mav-a.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["192.0.2.11"]
    assert "mav-a" in san.get_values_for_type(x509.DNSName)
    with pytest.raises(pki.CredentialError, match="is for 'agent-0', not 'agent-1'"):
        pki.check_identity(certs / "agent-0.pem", certs / "agent-0.key", ca, "agent-1")
    with pytest.raises(pki.CredentialError, match="does not belong"):
        pki.check_identity(certs / "agent-0.pem", certs / "agent-1.key", ca, "agent-0")
    # rendering again keeps the authority that deployed hosts trust
    before = ca.read_bytes()
    assert run_cli("deploy", "render", str(inv), "--out", str(out)).returncode == 0
    assert ca.read_bytes() == before
    pki.check_identity(certs / "agent-0.pem", certs / "agent-0.key", ca, "agent-0")


def test_access_control_gives_each_agent_only_its_own_keys(tmp_path, namespace):
    inv_path = tmp_path / "i.toml"
    inv_path.write_text(INV.format(ns=namespace))
    inv = load_inventory(inv_path)
    r = roles(inv)
    a3 = r["agent-3"]
    assert a3.publish == (f"{namespace}/agent/3/setpoint", f"{namespace}/agent/3/status")
    assert a3.subscribe == (f"{namespace}/agent/3/sensors", f"{namespace}/agent/3/camera/**")
    assert a3.tokens == (f"{namespace}/alive/agent/3",)
    assert r["recorder"].publish == () and r["recorder"].subscribe == (f"{namespace}/**",)
    assert f"{namespace}/agent/*/sensors" in r["world"].publish and r["world"].subscribe == (f"{namespace}/agent/*/setpoint",)
    zids = {h.name: router_zid(b"ca", h.name) for h in inv.hosts}
    acl = access_control(inv, zids)
    # a router is its certificate's name and its pinned Zenoh ID together
    routers = [s for s in acl["subjects"] if s["id"].startswith("router-")]
    assert routers and all(s["zids"] == [zids[s["id"][len("router-"):]]] for s in routers)
    by_id = {rule["id"]: rule for rule in acl["rules"]}
    pol = {p["id"]: p for p in acl["policies"]}
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]}["agent-3"] == ["agent-3"]
    # what agent 3 may send the router: its setpoint and status, nothing of agent 4's
    ingress_puts = [by_id[i] for i in pol["agent-3"]["rules"] if "put" in by_id[i]["messages"] and by_id[i]["flows"] == ["ingress"]]
    assert [k for rule in ingress_puts for k in rule["key_exprs"]] == list(a3.publish)
    assert all(rule["permission"] == "allow" for rule in acl["rules"])
    # the live view (mavswarm view) reads every key of the namespace and may send none
    viewer = [by_id[i] for i in pol["viewer"]["rules"]]
    assert not any("put" in rule["messages"] and rule["flows"] == ["ingress"] for rule in viewer)
    assert any(rule["flows"] == ["egress"] and "put" in rule["messages"] and rule["key_exprs"] == [f"{namespace}/**"]
               for rule in viewer)


def test_systemd_units_verify_and_compose_parses(rendered):
    inv, out = rendered
    sysd = out / "hosts" / "mav-a" / "systemd"
    assert sorted(p.name for p in sysd.iterdir()) == ["mavswarm-agent@.service", "mavswarm-router.service"]
    unit = (sysd / "mavswarm-agent@.service").read_text()
    assert "--id %i " in unit and "agent-%i.json5" in unit and "Restart=on-failure" in unit
    if shutil.which("systemd-analyze"):
        inst = sysd.parent / "verify"
        inst.mkdir()
        shutil.copyfile(sysd / "mavswarm-agent@.service", inst / "mavswarm-agent@3.service")
        shutil.copyfile(sysd / "mavswarm-router.service", inst / "mavswarm-router.service")
        ground = out / "hosts" / "ground" / "systemd"
        units = [inst / "mavswarm-agent@3.service", inst / "mavswarm-router.service",
                 ground / "mavswarm-world.service", ground / "mavswarm-recorder.service"]
        r = subprocess.run(["systemd-analyze", "verify", *map(str, units)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    # a recording cut by a full disk (exit 3) is not restarted by systemd either: it would only refuse again
    assert "RestartPreventExitStatus=3\n" in (out / "hosts" / "ground" / "systemd" / "mavswarm-recorder.service").read_text()
    compose = yaml.safe_load((out / "hosts" / "ground" / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) == {"router", "world", "recorder"}
    assert services["router"]["restart"] == "unless-stopped" and services["world"]["restart"] == "on-failure"
    assert services["world"]["network_mode"] == "host" and services["world"]["depends_on"] == ["router"]
    assert services["world"]["command"][0] == "world" and "--config" in services["world"]["command"]
    b = yaml.safe_load((out / "hosts" / "mav-b" / "compose.yaml").read_text())["services"]
    assert set(b) == {"router"} | {f"agent-{i}" for i in range(5, 10)}


def test_every_rendered_unit_runs_as_its_own_user_with_only_its_own_key(rendered):
    """Least privilege on each host: each unit a user of its own (DynamicUser) handed only its own key,
    certificate and the CA (LoadCredential), with systemd's hardening: systemd-analyze rates it <= 3.0."""
    inv, out = rendered
    units = sorted((out / "hosts").glob("*/systemd/*.service"))
    assert len(units) == 7  # 3 routers, world, recorder, 2 agent templates
    for unit in units:
        text = unit.read_text()
        ident = {"mavswarm-router.service": f"router-{unit.parent.parent.name}", "mavswarm-world.service": "world",
                 "mavswarm-recorder.service": "recorder", "mavswarm-agent@.service": "agent-%i"}[unit.name]
        creds = re.findall(r"^LoadCredential=([^:]+):(.+)$", text, re.M)
        assert sorted(name for name, _ in creds) == sorted(["ca.pem", f"{ident}.pem", f"{ident}.key"]), unit
        assert all(Path(path).name == name for name, path in creds)
        for line in ("DynamicUser=yes", "NoNewPrivileges=yes", "ProtectSystem=strict", "PrivateTmp=yes", "ProtectHome=yes",
                     "CapabilityBoundingSet=\n", "RestrictAddressFamilies="):
            assert line in text, (unit, line)
        assert "User=root" not in text
    if not shutil.which("systemd-analyze"):
        pytest.skip("systemd-analyze is not installed: the exposure scores were not checked")
    for unit in units:
        r = subprocess.run(["systemd-analyze", "security", "--offline=true", unit.name], cwd=unit.parent,
                           capture_output=True, text=True)
        m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout)
        assert m, r.stdout + r.stderr
        assert float(m.group(1)) <= 3.0, (unit, m.group(1))


def test_compose_services_mount_only_their_own_files_read_only(rendered):
    inv, out = rendered
    for host in ("ground", "mav-a", "mav-b"):
        folder = out / "hosts" / host
        services = yaml.safe_load((folder / "compose.yaml").read_text())["services"]
        owners = (folder / "compose-owners.sh").read_text()
        uids = set()
        for name, svc in services.items():
            ident = f"router-{host}" if name == "router" else name
            mounts = [v.split(":") for v in svc["volumes"]]
            keys = [src for src, _, *_ in mounts if src.endswith(".key")]
            assert keys == [str(folder.resolve() / "certs" / f"{ident}.key")], (host, name, keys)
            assert all(Path(src).is_file() for src, *_ in mounts if not src.endswith("/runs")), (host, name)
            assert all(m[2:] == ["ro"] for m in mounts if not m[0].endswith("/runs")), (host, name)
            assert svc["read_only"] is True and svc["cap_drop"] == ["ALL"]
            uid = svc["user"].split(":")[0]
            uids.add(uid)
            assert f"chown {uid}:{uid} certs/{ident}.key && chmod 0400 certs/{ident}.key" in owners
        assert len(uids) == len(services)  # a user each


BAD = [
    ('core = "nowhere"\n', "core 'nowhere' is not a host"),
    ("agents = 11\n", "agents 10 are placed on no host"),
    ("colour = 1\n", "unknown field 'colour'"),
    ("version = 2\n", "version 2 is not supported"),
    ('mode = "warp"\n', "mode: must be one of lockstep, realtime, got 'warp'"),
]


@pytest.mark.parametrize("prefix, message", BAD)
def test_render_refuses_a_bad_inventory_naming_the_field(tmp_path, prefix, message):
    text = INV.format(ns="t").replace("version = 1\n", "") if prefix.startswith("version") else INV.format(ns="t")
    inv = tmp_path / "bad.toml"
    inv.write_text(prefix + text)
    r = run_cli("deploy", "render", str(inv), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and message in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("old, new, message", [
    ("agents = [5, 6, 7, 8, 9]", "agents = [4, 5, 6, 7, 8, 9]", "agent 4 is placed twice (also on host 'mav-a')"),
    ("agents = [5, 6, 7, 8, 9]", "agents = [5, 6, 7, 8]", "agents 9 are placed on no host"),
    ("agents = [5, 6, 7, 8, 9]", "agents = [5, 6, 7, 8, 9, 10]", "agent 10 does not exist"),
    ('address = "192.0.2.12"\nport = 7448', 'address = "192.0.2.11"\nport = 7447', "address 192.0.2.11 port 7447 is already host 'mav-a'"),
    ('address = "192.0.2.12"', 'address = "mav-b.local"', "expected an IPv4 or IPv6 address"),
    ('port = 7448', 'port = 70000', "host[2].port: must be in 1..65535, got 70000"),
    ('name = "mav-b"', 'name = "Mav_B"', "host[2].name: 'Mav_B': use lower-case letters, digits and '-'"),
    ('name = "mav-b"', 'nick = "mav-b"', "host[2]: unknown field 'nick'; allowed: name, address, port, world, recorder, agents"),
    ('name = "mav-b"', 'name = "mav-a"', "another host has this name"),
    ("world = true\n", "", "no host runs the world"),
])
def test_render_refuses_bad_hosts(tmp_path, old, new, message):
    inv = tmp_path / "bad.toml"
    text = INV.format(ns="t")
    assert old in text
    inv.write_text(text.replace(old, new))
    r = run_cli("deploy", "render", str(inv), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and message in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not (tmp_path / "out").exists()


def test_host_refuses_missing_or_mismatched_credentials_and_starts_nothing(rendered, namespace):
    inv, out = rendered
    certs = out / "hosts" / "mav-a" / "certs"

    def host(name: str = "mav-a"):
        return run_cli("host", "--inventory", str(inv), "--name", name, "--dir", str(out), timeout=60)

    r = host("mav-z")
    assert r.returncode == 2 and "no host named 'mav-z'" in r.stderr, r.stderr
    shutil.copyfile(certs / "agent-1.pem", certs / "agent-2.pem")
    r = host()
    assert r.returncode == 2 and "agent-2.pem: the certificate is for 'agent-1', not 'agent-2'" in r.stderr, r.stderr
    (certs / "agent-2.pem").unlink()
    r = host()
    assert r.returncode == 2 and "agent-2.pem: missing certificate file" in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1
    inv.write_text(inv.read_text().replace("agents = [5, 6, 7, 8, 9]", "agents = [5, 6, 7, 8, 9]\nrecorder = false"))
    r = host()
    assert r.returncode == 2 and "rendered from another version" in r.stderr, r.stderr
    assert leftover(str(out)) == []


def test_made_configs_turn_zenoh_shared_memory_off_and_a_file_decides_for_itself(tmp_path):
    from mavswarm.wire import zconf

    for mode in ("client", "router"):
        conf = zconf.make_config(mode, ["tcp/127.0.0.1:7447"])
        assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
        queue = json.loads(conf.get_json("transport/link/tx/queue/size/real_time"))
        assert queue == (zconf.REAL_TIME_QUEUE if mode == "router" else 2)  # a router's links only
    own = tmp_path / "own.json5"
    own.write_text('{ mode: "client", transport: { shared_memory: { enabled: true } } }')
    conf = zconf.make_config("client", None, None, own)
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is True


def test_the_worlds_session_queues_a_ticks_burst_and_keeps_what_a_config_file_set(tmp_path):
    """The world's links queue ``REAL_TIME_QUEUE`` real-time batches (its link to the router carries every frame and
    image of a tick) and wait 1.5 frames before a realtime drop, where its config leaves Zenoh's defaults;
    what a config file set stays."""
    from mavswarm.wire import zconf
    from mavswarm.world.node import DROP_WAIT_US, session_config

    size, wait = "transport/link/tx/queue/size/real_time", "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
    for mode, want_wait in (("lockstep", 1000), ("realtime", DROP_WAIT_US)):
        conf = session_config(zconf.make_config("peer", None, ["tcp/127.0.0.1:0"]), mode)
        assert json.loads(conf.get_json(size)) == zconf.REAL_TIME_QUEUE
        assert json.loads(conf.get_json(wait)) == want_wait
    own = tmp_path / "own.json5"
    own.write_text('{ mode: "client", transport: { link: { tx: { queue: { size: { real_time: 4 }, '
                   'congestion_control: { drop: { wait_before_drop: 2000 } } } } } } }')
    conf = session_config(zconf.make_config("client", None, None, own), "realtime")
    assert json.loads(conf.get_json(size)) == 4 and json.loads(conf.get_json(wait)) == 2000
