"""The ``mavswarm`` command line."""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

from mavswarm import __version__
from mavswarm.wire import zconf
from mavswarm.wire.keys import check_namespace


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


def nonnegative_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number >= 0") from None
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text} is not a number >= 0")
    return v


def port_or_any(text: str) -> int:
    """A port number, or 0 for any free one."""
    return 0 if text.strip() == "0" else port_number(text)


def port_number(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number (1-65535)") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{v} is not a port number (1-65535)")
    return v


def vector3(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        v = tuple(float(p) for p in parts)
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(c) for c in v):
        raise argparse.ArgumentTypeError(f"{text!r} is not three numbers X,Y,Z")
    return v  # type: ignore[return-value]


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
    run.add_argument("--scenario", default="sim1", help="built-in name (sim1, sim2, exp3, exp4, exp3-fast, crossing) or TOML path")
    run.add_argument("--agents", type=positive_int, default=None, help="number of MAVs (overrides the scenario)")
    run.add_argument("--duration", type=positive_float, default=None, help="sim seconds (overrides the scenario)")
    run.add_argument("--seed", type=nonnegative_int, default=None, help="random seed (overrides the scenario)")
    run.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                     help="lockstep (default) or realtime; MAVLink vehicles always fly in realtime")
    run.add_argument("--sensors", choices=("detections", "images"), default=None,
                     help="what the cameras give: noisy detections, or rendered images the agents detect patterns in "
                          "(overrides the scenario's [sensors].mode)")
    run.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                     help="change one scenario field, e.g. rules.Lr=2.0 (repeatable; VALUE as in TOML)")
    run.add_argument("--vehicles", choices=("sim", "mavlink"), default="sim",
                     help="sim: the world flies the vehicles; mavlink: it is a fleet of MAVLink autopilots, "
                          "each flown by a vehicle bridge (mavswarm vehicle)")
    run.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4", help="with --vehicles mavlink")
    run.add_argument("--mavlink-port", type=positive_int, default=None, metavar="P",
                     help="with --vehicles mavlink: vehicle i's simulated autopilot sends to UDP 127.0.0.1:P+i, where its "
                          "bridge listens (default free ports)")
    run.add_argument("--bridge-port", type=positive_int, default=None, metavar="B",
                     help="with --vehicles mavlink: the bridges listen on B+i instead of P+i (a MAVLink router, or a "
                          "lossy link, forwarding P+i to B+i between them)")
    run.add_argument("--out", type=Path, default=None, help="output folder (default runs/<scenario>-<UTC time>/)")
    run.add_argument("--listen", type=endpoint, default=None, help="router endpoint (default a free 127.0.0.1 port)")
    run.add_argument("--namespace", type=namespace, default="mavswarm")
    run.add_argument("--kill-agent", type=str, default=None, metavar="I@T",
                     help="kill agent I's process at sim time T seconds (failsafe demonstration)")
    run.add_argument("--ready-timeout", type=positive_float, default=180.0, help="seconds to wait for all processes")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--no-record", dest="record", action="store_false", help="do not record OUT/run.mcap")
    run.add_argument("--live", type=port_or_any, nargs="?", const=8765, default=None, metavar="PORT",
                     help="watch it live in Foxglove: a mavswarm view on ws://127.0.0.1:PORT (default 8765)")
    run.add_argument("--agent-nice", type=nonnegative_int, default=None, metavar="N",
                     help="run agents at this nice level, below the world and router (default 10 in lockstep, "
                          "0 in realtime and with MAVLink vehicles, where nobody waits for a late agent)")
    run.add_argument("--secure", action="store_true",
                     help="mutual TLS and access control as on several machines: a certificate per process, "
                          "each allowed only its own keys (files in OUT/secure)")
    run.add_argument("--transport", choices=("auto", "router", "peers"), default="auto",
                     help="peers: the world and the agents Zenoh peers with a direct link each (world <-> agent i), the "
                          "router kept for the recorder and the rest (measured 10 %% faster in lockstep sim1); router: "
                          "every process a client of the run's router; auto (default): peers, but router with --secure, "
                          "--vehicles mavlink or --sensors images")
    run.add_argument("--status-every", type=positive_int, default=3, metavar="K",
                     help="each agent publishes its status (tracks, step time) every K-th frame (default 3); the "
                          "localization metrics are sampled as often")
    run.add_argument("--agent-start", choices=("preloaded", "exec"), default="preloaded",
                     help="preloaded (default): agents are forked from one server process that imported and "
                          "compiled everything once, so they share those pages; exec: each agent is a fresh "
                          "`python -m mavswarm agent` (as on another machine)")
    run.add_argument("--null-agents", action="store_true",
                     help="benchmarks: fly null agents (mavswarm agent --null) to measure the transport's floor; "
                          "the swarm only hovers")
    run.add_argument("--no-pin", dest="pin", action="store_false",
                     help="do not pin each agent process to one core (pinning keeps caches warm)")

    world = sub.add_parser("world", help="the simulated world (vehicles, autopilots, sensors)")
    world.add_argument("--scenario", default="sim1")
    world.add_argument("--agents", type=positive_int, default=None)
    world.add_argument("--duration", type=positive_float, default=None)
    world.add_argument("--seed", type=nonnegative_int, default=None)
    world.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    world.add_argument("--sensors", choices=("detections", "images"), default=None,
                     help="what the cameras give: noisy detections, or rendered images the agents detect patterns in "
                          "(overrides the scenario's [sensors].mode)")
    world.add_argument("--wait", type=positive_float, default=None, help="seconds to wait for the agents (default forever)")
    world.add_argument("--await", dest="await_tokens", action="append", default=[], metavar="NAME",
                       help="also wait for the liveliness token <ns>/alive/NAME (e.g. launcher, recorder)")
    world.add_argument("--mavlink", action="store_true",
                       help="every vehicle is also a MAVLink autopilot (SITL-like); runs on the wall clock")
    world.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4", help="autopilot the vehicles behave as")
    world.add_argument("--mavlink-host", default="127.0.0.1", help="address the vehicles bind and send to")
    world.add_argument("--mavlink-port", type=port_number, default=14540, metavar="PORT",
                       help="vehicle i sends to UDP PORT + i (default 14540, PX4's offboard API ports)")
    world.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                       help="MAVLink 2 signing: the vehicles sign and accept only signed messages")
    _zenoh_args(world, "client")

    agent = sub.add_parser("agent", help="one MAV's agent (localization + swarm rules)")
    agent.add_argument("--id", type=nonnegative_int, required=True, help="the MAV's index")
    agent.add_argument("--scenario", default="sim1", help="scenario whose rules/sensor parameters to use")
    agent.add_argument("--agents", type=positive_int, default=None, help="swarm size, when it differs from the scenario's")
    agent.add_argument("--sensors", choices=("detections", "images"), default=None,
                     help="what the cameras give: noisy detections, or rendered images the agents detect patterns in "
                          "(overrides the scenario's [sensors].mode)")
    agent.add_argument("--exit-with-world", action="store_true", help="exit when the world's liveliness token goes")
    agent.add_argument("--world-grace", type=nonnegative_float, default=0.0, metavar="S",
                       help="with --exit-with-world: exit only when the token stayed away S seconds (a link that "
                            "comes back within S is an outage, not the end of the run; default 0)")
    agent.add_argument("--status-every", type=positive_int, default=3, metavar="K",
                       help="publish AgentStatus every K-th frame (default 3: 10 Hz at a 30 Hz camera)")
    agent.add_argument("--every-frame", action="store_true",
                       help="answer every frame in order, none skipped (re-running a replayed recording); "
                            "by default a late agent answers only the newest, as on a vehicle")
    agent.add_argument("--null", action="store_true",
                       help="benchmarks: answer every frame at once with zero acceleration (hover), no localization "
                            "or rules; a run of null agents measures the transport's floor")
    _zenoh_args(agent, "client")

    vehicle = sub.add_parser("vehicle", help="a vehicle bridge: one MAV's MAVLink autopilot <-> its agent's keys")
    vehicle.add_argument("--id", type=nonnegative_int, required=True, help="the MAV's index (its agent's --id)")
    vehicle.add_argument("--mavlink", required=True, metavar="URL",
                         help="the autopilot link: udpin:0.0.0.0:14540, udpout:HOST:PORT, tcp:HOST:PORT, "
                              "/dev/ttyUSB0,57600, or MAVSDK's udpin://0.0.0.0:14540, serial:///dev/ttyUSB0:57600")
    vehicle.add_argument("--flavour", choices=("px4", "ardupilot"), default=None,
                         help="autopilot family (default: what its heartbeat says)")
    vehicle.add_argument("--scenario", default="sim1", help="scenario whose a_max, camera rate and target to use")
    vehicle.add_argument("--agents", type=positive_int, default=None, help="swarm size, when it differs from the scenario's")
    vehicle.add_argument("--camera", default="world", metavar="world|none|SOURCE",
                         help="where detections come from: the simulated world (<ns>/agent/<i>/camera/detections), "
                              "none, or the MAV's own camera (a device index, /dev/videoN, a video file or a URL) run "
                              "through the pattern detector")
    vehicle.add_argument("--calibration", type=Path, default=None, metavar="FILE",
                         help="with --camera SOURCE: the camera's OpenCV calibration file (default: the scenario's "
                              "pinhole camera, [sensors] fov_deg and image_px)")
    vehicle.add_argument("--camera-axis", type=vector3, default=(1.0, 0.0, 0.0), metavar="X,Y,Z",
                         help="with --camera SOURCE: the optical axis in the body frame, FLU (default 1,0,0: forward)")
    vehicle.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                         help="MAVLink 2 signing key (64 hex digits or a passphrase); unsigned messages are refused")
    vehicle.add_argument("--takeoff-altitude", type=positive_float, default=None, metavar="M",
                         help="climb to M metres before the agent flies (default: the scenario's [mavlink])")
    vehicle.add_argument("--no-arm", dest="arm", action="store_false",
                         help="do not arm or take off: wait for a pilot to do so and switch to OFFBOARD/GUIDED")
    vehicle.add_argument("--heartbeat-timeout", type=positive_float, default=30.0, metavar="S",
                         help="give up when no autopilot heartbeat came within S seconds (default 30)")
    vehicle.add_argument("--sysid", type=positive_int, default=None, help="the autopilot's system id (default: the first seen)")
    vehicle.add_argument("--target-local", type=vector3, default=None, metavar="E,N,U",
                         help="the goal in the vehicle's local ENU frame [m] (default: the scenario's target, in "
                              "the take-off frame the scenario gives this vehicle)")
    _zenoh_args(vehicle, "client")

    record = sub.add_parser("record", help="record every message of a namespace to MCAP")
    record.add_argument("--out", type=Path, default=None, help="MCAP file (default runs/record-<UTC time>.mcap)")
    record.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE", help="run facts to store as metadata")
    record.add_argument("--attach", action="append", default=[], type=Path, metavar="FILE", help="file to attach (a scenario)")
    record.add_argument("--split-size", type=positive_float, default=None, metavar="MB",
                        help="start a new file <stem>_<k>.mcap after this many MB")
    record.add_argument("--split-duration", type=positive_float, default=None, metavar="S",
                        help="start a new file <stem>_<k>.mcap after this many seconds")
    record.add_argument("--camera-every", type=nonnegative_int, default=1, metavar="N",
                        help="image mode's camera images: record one in N of each camera's (1, the default: all; "
                             "0: none); everything else is always recorded in full")
    record.add_argument("--camera-jpeg", type=int, choices=range(0, 101), default=75, metavar="Q",
                        help="a kept raw camera image (foxglove.RawImage) is recorded as JPEG of quality Q when not every "
                             "image is (--camera-every other than 1); 0: raw (default 75)")
    record.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                        help="the MCAP chunks' compression (default zstd; lz4: a fraction of its CPU, larger files)")
    record.add_argument("--queue-mb", type=positive_float, default=256.0, metavar="MB",
                        help="the writer's queue; what does not fit is dropped and counted (default 256)")
    record.add_argument("--min-free-mb", type=nonnegative_float, default=64.0, metavar="MB",
                        help="stop recording (the file closes complete, marked as cut) while this much is still free on "
                             "its disk (default 64)")
    _zenoh_args(record, "client")

    view = sub.add_parser("view", help="the swarm live in Foxglove: a Foxglove WebSocket server of every message of a "
                                       "namespace (as a recording has them)")
    view.add_argument("--port", type=port_or_any, default=8765, help="the WebSocket server's port (default 8765, "
                                                                      "Foxglove's; 0: any free one)")
    view.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1; 0.0.0.0 for any)")
    view.add_argument("--scenario", default=None, help="the run's scenario (built-in name or TOML path): with it the "
                                                       "run's metrics are served too, as computed from the truth")
    view.add_argument("--agents", type=positive_int, default=None)
    _zenoh_args(view, "client")

    _detect_parser(sub)
    sw = sub.add_parser("sweep", help="one scenario over seeds and parameter values: a mavswarm run per point")
    sw.add_argument("--scenario", default="sim1", help="built-in name or TOML path")
    sw.add_argument("--seeds", default="0", help="seeds: 0-9, 3, 0,2,5 (default 0)")
    sw.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=V1,V2,...",
                    help="values of one scenario field to sweep (repeatable: every combination is flown)")
    sw.add_argument("--agents", type=positive_int, default=None)
    sw.add_argument("--duration", type=positive_float, default=None)
    sw.add_argument("--sensors", choices=("detections", "images"), default=None)
    sw.add_argument("--jobs", type=positive_int, default=None, help="runs side by side (default: what the cores allow)")
    sw.add_argument("--record", action="store_true", help="keep each run's recording (off by default)")
    sw.add_argument("--out", type=Path, required=True, help="the sweep's folder (resumes a sweep already there)")
    analyze = sub.add_parser("analyze", help="metrics, figures and report of a run from its MCAP recording alone")
    analyze.add_argument("file", type=Path, nargs="+", help="the recording (the parts of a split one in order)")
    analyze.add_argument("--out", type=Path, default=None, help="folder for metrics.json, figures and report.md (default: the file's)")

    recover = sub.add_parser("recover", help="a valid, indexed MCAP from a recording whose writer was killed")
    recover.add_argument("file", type=Path)
    recover.add_argument("-o", "--out", type=Path, default=None,
                         help="output (default: X.mcap for X.mcap.active, else X.recovered.mcap)")

    replay = sub.add_parser("replay", help="republish a recording over Zenoh with its recorded timing")
    replay.add_argument("file", type=Path, nargs="+", help="the recording (the parts of a split one in order)")
    replay.add_argument("--rate", type=float, default=1.0, help="playback speed, > 0 (default 1: as recorded)")
    replay.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    replay.add_argument("--loop", action="store_true", help="play again from the start until interrupted")
    replay.add_argument("--topics", nargs="+", default=[], metavar="KEY", help="only these keys (Zenoh key expressions)")
    replay.add_argument("--exclude-topics", nargs="+", default=[], metavar="KEY", help="not these keys (key expressions)")
    replay.add_argument("--clock", type=positive_float, nargs="?", const=100.0, default=None, metavar="HZ",
                        help="publish the playback time on <ns>/replay/clock (default 100 Hz)")
    _zenoh_args(replay, "client")
    for a in replay._actions:
        if a.dest == "namespace":
            a.default = None
            a.help = "namespace for --clock and the replay's token (default: the recording's)"

    router = sub.add_parser("router", help="a Zenoh router for agents, world and tools")
    _zenoh_args(router, "router")
    router.add_argument("--log-denied", action="store_true",
                        help="log every access-control decision (Zenoh's 'is unauthorized to Put ...' lines)")

    deploy = sub.add_parser("deploy", help="several machines: an inventory -> router configs, certificates, "
                                           "access control, systemd units, docker compose")
    dsub = deploy.add_subparsers(dest="deploy_command", required=True, parser_class=Parser)
    init = dsub.add_parser("init", help="write an example inventory")
    init.add_argument("file", type=Path, nargs="?", default=Path("inventory.toml"))
    init.add_argument("--force", action="store_true", help="overwrite an existing file")
    rend = dsub.add_parser("render", help="write each host's generated files")
    rend.add_argument("inventory", type=Path)
    rend.add_argument("--out", type=Path, default=None, help="output folder (default: <inventory>.deploy beside it)")
    rend.add_argument("--install-dir", type=Path, default=None, metavar="DIR",
                      help="where each host's folder will be on that host (DIR/<host>); the configs name files "
                           "there (default: where they are rendered)")
    rend.add_argument("--mavswarm", default="/usr/local/bin/mavswarm", metavar="PATH",
                      help="the mavswarm executable on the hosts, for the systemd units (default /usr/local/bin/mavswarm)")

    host = sub.add_parser("host", help="start and supervise one host's share of an inventory (its router and processes)")
    host.add_argument("--inventory", type=Path, required=True)
    host.add_argument("--name", required=True, help="the host's name in the inventory")
    host.add_argument("--dir", type=Path, default=None, help="what deploy render wrote (default: <inventory>.deploy)")
    host.add_argument("--runs", type=Path, default=Path("runs"), help="where the recorder writes (default runs/)")
    host.add_argument("--no-restart", dest="restart", action="store_false",
                      help="do not restart a process that crashed")
    return p


