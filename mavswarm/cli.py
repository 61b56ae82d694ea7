"""The ``mavswarm`` command line."""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

from mavswarm import __version__
from wire import zconf
from wire.keys import check_namespace


class CliError(Exception):
    """A bad flag or input: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer >= 1") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v} is not an integer >= 1")
    return v


def nonnegative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer >= 0") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v} is not an integer >= 0")
    return v


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number > 0") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text} is not a number > 0")
    return v


def namespace(text: str) -> str:
    try:
        return check_namespace(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def endpoint(text: str) -> str:
    proto, sep, rest = text.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not rest:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a Zenoh endpoint such as tcp/127.0.0.1:7447 (protocols: tcp, udp, tls, quic, ws, unixsock-stream)"
        )
    return text


def _zenoh_args(p: argparse.ArgumentParser, mode: str) -> None:
    zconf.add_args(p, default_mode=mode)
    for a in p._actions:
        if a.dest in ("connect", "listen"):
            a.type = endpoint
        if a.dest == "namespace":
            a.type = namespace


def build_parser() -> Parser:
    p = Parser(prog="mavswarm", description="Swarms of MAVs stabilised under visual relative localization.")
    p.add_argument("--version", action="version", version=f"mavswarm {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)

    run = sub.add_parser("run", help="fly a scenario: router, world and one process per MAV")
    run.add_argument("--scenario", default="sim1", help="built-in name (sim1, sim2, exp3, exp4) or TOML path")
    run.add_argument("--agents", type=positive_int, default=None, help="number of MAVs (overrides the scenario)")
    run.add_argument("--duration", type=positive_float, default=None, help="sim seconds (overrides the scenario)")
    run.add_argument("--seed", type=nonnegative_int, default=None, help="random seed (overrides the scenario)")
    run.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    run.add_argument("--out", type=Path, default=None, help="output folder (default runs/<scenario>-<UTC time>/)")
    run.add_argument("--listen", type=endpoint, default=None, help="router endpoint (default a free 127.0.0.1 port)")
    run.add_argument("--namespace", type=namespace, default="mavswarm")
    run.add_argument("--kill-agent", type=str, default=None, metavar="I@T",
                     help="kill agent I's process at sim time T seconds (failsafe demonstration)")
    run.add_argument("--ready-timeout", type=positive_float, default=180.0, help="seconds to wait for all processes")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--no-record", dest="record", action="store_false", help="do not record OUT/run.mcap")
    run.add_argument("--agent-nice", type=nonnegative_int, default=10, metavar="N",
                     help="run agents at this nice level, below the world and router (default 10; 0 = same)")
    run.add_argument("--no-pin", dest="pin", action="store_false",
                     help="do not pin each agent process to one core (pinning keeps caches warm)")

    world = sub.add_parser("world", help="the simulated world (vehicles, autopilots, sensors)")
    world.add_argument("--scenario", default="sim1")
    world.add_argument("--agents", type=positive_int, default=None)
    world.add_argument("--duration", type=positive_float, default=None)
    world.add_argument("--seed", type=nonnegative_int, default=None)
    world.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    world.add_argument("--wait", type=positive_float, default=None, help="seconds to wait for the agents (default forever)")
    world.add_argument("--await", dest="await_tokens", action="append", default=[], metavar="NAME",
                       help="also wait for the liveliness token <ns>/alive/NAME (e.g. launcher, recorder)")
    _zenoh_args(world, "client")

    agent = sub.add_parser("agent", help="one MAV's agent (localization + swarm rules)")
    agent.add_argument("--id", type=nonnegative_int, required=True, help="the MAV's index")
    agent.add_argument("--scenario", default="sim1", help="scenario whose rules/sensor parameters to use")
    agent.add_argument("--agents", type=positive_int, default=None, help="swarm size, when it differs from the scenario's")
    agent.add_argument("--exit-with-world", action="store_true", help="exit when the world's liveliness token goes")
    agent.add_argument("--status-every", type=positive_int, default=3, metavar="K",
                       help="publish AgentStatus every K-th frame (default 3: 10 Hz at a 30 Hz camera)")
    _zenoh_args(agent, "client")

    record = sub.add_parser("record", help="record every message of a namespace to MCAP")
    record.add_argument("--out", type=Path, default=None, help="MCAP file (default runs/record-<UTC time>.mcap)")
    record.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE", help="run facts to store as metadata")
    record.add_argument("--attach", action="append", default=[], type=Path, metavar="FILE", help="file to attach (a scenario)")
    _zenoh_args(record, "client")

    analyze = sub.add_parser("analyze", help="metrics of a run from its MCAP recording alone")
    analyze.add_argument("file", type=Path)
    analyze.add_argument("--out", type=Path, default=None, help="folder for metrics.json (default: the file's)")

    router = sub.add_parser("router", help="a Zenoh router for agents, world and tools")
    _zenoh_args(router, "router")
    return p


def _scenario(args: argparse.Namespace):
    from mavswarm.scenario import load

    sc = load(args.scenario)
    return sc.with_overrides(agents=getattr(args, "agents", None), duration_s=getattr(args, "duration", None),
                             seed=getattr(args, "seed", None))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from mavswarm.scenario import ScenarioError

    try:
        if args.command == "run":
            from deploy import launcher

            return launcher.main(args)
        if args.command == "world":
            from world import node

            sc = _scenario(args)
            return node.main(zconf.config_from_args(args), sc, args.namespace, args.mode, args.wait, tuple(args.await_tokens))
        if args.command == "agent":
            from agent import node

            sc = _scenario(args)
            if args.id >= sc.swarm.agents:
                raise CliError(f"--id {args.id}: scenario {sc.name} has agents 0..{sc.swarm.agents - 1}")
            return node.main(zconf.config_from_args(args), args.id, sc, args.namespace, args.exit_with_world, args.status_every)
        if args.command == "record":
            import datetime as dt

            from recorder import node

            meta = {}
            for item in args.meta:
                k, sep, v = item.partition("=")
                if not sep or not k:
                    raise CliError(f"--meta {item!r}: expected KEY=VALUE")
                meta[k] = v
            for f in args.attach:
                if not f.is_file():
                    raise CliError(f"--attach {f}: no such file")
            out = args.out or Path("runs") / f"record-{dt.datetime.now(dt.timezone.utc):%Y%m%dT%H%M%SZ}.mcap"
            return node.main(zconf.config_from_args(args), args.namespace, out, meta, args.attach)
        if args.command == "analyze":
            from recorder.analyze import AnalyzeError
            from recorder.analyze import main as analyze_main

            try:
                return analyze_main(args.file, args.out)
            except AnalyzeError as exc:
                raise CliError(str(exc)) from None
        if args.command == "router":
            from deploy import router

            listen = args.listen or [zconf.DEFAULT_ROUTER]
            return router.main(zconf.make_config("router", args.connect, listen, args.config), listen)
    except (ScenarioError, CliError) as exc:
        print(f"mavswarm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    raise AssertionError(args.command)  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
