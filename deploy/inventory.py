"""Inventories: which hosts a swarm runs on and what runs where (versioned TOML, validated like scenarios).

An inventory names each host (its address and router port) and places on it the world, the recorder and
agents. ``mavswarm deploy render`` turns it into what Zenoh, systemd and docker compose take; ``mavswarm
host`` starts one host's share. Every error names the field and what is allowed.
"""

from __future__ import annotations

import ipaddress
import re
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from mavswarm.scenario import BUILTIN, Scenario, ScenarioError, load
from mavswarm.wire.keys import check_namespace

INVENTORY_VERSION = 1
_NAME_RE = re.compile(r"^[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?$")
_TOP = {"version", "namespace", "scenario", "agents", "mode", "port", "core", "cert_days", "host"}
_HOST = {"name", "address", "port", "world", "recorder", "agents"}


class InventoryError(ValueError):
    """An inventory that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    port: int
    world: bool = False
    recorder: bool = False
    agents: tuple[int, ...] = ()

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
        ids = [router_identity(h.name) for h in self.hosts] + [OPERATOR]
        return ids + [i for h in self.hosts for i in h.identities()]

    @cached_property
    def flown(self) -> Scenario:
        """The scenario the deployment flies (read once)."""
        return load(self.scenario).with_overrides(agents=self.agents)


def _type(where: str, value, tp, what: str):
    if tp is int and isinstance(value, bool) or not isinstance(value, tp):
        raise InventoryError(f"{where}: expected {what}, got {value!r}")
    return value


def load_inventory(path: Path) -> Inventory:  # noqa: C901 - a validator of its own; one validator for both formats is issue 20's item 3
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
    for key in data:
        if key not in _TOP:
            raise InventoryError(f"{where}: unknown field {key!r}; allowed: {', '.join(sorted(_TOP))}")
    if "version" not in data:
        raise InventoryError(f"{where}: missing field 'version' (allowed: {INVENTORY_VERSION})")
    if data["version"] != INVENTORY_VERSION:
        raise InventoryError(f"{where}: version {data['version']!r} is not supported (allowed: {INVENTORY_VERSION})")
    ns = _type(f"{where}: namespace", data.get("namespace", "mavswarm"), str, "a string")
    try:
        check_namespace(ns)
    except ValueError as exc:
        raise InventoryError(f"{where}: namespace: {exc}") from None
    scenario = _type(f"{where}: scenario", data.get("scenario", "sim1"), str, "a built-in name or a TOML path")
    if scenario not in BUILTIN:
        p = Path(scenario)
        scenario = str((p if p.is_absolute() else path.parent / p).resolve())
    mode = _type(f"{where}: mode", data.get("mode", "lockstep"), str, "a string")
    if mode not in ("lockstep", "realtime"):
        raise InventoryError(f"{where}: mode {mode!r}: allowed: lockstep, realtime")
    port = _port(f"{where}: port", data.get("port", 7447))
    cert_days = _type(f"{where}: cert_days", data.get("cert_days", 365), int, "an integer number of days")
    if cert_days < 1:
        raise InventoryError(f"{where}: cert_days {cert_days}: must be >= 1")
    try:
        sc = load(scenario)
    except ScenarioError as exc:
        raise InventoryError(f"{where}: scenario: {exc}") from None
    agents = data.get("agents", sc.swarm.agents)
    _type(f"{where}: agents", agents, int, "an integer >= 1")
    if agents < 1:
        raise InventoryError(f"{where}: agents {agents}: must be >= 1")

    raw_hosts = data.get("host")
    if not isinstance(raw_hosts, list) or not raw_hosts or not all(isinstance(h, dict) for h in raw_hosts):
        raise InventoryError(f"{where}: expected at least one [[host]] table")
    hosts: list[Host] = []
    placed: dict[int, str] = {}
    endpoints: dict[tuple[str, int], str] = {}
    for k, h in enumerate(raw_hosts):
        hw = f"{where}: host[{k}]"
        for key in h:
            if key not in _HOST:
                raise InventoryError(f"{hw}: unknown field {key!r}; allowed: {', '.join(sorted(_HOST))}")
        for key in ("name", "address"):
            if key not in h:
                raise InventoryError(f"{hw}: missing field {key!r}")
        name = _type(f"{hw}.name", h["name"], str, "a string")
        if not _NAME_RE.match(name):
            raise InventoryError(f"{hw}.name {name!r}: use lower-case letters, digits and '-' (a DNS label)")
        if any(o.name == name for o in hosts):
            raise InventoryError(f"{hw}.name {name!r}: another host has this name")
        hw = f"{where}: host {name!r}"
        address = _type(f"{hw}.address", h["address"], str, "an IP address")
        try:
            address = str(ipaddress.ip_address(address))
        except ValueError:
            raise InventoryError(f"{hw}.address {address!r}: expected an IPv4 or IPv6 address") from None
        hport = _port(f"{hw}.port", h.get("port", port))
        if (address, hport) in endpoints:
            raise InventoryError(f"{hw}: address {address} port {hport} is already host {endpoints[(address, hport)]!r}'s")
        endpoints[(address, hport)] = name
        ids = h.get("agents", [])
        if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            raise InventoryError(f"{hw}.agents: expected a list of agent indices, got {ids!r}")
        for i in ids:
            if not 0 <= i < agents:
                raise InventoryError(f"{hw}.agents: agent {i} does not exist (the swarm has agents 0..{agents - 1})")
            if i in placed:
                raise InventoryError(f"{hw}.agents: agent {i} is placed twice (also on host {placed[i]!r})")
            placed[i] = name
        hosts.append(Host(name, address, hport, _type(f"{hw}.world", h.get("world", False), bool, "true or false"),
                          _type(f"{hw}.recorder", h.get("recorder", False), bool, "true or false"), tuple(ids)))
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
    core = data.get("core")
    if core is not None:
        _type(f"{where}: core", core, str, "a host name")
        if core not in {h.name for h in hosts}:
            raise InventoryError(f"{where}: core {core!r} is not a host; hosts: {', '.join(h.name for h in hosts)}")
    return Inventory(path.resolve(), ns, scenario, agents, mode, tuple(hosts), core, cert_days, text)


def _port(where: str, v) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 65535:
        raise InventoryError(f"{where}: expected a port number 1-65535, got {v!r}")
    return v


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