def _detect_parser(sub) -> None:
    det = sub.add_parser("detect", help="find the patterns in images, a folder, a video or a camera (check a camera before flying)")
    det.add_argument("inputs", nargs="+", metavar="INPUT", help="image files, folders of images, video files, or a camera (0, /dev/video0)")
    cam = det.add_mutually_exclusive_group()
    cam.add_argument("--calibration", type=Path, default=None, metavar="FILE",
                     help="OpenCV calibration file (camera_matrix, distortion_coefficients, image_width, image_height)")
    cam.add_argument("--fov", type=positive_float, default=None, metavar="DEG",
                     help="horizontal field of view of an ideal pinhole camera (default 90) when there is no calibration")
    det.add_argument("--pattern-diameter", type=positive_float, default=0.2, metavar="M", help="outer diameter of the ring [m]")
    det.add_argument("--inner-ratio", type=positive_float, default=None, metavar="R",
                     help="white disc diameter / ring diameter (default WhyCon's 50/122)")
    det.add_argument("--ratio-tolerance", type=positive_float, default=None, metavar="T",
                     help="how far the measured disc / ring diameter may lie from --inner-ratio (default 0.12: WhyCon's "
                          "50/122, CosPhi's 5/14 and whycon-ros' 33/70 prints are all found); the measured ratio is reported")
    det.add_argument("--out", type=Path, default=None, help="output folder (default detect-<UTC time>/)")
    det.add_argument("--format", choices=("csv", "json"), default="csv", help="detections file format")
    det.add_argument("--frames", type=positive_int, default=None, metavar="N", help="at most N frames of each video or camera")
    det.add_argument("--no-annotate", dest="annotate", action="store_false", help="write no annotated images or video")
    det.add_argument("--explain", action="store_true",
                     help="also write rejected.csv: each ring-like region of a photograph not taken for a pattern, and why")


