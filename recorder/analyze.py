"""``mavswarm analyze``: a run's metrics from its MCAP recording alone (the scenario is attached to it)."""

from __future__ import annotations

import json
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from mavswarm.scenario import ScenarioError, parse
from recorder.observer import RunObserver


class AnalyzeError(Exception):
    """A file that is not a complete mavswarm recording."""


def analyze(path: Path) -> dict:
    """The metrics.json of the run recorded in ``path`` (the same numbers `mavswarm run` reports)."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            attachments = {a.name: a.data for a in reader.iter_attachments()}
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            if "scenario.toml" not in attachments or "mavswarm.run" not in meta:
                raise AnalyzeError(f"{path}: not a mavswarm recording (no scenario attachment or run metadata)")
            sc = parse(attachments["scenario.toml"].decode(), f"{path}:scenario.toml")
            run = meta["mavswarm.run"]
            sc = sc.with_overrides(agents=int(run.get("agents", sc.swarm.agents)), seed=int(run.get("seed", sc.run.seed)),
                                   duration_s=float(run.get("duration_s", sc.run.duration_s)))
            obs = RunObserver(sc, run.get("namespace", "mavswarm"))
            t_start = t_end = None
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                was_started, was_finished = obs.started, obs.finished
                obs.feed(channel.topic, message.data, schema.name if schema else None)
                if obs.started and not was_started:
                    t_start = message.log_time
                if obs.finished and not was_finished:
                    t_end = message.log_time
    except (McapError, OSError, ValueError, KeyError) as exc:
        raise AnalyzeError(f"{path}: cannot read the recording: {exc}") from None
    except ScenarioError as exc:
        raise AnalyzeError(str(exc)) from None
    wall = (t_end - t_start) * 1e-9 if t_start is not None and t_end is not None else None
    return obs.report(wall)


def main(path: Path, out: Path | None) -> int:
    metrics = analyze(path)
    out = out or path.parent
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    print(f"mavswarm analyze: {path} -> {out / 'metrics.json'}")
    return 0
