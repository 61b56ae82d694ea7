"""Inventories: which hosts a swarm runs on and what runs where (versioned TOML, validated like scenarios).

An inventory names each host (its address and router port) and places on it the world, the recorder and
agents. ``mavswarm deploy render`` turns it into what Zenoh, systemd and docker compose take; ``mavswarm
host`` starts one host's share. Every error names the field and what is allowed.
"""

from __future__ import annotations

import ipaddress
import re
import tomllib
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

from mavswarm.fields import build, check_version, spec
from mavswarm.scenario import BUILTIN, Scenario, ScenarioError, load
from mavswarm.wire.keys import check_namespace

INVENTORY_VERSION = 1
_NAME_RE = re.compile(r"^[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?$")


class InventoryError(ValueError):
    """An inventory that cannot be used; the message names the file and the field."""


def _dns_label(name: str) -> str:
    if not _NAME_RE.match(name):
        raise ValueError(f"{name!r}: use lower-case letters, digits and '-' (a DNS label)")
    return name


def _ip(address: str) -> str:
    try:
        return str(ipaddress.ip_address(address))
    except ValueError:
        raise ValueError(f"{address!r}: expected an IPv4 or IPv6 address") from None


def _namespace(ns: str) -> str:
    check_namespace(ns)
    return ns


@dataclass(frozen=True)
class Host:
    """One ``[[host]]`` table: a machine, its router and what runs on it."""

    name: str = spec(check=_dns_label)  # its router's identity is router-NAME
    address: str = spec(check=_ip)  # the address its router listens on and the others connect to
    port: int | None = spec(None, ge=1, le=65535)  # its router's mutual-TLS port; None: the inventory's port
    world: bool = False
    recorder: bool = False
    agents: tuple[int, ...] = spec((), ge=0)  # the agent indices it runs

    @property
    def endpoint(self) -> str:
        """The host's router endpoint (mutual TLS)."""
        addr = f"[{self.address}]" if ":" in self.address else self.address
        return f"tls/{addr}:{self.port}"

    def identities(self) -> list[str]:
        """The process identities that run on this host (each has its certificate)."""
        out = ["world"] if self.world else []
        out += ["recorder"] if self.recorder else []
        return out + [agent_identity(i) for i in self.agents]


def agent_identity(i: int | str) -> str:
    return f"agent-{i}"


def router_identity(host: str) -> str:
    return f"router-{host}"


OPERATOR = "operator"
VIEWER = "viewer"  # mavswarm view at the ground station: reads everything, publishes nothing


@dataclass(frozen=True)
class Inventory:
    path: Path
    namespace: str
    scenario: str  # a built-in name or an absolute path
    agents: int
    mode: str
    hosts: tuple[Host, ...]
    core: str | None  # None: every router connects to those listed before it (a mesh)
    cert_days: int
    source: str

    def host(self, name: str) -> Host:
        for h in self.hosts:
            if h.name == name:
                return h
        raise InventoryError(f"{self.path}: no host named {name!r}; hosts: {', '.join(h.name for h in self.hosts)}")

    @property
    def world_host(self) -> Host:
        return next(h for h in self.hosts if h.world)

    def peers_of(self, name: str) -> list[Host]:
        """The routers that host ``name``'s router connects to."""
        if self.core is not None:
            return [] if name == self.core else [self.host(self.core)]
        names = [h.name for h in self.hosts]
        return list(self.hosts[: names.index(name)])

    def identities(self) -> list[str]:
        """Every identity the deployment issues a certificate to."""
        ids = [router_identity(h.name) for h in self.hosts] + [OPERATOR, VIEWER]
        return ids + [i for h in self.hosts for i in h.identities()]

    @cached_property
    def flown(self) -> Scenario:
        """The scenario the deployment flies (read once)."""
        return load(self.scenario).with_overrides(agents=self.agents)


@dataclass(frozen=True)
class _File:
    """The inventory file's top level, each field as the validator (mavswarm.fields) reads it."""

    version: int = spec(choices=(INVENTORY_VERSION,))
    namespace: str = spec("mavswarm", check=_namespace)
    scenario: str = "sim1"  # a built-in name or a TOML path (relative to the inventory)
    agents: int | None = spec(None, gt=0)  # None: the scenario's
    mode: str = spec("lockstep", choices=("lockstep", "realtime"))
    port: int = spec(7447, ge=1, le=65535)
    core: str | None = None  # None: every router connects to those listed before it (a mesh)
    cert_days: int = spec(365, ge=1)
    host: tuple[Host, ...] = ()


