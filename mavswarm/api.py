"""mavswarm from Python: load and change a scenario, fly it, read the flight back as arrays.

    import mavswarm

    sc = mavswarm.load("exp4").changed({"swarm.agents": 5, "rules.Lr": 2.5})
    run = mavswarm.run(sc, duration=20, out="runs/mine")
    run.metrics["collisions"], run.metrics["min_pair_distance_m"]
    flight = run.flight()            # mavswarm.Flight: t (T,), x (T, N, 3), tracks, events, metrics
    flight = mavswarm.read("runs/mine/run.mcap")   # the same from any recording

``run`` flies the processes ``mavswarm run`` does — router, world, one process per agent, recorder — as a child
process of its own (never a fork of the caller, which may hold a Zenoh session), and waits for it: the
caller's Ctrl-C stops the run and every process of it. What the CLI prints goes to ``OUT/run.log`` (or to the
caller's terminal with ``echo=True``).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from mavswarm.deploy.launcher import default_out
from mavswarm.recorder.flight import Flight, read
from mavswarm.scenario import Scenario, ScenarioError, load

__all__ = ["Flight", "Run", "RunError", "Scenario", "ScenarioError", "load", "read", "run"]

STOP_GRACE_S = 30.0  # [s] the launcher is given to stop its processes after the caller's Ctrl-C


class RunError(RuntimeError):
    """A run that did not fly to its end (or its launcher refused it): the message has the launcher's last words."""

    def __init__(self, message: str, returncode: int, out: Path):
        super().__init__(message)
        self.returncode, self.out = returncode, out


@dataclass(frozen=True)
class Run:
    """A finished run: its folder, the launcher's exit status (0: flown as asked) and its metrics."""

    out: Path
    returncode: int
    metrics: dict

    @property
    def recording(self) -> Path:
        return self.out / "run.mcap"

    def flight(self) -> Flight:
        """The recording as arrays (``mavswarm.read``)."""
        return read(self.recording)


def run(scenario: Scenario | str, *, out: str | Path | None = None, agents: int | None = None,
        duration: float | None = None, seed: int | None = None, sensors: str | None = None, mode: str | None = None,
        record: bool = True, args: tuple[str, ...] | list[str] = (), echo: bool = False, check: bool = True) -> Run:
    """Fly ``scenario`` (a Scenario, a built-in name or a TOML path) as ``mavswarm run`` does and return the
    finished Run. ``agents``, ``duration`` [s], ``seed``, ``sensors`` ("detections", "images") and ``mode``
    ("lockstep", "realtime") override the scenario's; ``args`` are further ``mavswarm run`` options as
    typed (``["--vehicles", "mavlink", "--flavour", "px4"]``). With ``check`` (the default) a run that did
    not exit 0 — a process died, the host could not keep up in realtime, the launcher refused an option —
    raises RunError."""
    if isinstance(scenario, Scenario):
        # its text as changed (changed()), and what with_overrides() set beside the text, as the flags would
        name, source = scenario.name, scenario.source
        agents = scenario.swarm.agents if agents is None else agents
        duration = scenario.run.duration_s if duration is None else duration
        seed = scenario.run.seed if seed is None else seed
        sensors = scenario.sensors.mode if sensors is None else sensors
    else:
        name, source = load(str(scenario)).name, None
    folder = Path(out) if out is not None else default_out(name)
    folder.mkdir(parents=True, exist_ok=True)
    if source is not None:  # the scenario as changed in code, as a file every process of the run reads
        where = folder / "scenario.toml"
        where.write_text(source)
        scenario = str(where.resolve())
    cmd = [sys.executable, "-m", "mavswarm", "run", "--scenario", str(scenario), "--out", str(folder)]
    for flag, v in (("--agents", agents), ("--duration", duration), ("--seed", seed), ("--sensors", sensors),
                    ("--mode", mode)):
        if v is not None:
            cmd += [flag, repr(v) if isinstance(v, float) else str(v)]
    cmd += ([] if record else ["--no-record"]) + (["--quiet"] if not echo else []) + [str(a) for a in args]
    log = None if echo else open(folder / "run.log", "wb")  # (closed below, after the child)
    try:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT if log else None, stdin=subprocess.DEVNULL)
        try:
            rc = proc.wait()
        except KeyboardInterrupt:  # the caller's Ctrl-C: the launcher stops its processes as on its own Ctrl-C
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            raise
    finally:
        if log is not None:
            log.close()
    metrics_file = folder / "metrics.json"
    metrics = json.loads(metrics_file.read_text()) if metrics_file.is_file() else {}
    if check and rc != 0:
        said = "" if echo else _tail(folder / "run.log")
        raise RunError(f"mavswarm run exited {rc} ({folder}){': ' + said if said else ''}", rc, folder)
    return Run(folder, rc, metrics)


def _tail(path: Path, lines: int = 12) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""