def _scenario(args: argparse.Namespace):
    from mavswarm.scenario import load

    sc = load(args.scenario)
    return sc.with_overrides(agents=getattr(args, "agents", None), duration_s=getattr(args, "duration", None),
                             seed=getattr(args, "seed", None), sensors=getattr(args, "sensors", None))


def _session_error(args: argparse.Namespace, exc: Exception) -> str:
    """What to tell a user whose Zenoh session could not open: where to, as whom, and, when its own
    certificate visibly is the cause (the router says no more than that it refused), why."""
    import json

    from mavswarm.deploy import pki

    text = str(exc).split(" at /")[0].strip()
    if "Unable to connect" not in text:
        return f"Zenoh: {text}"
    where, who = ", ".join(getattr(args, "connect", None) or []), ""
    if getattr(args, "config", None):
        try:
            conf = zconf.load_file(args.config)
            where = where or ", ".join(json.loads(conf.get_json("connect/endpoints")) or [])
            cert_path = json.loads(conf.get_json("transport/link/tls/connect_certificate"))
            ca_path = json.loads(conf.get_json("transport/link/tls/root_ca_certificate"))
            if cert_path:
                cert = pki.load_cert(Path(cert_path))
                who = f" as {pki.common_name(cert) or '?'} ({cert_path})"
                if ca_path:
                    pki.check_issued_and_valid(cert, Path(cert_path), Path(ca_path))
        except pki.CredentialError as problem:
            return f"cannot open a Zenoh session to {where}{who}: {problem}"
        except (zconf.ConfigError, ValueError):
            pass
    return (f"cannot open a Zenoh session to {where or zconf.DEFAULT_ROUTER}{who}: the router is not reachable or "
            f"refused the credentials (its log names the reason: expired, unknown issuer, no certificate)")


