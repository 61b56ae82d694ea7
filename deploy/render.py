"""``mavswarm deploy render``: an inventory -> what Zenoh, systemd and docker compose take, for each host.

Written under ``OUT``::

    inventory.toml                 the inventory rendered (a copy)
    authority/ca.pem, ca.key       the deployment's certificate authority: keep ca.key off the vehicles
    operator/                      the operator's and the live view's keys, certificates and client configs (a ground station)
    hosts/<host>/
        ca.pem                     the authority's certificate (what every session trusts)
        router.json5               the host's Zenoh router: mutual TLS, its links, the access control
        certs/<identity>.pem/.key  one key pair per identity on the host (router-<host>, world, agent-<i>, ...)
        zenoh/<identity>.json5     each process's client config (mutual TLS to the host's router)
        scenario.toml              the scenario, when it is a file
        systemd/*.service          mavswarm-router, -world, -recorder, the template mavswarm-agent@.service
        compose.yaml               the same processes for docker compose (host networking)

Paths inside the configs are absolute: those of ``OUT/hosts/<host>`` or, with ``install_dir``, of
``install_dir/<host>`` where the folder will be copied on that host. Rendering again keeps the authority
(deployed hosts keep trusting it) and issues new certificates.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from mavswarm.deploy import pki
from mavswarm.deploy.inventory import OPERATOR, VIEWER, Host, Inventory, agent_identity, router_identity
from mavswarm.recorder.node import EXIT_CUT
from mavswarm.scenario import BUILTIN
from mavswarm.wire import zconf

ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
# A router declares its links dead after this much silence (Zenoh's default is 10 s): a host cut off is
# noticed within 1.5 s, its agents' liveliness tokens go, and a lockstep world stops waiting for them. Keep-
# alives go every lease / 4. Client sessions keep Zenoh's default lease, so a busy process is not dropped.
LEASE_MS = 1500
WORLD_GRACE_S = 10.0  # an agent leaves when the world's token stayed away this long (not at a link outage)


@dataclass(frozen=True)
class Role:
    """What one identity may do, as key expressions: the access-control policy is derived from this."""

    publish: tuple[str, ...] = ()  # may put
    subscribe: tuple[str, ...] = ()  # may receive
    tokens: tuple[str, ...] = ()  # may declare these liveliness tokens
    watch: tuple[str, ...] = ()  # may see these liveliness tokens


def roles(inv: Inventory) -> dict[str, Role]:
    ns = inv.namespace
    out = {
        "world": Role(publish=(f"{ns}/world/**", f"{ns}/agent/*/sensors", f"{ns}/agent/*/camera/**"),
                      subscribe=(f"{ns}/agent/*/setpoint",), tokens=(f"{ns}/alive/world", f"{ns}/alive/epoch/*"),
                      watch=(f"{ns}/alive/**",)),
        "recorder": Role(subscribe=(f"{ns}/**",), tokens=(f"{ns}/alive/recorder",), watch=(f"{ns}/alive/**",)),
        # the operator is the ground station: it follows the run (mavswarm run's follower) and replays
        # recordings into the namespace, so it may publish and read everything
        OPERATOR: Role(publish=(f"{ns}/**",), subscribe=(f"{ns}/**",),
                       tokens=(f"{ns}/alive/launcher", f"{ns}/alive/replay", f"{ns}/alive/replay/**"),
                       watch=(f"{ns}/alive/**",)),
        # mavswarm view (a live Foxglove view) at the ground station: reads what the recorder reads, sends nothing
        VIEWER: Role(subscribe=(f"{ns}/**",), tokens=(f"{ns}/alive/viewer",), watch=(f"{ns}/alive/**",)),
    }
    for i in range(inv.agents):
        out[agent_identity(i)] = Role(publish=(f"{ns}/agent/{i}/setpoint", f"{ns}/agent/{i}/status"),
                                      subscribe=(f"{ns}/agent/{i}/sensors", f"{ns}/agent/{i}/camera/**"),
                                      tokens=(f"{ns}/alive/agent/{i}",), watch=(f"{ns}/alive/world", f"{ns}/alive/epoch/*"))
    return out


def router_zid(ca_pem: bytes, host: str) -> str:
    """The Zenoh ID a host's router runs with (fixed in its rendered config): 16 bytes derived from the
    deployment's authority and the host's name, so that rendering again keeps it. Never starting with 0
    (Zenoh reads the ID as a hexadecimal number)."""
    h = hashlib.sha256(ca_pem + b"\0router\0" + host.encode()).hexdigest()[:32]
    return ("1" + h[1:]) if h[0] == "0" else h


def access_control(inv: Inventory, zids: dict[str, str]) -> dict:
    """Zenoh's ``access_control`` section: deny by default; each identity's role allowed, by certificate
    common name. Ingress rules (what a process sends the router) and egress rules (what the router sends it)
    are separate, so a process may only send what it may publish and only receive what it may read.

    A router may route everything, so its subject is its certificate's name AND its Zenoh ID (``zids``: host
    -> the ID fixed in that router's config): a client session opened with a router's certificate and key
    but its own ID matches no subject and is denied everything. (A Zenoh ID is not a secret: whoever reads
    the router's config as well as its key can present both. Only the router's own user reads either.)"""
    ns = inv.namespace
    rules: list[dict] = [{"id": "routers", "permission": "allow", "flows": ["ingress", "egress"],
                          "messages": ALL_MESSAGES, "key_exprs": ["**"]}]
    subjects: list[dict] = [{"id": router_identity(h.name), "cert_common_names": [router_identity(h.name)],
                             "zids": [zids[h.name]]} for h in inv.hosts]
    policies: list[dict] = [{"id": "routers", "rules": ["routers"], "subjects": [router_identity(h.name) for h in inv.hosts]}]
    for ident, role in roles(inv).items():
        ids = []

        def rule(suffix: str, flow: str, messages: list[str], key_exprs: tuple[str, ...], ident=ident, ids=ids) -> None:
            if key_exprs:
                rules.append({"id": f"{ident}-{suffix}", "permission": "allow", "flows": [flow], "messages": messages,
                              "key_exprs": list(key_exprs)})
                ids.append(f"{ident}-{suffix}")

        # from the process
        rule("publish", "ingress", ["put", "delete"], role.publish)
        rule("subscribe", "ingress", ["declare_subscriber"], role.subscribe)
        rule("token", "ingress", ["liveliness_token"], role.tokens)
        rule("watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], role.watch)
        # to the process: the data it reads, the tokens it watches, and who subscribes in the namespace (a
        # publisher needs to hear of its subscribers)
        rule("receive", "egress", ["put", "delete"], role.subscribe)
        rule("see", "egress", ["liveliness_token", "reply"], role.watch)
        rule("interest", "egress", ["declare_subscriber"], (f"{ns}/**",))
        subjects.append({"id": ident, "cert_common_names": [ident]})  # a client's ID is its own: not pinned
        policies.append({"id": ident, "rules": ids, "subjects": [ident]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _tls(root: Path, ident: str, *, listen: bool) -> dict:
    t = {"root_ca_certificate": str(root / "ca.pem"), "enable_mtls": True,
         "connect_private_key": str(root / "certs" / f"{ident}.key"),
         "connect_certificate": str(root / "certs" / f"{ident}.pem"), "verify_name_on_connect": True,
         "close_link_on_expiration": True}
    if listen:
        t["listen_private_key"] = t["connect_private_key"]
        t["listen_certificate"] = t["connect_certificate"]
    return t


def _transport(tls: dict, lease: bool) -> dict:
    link: dict = {"tls": tls}
    if lease:  # a router's (why the queue: wire.zconf.REAL_TIME_QUEUE)
        link["tx"] = {"lease": LEASE_MS, "keep_alive": 4, "queue": {"size": {"real_time": zconf.REAL_TIME_QUEUE}}}
    return {"link": link, "shared_memory": {"enabled": zconf.SHARED_MEMORY}}  # why: wire.zconf.SHARED_MEMORY


def router_config(inv: Inventory, host: Host, root: Path, zids: dict[str, str]) -> dict:
    return {
        "id": zids[host.name],
        "mode": "router",
        "listen": {"endpoints": [host.endpoint]},
        "connect": {"endpoints": [p.endpoint for p in inv.peers_of(host.name)]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": _transport(_tls(root, router_identity(host.name), listen=True), lease=True),
        "access_control": access_control(inv, zids),
    }


def client_config(host: Host, root: Path, ident: str) -> dict:
    return {
        "mode": "client",
        "connect": {"endpoints": [host.endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": _transport(_tls(root, ident, listen=False), lease=False),
    }


def scenario_arg(inv: Inventory, root: Path) -> str:
    return inv.scenario if inv.scenario in BUILTIN else str(root / "scenario.toml")


def commands(inv: Inventory, host: Host, root: Path, mavswarm: list[str], record_out: str | None = None) -> dict[str, list[str]]:
    """Each process of ``host``: its name -> argv (``mavswarm`` is how to run the CLI)."""
    sc = scenario_arg(inv, root)
    common = ["--namespace", inv.namespace]

    def conf(ident: str) -> list[str]:
        return ["--config", str(root / "zenoh" / f"{ident}.json5")]

    out = {"router": mavswarm + ["router", "--config", str(root / "router.json5")]}
    if host.recorder:
        scen = inv.flown
        facts = {"scenario": scen.name, "seed": scen.run.seed, "agents": inv.agents, "mode": inv.mode, "vehicles": "sim",
                 "duration_s": scen.run.duration_s, "inventory": inv.path.name}
        rec = mavswarm + ["record", "--attach", str(root / "scenario.toml"), "--camera-every", str(scen.record.camera_every),
                          "--camera-jpeg", str(scen.record.camera_jpeg), "--compression", scen.record.compression]
        rec += [a for k, v in facts.items() for a in ("--meta", f"{k}={v}")]
        rec += ["--out", record_out] if record_out else []
        out["recorder"] = rec + common + conf("recorder")
    if host.world:
        world = mavswarm + ["world", "--scenario", sc, "--agents", str(inv.agents), "--mode", inv.mode]
        world += ["--await", "recorder"] if any(h.recorder for h in inv.hosts) else []
        out["world"] = world + common + conf("world")
    for i in host.agents:
        out[agent_identity(i)] = agent_command(inv, root, mavswarm, str(i))
    return out


def agent_command(inv: Inventory, root: Path, mavswarm: list[str], i: str) -> list[str]:
    """Agent ``i``'s argv (``i`` an index, or systemd's ``%i`` in the template unit)."""
    return mavswarm + ["agent", "--id", i, "--scenario", scenario_arg(inv, root), "--agents", str(inv.agents),
                       "--exit-with-world", "--world-grace", repr(WORLD_GRACE_S), "--namespace", inv.namespace,
                       "--config", str(root / "zenoh" / f"{agent_identity(i)}.json5")]


def _dump(path: Path, obj: dict, header: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"// {header}\n// Generated by mavswarm deploy render; JSON is valid JSON5.\n" + json.dumps(obj, indent=2) + "\n")


def render(inv: Inventory, out: Path, install_dir: Path | None = None, exe: str = "/usr/local/bin/mavswarm") -> list[Path]:
    """Write everything the deployment needs under ``out``; returns the host folders."""
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "inventory.toml").write_text(inv.source)
    ca_cert, ca_key = out / "authority" / "ca.pem", out / "authority" / "ca.key"
    if ca_cert.exists() and ca_key.exists():
        ca = pki.load_authority(ca_cert, ca_key)
    else:
        ca = pki.new_authority(f"mavswarm {inv.namespace} authority")
        pki.save_authority(ca, ca_cert, ca_key)
    folders = []
    zids = {h.name: router_zid(ca_cert.read_bytes(), h.name) for h in inv.hosts}
    for host in inv.hosts:
        folder = out / "hosts" / host.name
        root = (install_dir / host.name) if install_dir else folder
        if (folder / "certs").exists():
            shutil.rmtree(folder / "certs")  # identities moved elsewhere must not linger here
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ca_cert, folder / "ca.pem")
        # what the processes fly (a scenario file) or what the recorder attaches (always)
        (folder / "scenario.toml").write_text(inv.flown.source)
        rid = router_identity(host.name)
        pki.issue(ca, rid, folder / "certs" / f"{rid}.pem", folder / "certs" / f"{rid}.key", days=inv.cert_days,
                  addresses=(host.address,), dns=(host.name,))
        _dump(folder / "router.json5", router_config(inv, host, root, zids), f"Zenoh router of host {host.name} ({rid})")
        for ident in host.identities():
            pki.issue(ca, ident, folder / "certs" / f"{ident}.pem", folder / "certs" / f"{ident}.key", days=inv.cert_days)
            _dump(folder / "zenoh" / f"{ident}.json5", client_config(host, root, ident),
                  f"Zenoh client config of {ident} on host {host.name}")
        _systemd(inv, host, root, folder / "systemd", exe)
        _compose(inv, host, root, folder / "compose.yaml")
        folders.append(folder)
    # the operator's credentials: a client of the world's host router, from wherever the operator sits
    op = out / "operator"
    op_root = (install_dir / "operator") if install_dir else op
    op.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(ca_cert, op / "ca.pem")
    for ident, what in ((OPERATOR, "the operator"), (VIEWER, "the live view (mavswarm view)")):
        pki.issue(ca, ident, op / "certs" / f"{ident}.pem", op / "certs" / f"{ident}.key", days=inv.cert_days)
        _dump(op / "zenoh" / f"{ident}.json5", client_config(inv.world_host, op_root, ident),
              f"Zenoh client config of {what} (connects to host {inv.world_host.name})")
    return folders


# What every rendered unit runs with (systemd.exec(5)): a user of its own that exists only while it runs
# (DynamicUser: it owns no file, so it reads none of the host folder's 0600 keys), its own key, certificate
# and the CA handed in by systemd (LoadCredential: copies in /run/credentials/<unit>/ that only it reads;
# wire.zconf picks them up), a read-only system without homes, devices, kernel knobs, capabilities or
# privileged system calls, and sockets for the network only. No MemoryDenyWriteExecute: Numba (agents,
# world) compiles to executable memory. `systemd-analyze security --offline=true` rates each unit <= 3.0
# (tests/test_deploy.py).
HARDENING = """\
DynamicUser=yes
NoNewPrivileges=yes
ProtectSystem=strict
ProtectHome=yes
PrivateTmp=yes
PrivateDevices=yes
PrivateUsers=yes
ProtectKernelTunables=yes
ProtectKernelModules=yes
ProtectKernelLogs=yes
ProtectControlGroups=yes
ProtectClock=yes
ProtectHostname=yes
ProtectProc=invisible
RestrictAddressFamilies=AF_INET AF_INET6 AF_UNIX AF_NETLINK
RestrictNamespaces=yes
RestrictRealtime=yes
RestrictSUIDSGID=yes
LockPersonality=yes
CapabilityBoundingSet=
AmbientCapabilities=
SystemCallArchitectures=native
SystemCallFilter=@system-service
SystemCallFilter=~@privileged
UMask=0077
DevicePolicy=closed
KeyringMode=private
"""


def _credentials(root: Path, ident: str) -> str:
    """LoadCredential lines: the unit's own key and certificate and the CA, by their file names."""
    return "".join(f"LoadCredential={name}:{path}\n" for name, path in (
        ("ca.pem", root / "ca.pem"), (f"{ident}.pem", root / "certs" / f"{ident}.pem"),
        (f"{ident}.key", root / "certs" / f"{ident}.key")))