def _placed(f: _File, agents: int, where: str) -> list[Host]:
    """The hosts, each with its port, once checked against each other: unique names and endpoints, every agent
    0..agents-1 on exactly one host, one world, at most one recorder."""
    if not f.host:
        raise InventoryError(f"{where}: expected at least one [[host]] table")
    hosts: list[Host] = []
    placed: dict[int, str] = {}
    endpoints: dict[tuple[str, int], str] = {}
    for h in f.host:
        hw = f"{where}: host {h.name!r}"
        if any(o.name == h.name for o in hosts):
            raise InventoryError(f"{hw}.name: another host has this name")
        h = replace(h, port=f.port if h.port is None else h.port)
        if (h.address, h.port) in endpoints:
            raise InventoryError(f"{hw}: address {h.address} port {h.port} is already host {endpoints[(h.address, h.port)]!r}'s")
        endpoints[(h.address, h.port)] = h.name
        for i in h.agents:
            if not i < agents:
                raise InventoryError(f"{hw}.agents: agent {i} does not exist (the swarm has agents 0..{agents - 1})")
            if i in placed:
                raise InventoryError(f"{hw}.agents: agent {i} is placed twice (also on host {placed[i]!r})")
            placed[i] = h.name
        hosts.append(h)
    missing = [i for i in range(agents) if i not in placed]
    if missing:
        more = f" (and {len(missing) - 8} more)" if len(missing) > 8 else ""
        raise InventoryError(f"{where}: agents {', '.join(map(str, missing[:8]))}{more} are placed on no host "
                             f"(list each of 0..{agents - 1} in one host's agents)")
    for role in ("world", "recorder"):
        on = [h.name for h in hosts if getattr(h, role)]
        if len(on) > 1:
            raise InventoryError(f"{where}: {role} is placed on more than one host ({', '.join(on)})")
    if not any(h.world for h in hosts):
        raise InventoryError(f"{where}: no host runs the world (set world = true on one host)")
    return hosts


def load_inventory(path: Path) -> Inventory:
    """Read and validate an inventory: each field as declared (``_File``, ``Host``), then what relates them
    (every agent placed once, one world, unique names and endpoints, the core a host)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InventoryError(f"{path}: cannot read the inventory ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InventoryError(f"{path}: not valid TOML: {exc}") from None
    where = str(path)
    check_version(data, where, INVENTORY_VERSION, InventoryError)
    f = build(_File, data, where, InventoryError, name=lambda key: f"{where}: {key}")
    scenario = f.scenario
    if scenario not in BUILTIN:
        p = Path(scenario)
        scenario = str((p if p.is_absolute() else path.parent / p).resolve())
    try:
        sc = load(scenario)
    except ScenarioError as exc:
        raise InventoryError(f"{where}: scenario: {exc}") from None
    agents = sc.swarm.agents if f.agents is None else f.agents
    hosts = _placed(f, agents, where)
    if f.core is not None and f.core not in {h.name for h in hosts}:
        raise InventoryError(f"{where}: core {f.core!r} is not a host; hosts: {', '.join(h.name for h in hosts)}")
    return Inventory(path.resolve(), f.namespace, scenario, agents, f.mode, tuple(hosts), f.core, f.cert_days, text)


EXAMPLE = """\
# mavswarm inventory: which hosts the swarm runs on and what runs where.
# `mavswarm deploy render THIS_FILE --out DIR` writes each host's router config, certificates, access
# control, systemd units and docker compose file; `mavswarm host --inventory THIS_FILE --name HOST`
# starts one host's share.
version = 1
namespace = "mavswarm"
scenario = "exp4"        # a built-in scenario (sim1, sim2, exp3, exp4) or a TOML path beside this file
mode = "lockstep"        # lockstep or realtime
port = 7447              # every router's mutual-TLS port unless a host says otherwise
cert_days = 365          # how long the issued certificates are valid
# core = "ground"        # every router connects to this one; default: each connects to those listed before it

[[host]]
name = "ground"          # a DNS label; its router's identity is router-ground
address = "192.0.2.10"   # the address its router listens on and the others connect to
world = true
recorder = true

[[host]]
name = "mav-a"
address = "192.0.2.11"
agents = [0, 1, 2, 3, 4]

[[host]]
name = "mav-b"
address = "192.0.2.12"
agents = [5, 6, 7, 8, 9]
"""