ENTRY = "mavswarm.cli:main"  # what the agents forked by deploy.spawn run (passed down: deploy never imports the CLI)


def _run(args: argparse.Namespace) -> int:
    """Fly a scenario: router, world, agents and recorder on this machine (deploy.launcher)."""
    from mavswarm.deploy import launcher

    return launcher.main(args, entry=ENTRY)


def _world(args: argparse.Namespace) -> int:
    """The world process: the simulation, optionally as a fleet of MAVLink autopilots."""
    from mavswarm.world import node

    sc = _scenario(args)
    mav = None
    if args.mavlink:
        from mavswarm.wire.mavlink import SigningKeyError, load_signing_key

        try:
            key = None if args.signing_key is None else load_signing_key(args.signing_key)
        except SigningKeyError as exc:
            raise CliError(str(exc)) from None
        if args.mavlink_port + sc.swarm.agents - 1 > 65535:
            raise CliError(f"--mavlink-port {args.mavlink_port}: {sc.swarm.agents} vehicles need ports up to "
                           f"{args.mavlink_port + sc.swarm.agents - 1} (> 65535)")
        if sc.sensors.mode == "images":
            raise CliError("--mavlink with image mode: the vehicle bridges take detections, not images "
                           "(use --sensors detections)")
        mav = node.MavlinkOptions(args.flavour, args.mavlink_host, args.mavlink_port, key)
    elif args.signing_key is not None:
        raise CliError("--signing-key needs --mavlink")
    return node.main(zconf.config_from_args(args), sc, args.namespace, args.mode, args.wait, tuple(args.await_tokens), mav)


