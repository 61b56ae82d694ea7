"""``mavswarm analyze``: a run's metrics and report from its MCAP recording alone.

The scenario comes from the file's attachment, the run facts from its metadata, and every message is
decoded with the schemas embedded in the file, so the numbers are what any MCAP reader would compute.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from mavswarm.recorder.mcap_writer import CUT_METADATA, cut_of
from mavswarm.recorder.observer import RunObserver
from mavswarm.recorder.reading import Recording, RecordingError, recording_paths
from mavswarm.recorder.report import write_report
from mavswarm.scenario import ScenarioError, parse


class AnalyzeError(Exception):
    """A file that is not a complete mavswarm recording."""


def observe(paths: list[Path], on_status: Callable[[object, tuple], None] | None = None,
            ) -> tuple[RunObserver, float | None, dict | None]:
    """The run's observer fed with every recorded message, the recorded wall time of the run, and where and
    why the recording was cut short (None for a whole one). ``on_status`` is given every agent status the
    observer decoded, with its tracks (``wire.tracks.of``)."""
    try:
        rec = Recording.open(paths)
        name = ", ".join(map(str, paths))
        if "scenario.toml" not in rec.attachments or "mavswarm.run" not in rec.metadata:
            raise AnalyzeError(f"{name}: not a mavswarm recording (no scenario attachment or run metadata)")
        sc = parse(rec.attachments["scenario.toml"].decode(), f"{paths[0]}:scenario.toml")
        run = rec.metadata["mavswarm.run"]
        sc = sc.with_overrides(agents=int(run.get("agents", sc.swarm.agents)), seed=int(run.get("seed", sc.run.seed)),
                               duration_s=float(run.get("duration_s", sc.run.duration_s)), sensors=run.get("sensors"))
        obs = RunObserver(sc, run.get("namespace", "mavswarm"), types=rec.schemas, on_status=on_status)
        t_start = t_end = None
        for schema, channel, message in rec.messages():
            was_started, was_finished = obs.started, obs.finished
            obs.feed(channel.topic, message.data, schema.name if schema else None)
            if obs.started and not was_started:
                t_start = message.log_time
            if obs.finished and not was_finished:
                t_end = message.log_time
    except RecordingError as exc:
        raise AnalyzeError(str(exc)) from None
    except (ValueError, KeyError) as exc:
        raise AnalyzeError(f"{paths[0]}: bad run metadata: {exc}") from None
    except ScenarioError as exc:
        raise AnalyzeError(str(exc)) from None
    wall = (t_end - t_start) * 1e-9 if t_start is not None and t_end is not None else None
    return obs, wall, cut_of(rec.metadata.get(CUT_METADATA))



def main(files: list[Path], out: Path | None) -> int:
    paths = [p for f in files for p in recording_paths(f)]
    obs, wall, cut = observe(paths)
    metrics = obs.report(wall)
    metrics["recording_cut"] = cut  # what follows describes the run only up to there
    out = out or paths[0].parent
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    report = write_report(out, metrics, obs.metrics)
    print(f"mavswarm analyze: {', '.join(map(str, paths))} -> {out / 'metrics.json'}, {report}")
    return 0
