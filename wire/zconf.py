"""Build a Zenoh ``Config`` from the ``--connect``/``--listen``/``--config`` flags every command shares."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import zenoh

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"

# Zenoh's shared memory is off in every config mavswarm makes (the generated files say so too; a config
# file of your own decides for itself). With it on (Zenoh 1.x's default), every session that sends a
# message over 3 kB keeps a 16 MB pool in /dev/shm, and the router and the recorder map the pool of each:
# a 100-agent sim1 held 4.1 GB PSS in all, router 765 MB and recorder 829 MB; off, 1.2 GB (30 and 35 MB),
# agents 24 -> 10 MB each, and no run got slower (27-agent sim1, 10-agent image mode), since mavswarm's
# messages are small and Python, not copying, is what each one costs.
SHARED_MEMORY = False

# Zenoh's own threads stay as Zenoh sets them. Tried: one receiving thread per process instead of two
# (ZENOH_RUNTIME='(rx: (worker_threads: 1))'; with two, both woke for each message): all processes' CPU per
# simulated second -6 % in sim1 (bench/ab_rtf.py, 6 pairs; rtf +5 %, noise-sized), but a cut link's lease then
# expired only behind the blocked read: the world waited more than the 3 s cut of tests/test_netns.py for the
# host that was gone (1.5 s with two threads). A fault that must be seen in time beats 6 % of CPU.

# A router's links, and the world's, queue this many batches of real-time priority (Zenoh's default: 2). Sensor
# frames and setpoints go out express (a batch each), so on the link to the recorder, which carries every key, a
# tick's burst of 27 sensor frames overran two batches whenever the router's sending task was a moment late, and
# DROP congestion control dropped them after 1 ms: a 3-minute realtime sim1 recording missed 4 430 sensor
# frames (up to 11 % of one agent's in 30 minutes), 472 with 16, the router's RSS the same
# (bench/long_flight.py, AMD EPYC, 2026-12-22). 16 is Zenoh 1.10's most (RBLEN): with 17 the router panics
# on its first link. The agents' own links, one frame a tick each, never filled; a slow or dead subscriber
# still loses its own frames, nobody else's. The world's own link to the router carries the same burst (each
# frame goes to its agent and, through the router, to the recorder): with two batches every put of a lockstep
# tick waited for Zenoh's sending task (120 µs of wall time for 25 µs of CPU a frame, 48 / 16 with 16), so the
# world's session takes 16 as well (world.node.session_config): sim1 rtf x1.05 and x1.03, the floor of 27 null
# agents x1.12, all processes' CPU x0.90-0.95 (bench/ab_rtf.py, 2026-12-23), the world's PSS the same; in image
# mode it was not seen to pay (exp4 x0.89, x0.99) and stays at Zenoh's 2.
REAL_TIME_QUEUE = 16


def add_args(parser: argparse.ArgumentParser, *, default_mode: str = "client") -> None:
    parser.add_argument(
        "--connect", "-e", action="append", default=None, metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_ROUTER} for clients)",
    )
    parser.add_argument(
        "--listen", "-l", action="append", default=None, metavar="ENDPOINT",
        help="Zenoh endpoint to listen on (repeatable)",
    )
    parser.add_argument("--config", "-c", type=Path, default=None, help="Zenoh JSON5 config file")
    parser.add_argument("--namespace", default="mavswarm", help="key namespace (default: mavswarm)")
    if default_mode == "client":
        parser.add_argument("--zenoh-mode", dest="zenoh_mode", choices=("client", "peer"), default="client",
                            help="client (default: everything through the router) or peer (direct links to the peers "
                                 "it --connects to, the router for the rest; a peer listens, on --listen or a free "
                                 "loopback port)")
    else:
        parser.set_defaults(zenoh_mode=default_mode)
    parser.add_argument("--shared-memory", action="store_true",
                        help="take and pass Zenoh shared-memory buffers (processes of one host; mavswarm run sets it "
                             "in image mode with raw images: the world's images reach the agents without a copy)")


def make_config(
    mode: str,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    config_file: Path | None = None,
    shared_memory: bool = False,
) -> zenoh.Config:
    """A Zenoh config in ``mode`` ("client", "peer" or "router") with multicast scouting off; with
    ``shared_memory`` it takes and passes Zenoh shared-memory buffers (processes of one host: image mode's raw
    images go from the world's pool to the agents without a copy through a socket), without the implicit
    per-session pools (``transport_optimization``, the memory SHARED_MEMORY = False was measured to save).

    Clients connect to ``connect`` (default the local router); nothing is discovered implicitly, so
    which process talks to which is exactly what the flags say.
    """
    conf = load_file(config_file) if config_file else zenoh.Config()
    if config_file is None or mode != "client":
        # a config file chooses its own mode (a generated client config stays a client)
        conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if config_file is None:
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(SHARED_MEMORY or shared_memory))
        if shared_memory and not SHARED_MEMORY:
            conf.insert_json5("transport/shared_memory/transport_optimization/enabled", "false")
        if mode == "router":
            conf.insert_json5("transport/link/tx/queue/size/real_time", str(REAL_TIME_QUEUE))
            # peers that link to each other and to this router are not brokered by it as well (as rmw_zenoh's
            # router: gossip is off, so it could not see that they are linked); clients always are
            conf.insert_json5("routing/router/peers_failover_brokering", "false")
    if mode == "peer":
        # a peer links to exactly the endpoints it is given (no gossip: 27 agents would otherwise mesh with
        # each other, 351 links that carry nothing) and listens, as peers must
        conf.insert_json5("scouting/gossip/enabled", "false")
        if not listen and not (config_file and json.loads(conf.get_json("listen/endpoints"))):
            listen = ["tcp/127.0.0.1:0"]
    if mode == "client" and not connect and not (config_file and json.loads(conf.get_json("connect/endpoints"))):
        connect = [DEFAULT_ROUTER]
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    return conf


class ConfigError(ValueError):
    """A Zenoh config file that cannot be used; the message names the file."""


TLS_FILES = ("root_ca_certificate", "connect_private_key", "connect_certificate", "listen_private_key",
             "listen_certificate")


def load_file(path: Path) -> zenoh.Config:
    if not Path(path).is_file():
        raise ConfigError(f"--config {path}: no such file")
    try:
        conf = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ConfigError(f"--config {path}: not a Zenoh config Zenoh accepts: {exc}") from None
    credentials = os.environ.get("CREDENTIALS_DIRECTORY")
    if credentials:
        use_credentials(conf, Path(credentials))
    return conf


def use_credentials(conf: zenoh.Config, folder: Path) -> None:
    """Under systemd (``LoadCredential=``, the rendered units): each TLS file the config names is read from the
    unit's credentials folder instead when a file of the same name is there — a copy only this unit's user
    may read, so the process needs no access to the host folder's keys."""
    tls = json.loads(conf.get_json("transport/link/tls"))
    for k in TLS_FILES:
        if tls.get(k) and (folder / Path(tls[k]).name).is_file():
            conf.insert_json5(f"transport/link/tls/{k}", json.dumps(str(folder / Path(tls[k]).name)))


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    return make_config(args.zenoh_mode, args.connect, args.listen, args.config, getattr(args, "shared_memory", False))