def _agent(args: argparse.Namespace) -> int:
    """One agent process: localization and the swarm rules for MAV ``--id``."""
    from mavswarm.agent import node

    sc = _scenario(args)
    if args.id >= sc.swarm.agents:
        raise CliError(f"--id {args.id}: scenario {sc.name} has agents 0..{sc.swarm.agents - 1}")
    return node.main(zconf.config_from_args(args), args.id, sc, args.namespace, args.exit_with_world, args.status_every,
                     args.every_frame, args.world_grace, args.null)


def _vehicle(args: argparse.Namespace) -> int:
    """One vehicle bridge: a MAVLink autopilot (and optionally the MAV's own camera) to its agent."""
    from mavswarm.vehicle import node as vnode
    from mavswarm.vehicle.bridge import BridgeConfig
    from mavswarm.wire.flavours import flavour
    from mavswarm.wire.frames import world_to_local

    sc = _scenario(args)
    if args.id >= sc.swarm.agents:
        raise CliError(f"--id {args.id}: scenario {sc.name} has agents 0..{sc.swarm.agents - 1}")
    target = args.target_local
    if target is None and sc.target is not None:
        origin, yaw = sc.home_pose(args.id)
        target = tuple(float(c) for c in world_to_local(sc.target.position, origin, yaw))
    cfg = BridgeConfig(
        agent_id=args.id, flavour=None if args.flavour is None else flavour(args.flavour),
        takeoff_altitude_m=args.takeoff_altitude or sc.mavlink.takeoff_altitude_m, arm=args.arm,
        a_max=sc.rules.a_max, setpoint_timeout_s=sc.autopilot.setpoint_timeout,
        heartbeat_timeout_s=args.heartbeat_timeout, camera_rate_hz=sc.run.sensor_rate_hz, camera=args.camera,
        sysid=args.sysid, target_local=target)
    cam = None
    if args.camera not in ("world", "none"):
        from mavswarm.camera import CalibrationError, CameraModel
        from mavswarm.vehicle.camera import CameraConfig

        if math.hypot(*args.camera_axis) == 0:
            raise CliError("--camera-axis 0,0,0: the optical axis must be a non-zero vector")
        try:
            model = sc.sensors.camera_model() if args.calibration is None else CameraModel.from_file(args.calibration)
        except CalibrationError as exc:
            raise CliError(str(exc)) from None
        s = sc.sensors
        cam = CameraConfig(args.camera, model, args.camera_axis, s.pattern_diameter, s.inner_ratio, s.body_side,
                           sc.run.sensor_rate_hz)
    elif args.calibration is not None:
        raise CliError("--calibration needs --camera SOURCE")
    return vnode.main(zconf.config_from_args(args), cfg, args.mavlink, args.namespace, args.signing_key, cam)