def _systemd(inv: Inventory, host: Host, root: Path, folder: Path, exe: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.service"):
        old.unlink()
    cmds = commands(inv, host, root, [exe])
    unit = """\
[Unit]
Description={desc}
{deps}
[Service]
Type=simple
WorkingDirectory={workdir}
ExecStart={cmd}
Restart={restart}
RestartSec=1
KillSignal=SIGINT
TimeoutStopSec=10
StandardOutput=journal
StandardError=journal
{own}{hardening}
[Install]
WantedBy=multi-user.target
"""
    after = "After=network-online.target\nWants=network-online.target\n"
    dep = "After=network-online.target mavswarm-router.service\nWants=network-online.target\nRequires=mavswarm-router.service\n"
    numba = "CacheDirectory={d}\nEnvironment=NUMBA_CACHE_DIR=/var/cache/{d}\n"  # compiled once per unit, not per start

    def write(name: str, desc: str, deps: str, cmd: str, restart: str, own: str, workdir: Path | str = root) -> None:
        (folder / name).write_text(unit.format(desc=desc, deps=deps, workdir=workdir, cmd=cmd, restart=restart, own=own,
                                               hardening=HARDENING))

    write("mavswarm-router.service", f"mavswarm Zenoh router of host {host.name}", after, " ".join(cmds["router"]),
          "always", _credentials(root, router_identity(host.name)))
    if host.world:
        write("mavswarm-world.service", "mavswarm world", dep, " ".join(cmds["world"]), "on-failure",
              _credentials(root, "world") + numba.format(d="mavswarm-world"))
    if host.recorder:
        # the recording goes to the unit's own state folder (/var/lib/mavswarm-recorder/runs/)
        write("mavswarm-recorder.service", "mavswarm recorder (MCAP in /var/lib/mavswarm-recorder/runs/)", dep,
              " ".join(cmds["recorder"]), "on-failure", _credentials(root, "recorder") + "StateDirectory=mavswarm-recorder\n"
              # a recording cut by a full disk (recorder.node.EXIT_CUT) is not restarted: nothing would change
              + f"RestartPreventExitStatus={EXIT_CUT}\n",
              workdir="/var/lib/mavswarm-recorder")
    if host.agents:
        write("mavswarm-agent@.service", "mavswarm agent %i", dep, " ".join(agent_command(inv, root, [exe], "%i")),
              "on-failure", _credentials(root, "agent-%i") + numba.format(d="mavswarm-agent-%i"))


def _yaml_list(items: list[str]) -> str:
    return "[" + ", ".join(json.dumps(s) for s in items) + "]"


COMPOSE_UID = {"router": 61000, "world": 61001, "recorder": 61002}  # agent i: 61100 + i


def _compose_uid(name: str) -> int:
    return COMPOSE_UID[name] if name in COMPOSE_UID else 61100 + int(name.split("-", 1)[1])


def _compose(inv: Inventory, host: Host, root: Path, path: Path) -> None:
    """Each service runs as a user of its own (``user:``) and mounts only its own files, read-only: its Zenoh
    config, key and certificate, the CA, the scenario (the recorder also its runs/ folder). The keys are
    the host's 0600 files: ``compose-owners.sh`` (rendered beside) gives each to its service's user."""
    from mavswarm import __version__

    cmds = commands(inv, host, root, [])
    lines = [f"# docker compose for host {host.name}: its Zenoh router and its mavswarm processes.",
             "# Build the image once from the repository: docker build -t mavswarm:" + __version__ + " .",
             "# Once, as root, in this folder: sh compose-owners.sh (each key readable by its service's user only).",
             f"name: mavswarm-{host.name}",
             "services:"]
    owners = ["#!/bin/sh", f"# host {host.name}: each docker compose service's key, readable by that service's user only",
              "set -eu", 'cd "$(dirname "$0")"']
    for name, argv in cmds.items():
        ident = router_identity(host.name) if name == "router" else name
        uid = _compose_uid(name)
        conf = root / ("router.json5" if name == "router" else f"zenoh/{ident}.json5")
        files = [conf, root / "ca.pem", root / "certs" / f"{ident}.pem", root / "certs" / f"{ident}.key", root / "scenario.toml"]
        lines += [f"  {name}:",
                  f"    image: mavswarm:{__version__}",
                  f'    user: "{uid}:{uid}"',
                  "    network_mode: host",
                  "    read_only: true",
                  "    cap_drop: [ALL]",
                  "    security_opt: [no-new-privileges:true]",
                  "    tmpfs: [/tmp]",
                  f"    restart: {'unless-stopped' if name == 'router' else 'on-failure'}",
                  f"    working_dir: {json.dumps(str(root))}",
                  f"    command: {_yaml_list(argv)}",
                  "    volumes:"]
        lines += [f"      - {json.dumps(f'{f}:{f}:ro')}" for f in files]
        owners.append(f"chown {uid}:{uid} certs/{ident}.key && chmod 0400 certs/{ident}.key")
        if name == "recorder":
            lines.append(f"      - {json.dumps(f'{root}/runs:{root}/runs')}")
            owners.append(f"mkdir -p runs && chown {uid}:{uid} runs && chmod 0700 runs")
        if name.startswith("agent-") or name == "world":
            lines += ["    environment:", "      NUMBA_CACHE_DIR: /tmp/numba"]
        if name != "router":
            lines += ["    depends_on:", "      - router"]
    path.write_text("\n".join(lines) + "\n")
    (path.parent / "compose-owners.sh").write_text("\n".join(owners) + "\n")


def default_out(inventory: Path) -> Path:
    return inventory.with_name(inventory.stem + ".deploy")