def _record(args: argparse.Namespace) -> int:
    """The recorder: every message of a run into MCAP."""
    import datetime as dt

    from mavswarm.recorder import node

    meta = {}
    for item in args.meta:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise CliError(f"--meta {item!r}: expected KEY=VALUE")
        meta[k] = v
    for f in args.attach:
        if not f.is_file():
            raise CliError(f"--attach {f}: no such file")
    out = args.out or Path("runs") / f"record-{dt.datetime.now(dt.UTC):%Y%m%dT%H%M%SZ}.mcap"
    if out.suffix != ".mcap":
        raise CliError(f"--out {out}: the file name must end in .mcap")
    return node.main(zconf.config_from_args(args), args.namespace, out, meta, args.attach,
                     split_bytes=None if args.split_size is None else int(args.split_size * 1e6),
                     split_s=args.split_duration, queue_bytes=int(args.queue_mb * (1 << 20)),
                     min_free_bytes=int(args.min_free_mb * (1 << 20)), camera_every=args.camera_every,
                     camera_jpeg=args.camera_jpeg, compression=args.compression)


def _view(args: argparse.Namespace) -> int:
    """The live view: a Foxglove WebSocket server of what the namespace carries."""
    from mavswarm.recorder import live

    sc = None if args.scenario is None else _scenario(args)
    return live.main(zconf.config_from_args(args), args.namespace, args.host, args.port, sc)


def _sweep(args: argparse.Namespace) -> int:
    """One scenario over seeds and parameter values."""
    from mavswarm.deploy import sweep

    try:
        r = sweep.run(args.scenario, sweep.parse_seeds(args.seeds), args.set, args.out, agents=args.agents,
                      duration=args.duration, sensors=args.sensors, jobs=args.jobs, record=args.record)
    except sweep.SweepError as exc:
        raise CliError(str(exc)) from None
    return 0 if r["failed"] == 0 else 1


def _detect(args: argparse.Namespace) -> int:
    """The pattern detector on images, videos or a camera."""
    import datetime as dt

    from mavswarm.agent import camera_check

    if args.inner_ratio is not None and not args.inner_ratio < 0.9:
        raise CliError(f"--inner-ratio {args.inner_ratio}: must be in (0, 0.9)")
    if args.ratio_tolerance is not None and not args.ratio_tolerance < 0.5:
        raise CliError(f"--ratio-tolerance {args.ratio_tolerance}: must be in (0, 0.5)")
    out = args.out or Path(f"detect-{dt.datetime.now(dt.UTC):%Y%m%dT%H%M%SZ}")
    try:
        summary = camera_check.run(args.inputs, out, calibration=args.calibration, fov_deg=args.fov,
                                   diameter=args.pattern_diameter, inner_ratio=args.inner_ratio,
                                   ratio_tolerance=args.ratio_tolerance, fmt=args.format,
                                   max_frames=args.frames, annotated=args.annotate, explain=args.explain)
    except camera_check.InputError as exc:
        raise CliError(str(exc)) from None
    print(f"frames {summary['frames']}, detections {summary['detections']} ({summary['per_frame_mean']:.2f} per frame, "
          f"{summary['frames_with_none']} frames with none), {summary['ms_per_frame_p50']:.2f} ms per frame "
          f"(p99 {summary['ms_per_frame_p99']:.2f}); wrote {summary['out']}")
    return 0


def _analyze(args: argparse.Namespace) -> int:
    """Metrics and figures from a recording."""
    from mavswarm.recorder.analyze import AnalyzeError
    from mavswarm.recorder.analyze import main as analyze_main
    from mavswarm.recorder.reading import RecordingError

    try:
        return analyze_main(args.file, args.out)
    except (AnalyzeError, RecordingError) as exc:
        raise CliError(str(exc)) from None


def _recover(args: argparse.Namespace) -> int:
    """A recording cut short, made readable."""
    from mavswarm.recorder.recover import RecoverError
    from mavswarm.recorder.recover import main as recover_main

    try:
        return recover_main(args.file, args.out)
    except RecoverError as exc:
        raise CliError(str(exc)) from None


def _replay(args: argparse.Namespace) -> int:
    """A recording played back onto Zenoh."""
    from mavswarm.recorder import replay
    from mavswarm.recorder.reading import RecordingError

    if not (args.rate > 0 and math.isfinite(args.rate)):
        raise CliError(f"--rate {args.rate}: must be a number > 0 (1 = recorded speed, 10 = ten times faster)")
    if not (args.start_offset >= 0 and math.isfinite(args.start_offset)):
        raise CliError(f"--start-offset {args.start_offset}: must be a number of seconds >= 0")
    try:
        return replay.main(zconf.config_from_args(args), args.file, rate=args.rate, start_offset=args.start_offset,
                           loop=args.loop, topics=args.topics, exclude=args.exclude_topics, clock_hz=args.clock,
                           namespace=args.namespace)
    except (replay.ReplayError, RecordingError) as exc:
        raise CliError(str(exc)) from None


def _router(args: argparse.Namespace) -> int:
    """A Zenoh router."""
    from mavswarm.deploy import router

    if args.config is not None and not args.listen:
        conf = zconf.make_config("router", args.connect, None, args.config, args.shared_memory)
        listen = router.listen_endpoints(conf)
    else:
        listen = args.listen or [zconf.DEFAULT_ROUTER]
        conf = zconf.make_config("router", args.connect, listen, args.config, args.shared_memory)
    return router.main(conf, listen, args.log_denied)


def _deploy(args: argparse.Namespace) -> int:
    """Inventories: write an example, render hosts' configurations."""
    from mavswarm.deploy import inventory, pki, render

    if args.deploy_command == "init":
        if args.file.exists() and not args.force:
            raise CliError(f"{args.file}: exists; choose another name or pass --force")
        args.file.write_text(inventory.EXAMPLE)
        print(f"wrote {args.file}: edit the hosts, then: mavswarm deploy render {args.file} --out DIR")
        return 0
    try:
        inv = inventory.load_inventory(args.inventory)
        out = args.out or render.default_out(args.inventory)
        folders = render.render(inv, out, args.install_dir, args.mavswarm)
    except (inventory.InventoryError, pki.CredentialError) as exc:
        raise CliError(str(exc)) from None
    print(f"rendered {len(folders)} hosts to {out}:")
    for h, f in zip(inv.hosts, folders):
        print(f"  {h.name} ({h.endpoint}): {', '.join(['router', *h.identities()])} -> {f}")
    print(f"  operator -> {out / 'operator'}\n  keep {out / 'authority' / 'ca.key'} off the vehicles")
    return 0


def _host(args: argparse.Namespace) -> int:
    """One host's share of an inventory."""
    from mavswarm.deploy import host, inventory, pki, render

    try:
        inv = inventory.load_inventory(args.inventory)
        h = inv.host(args.name)
        folder = (args.dir or render.default_out(args.inventory)) / "hosts" / h.name
        host.check_host(inv, h, folder)
    except (inventory.InventoryError, pki.CredentialError) as exc:
        raise CliError(str(exc)) from None
    return host.main(inv, h, folder, args.runs, entry=ENTRY, restart=args.restart)


# one handler per verb
VERBS = {
    "run": _run, "world": _world, "agent": _agent, "vehicle": _vehicle, "record": _record,
    "sweep": _sweep, "detect": _detect, "analyze": _analyze, "recover": _recover, "replay": _replay,
    "router": _router, "deploy": _deploy, "host": _host, "view": _view,
}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from zenoh import ZError

    from mavswarm.scenario import ScenarioError

    try:
        return VERBS[args.command](args)
    except (ScenarioError, CliError, zconf.ConfigError) as exc:
        print(f"mavswarm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except ZError as exc:
        print(f"mavswarm {args.command}: error: {_session_error(args, exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
