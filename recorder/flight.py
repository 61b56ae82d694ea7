"""A recorded flight as arrays: what a script or a notebook wants of a run without parsing files by hand.

``read(path)`` goes once through a recording (one file or the parts of a split one), decoded with the schemas
the file itself carries, as ``mavswarm analyze`` does, and keeps

- ``t`` (T,) and ``x`` (T, N, 3): every truth sample's sim time [s] and the MAVs' true positions in the world
  frame (ENU) [m];
- ``tracks``: every confirmed track of every agent's status, one row each, a numpy structured array with the
  fields ``t`` [s] (the frame it answers), ``agent``, ``id`` (the agent's own track number), ``hits``,
  ``p`` and ``v`` (3,): the neighbour's position [m] and velocity [m/s] relative to the agent, in the agent's
  local frame's axes (ENU, rotated by the agent's yaw offset ``local_yaw[agent]``);
- ``events``: the world's events in order, as dicts (``t``, ``kind`` as in the wire contract without its
  ``EVENT_KIND_`` prefix, lower case — ``"collision"``, ``"agent_left"`` —, ``agents``, ``detail``);
- ``metrics``: the run's metrics as ``mavswarm analyze`` writes them to metrics.json;
- ``scenario``: the scenario the run flew (the recording's attachment, with the run's overrides).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavswarm.recorder.analyze import observe
from mavswarm.recorder.reading import recording_paths
from mavswarm.scenario import Scenario
from mavswarm.wire import pb
from mavswarm.wire.frames import yaw_matrix

TRACK = np.dtype([("t", "f8"), ("agent", "u4"), ("id", "u4"), ("hits", "u4"), ("p", "f8", 3), ("v", "f8", 3)])


@dataclass(frozen=True)
class Flight:
    scenario: Scenario
    metrics: dict
    t: np.ndarray
    x: np.ndarray
    tracks: np.ndarray
    events: list[dict]
    local_yaw: dict[int, float]
    paths: list[Path]

    @property
    def agents(self) -> int:
        return self.x.shape[1] if self.x.ndim == 3 else self.scenario.swarm.agents

    def tracks_of(self, agent: int) -> np.ndarray:
        """Agent ``agent``'s rows of ``tracks``, in time order."""
        return self.tracks[self.tracks["agent"] == agent]

    def tracks_in_world(self, agent: int) -> tuple[np.ndarray, np.ndarray]:
        """Where agent ``agent`` believed its neighbours were, in the world frame: (K,) times [s] and (K, 3)
        positions [m] (its true position at that time plus the track rotated by its yaw offset), to plot
        against ``x``."""
        rows = self.tracks_of(agent)
        if not rows.size:
            return np.zeros(0), np.zeros((0, 3))
        k = np.clip(np.searchsorted(self.t, rows["t"]), 0, self.t.size - 1)
        return rows["t"], self.x[k, agent] + rows["p"] @ yaw_matrix(self.local_yaw.get(agent, 0.0)).T


_KIND = {v: k.removeprefix("EVENT_KIND_").lower() for k, v in pb.EventKind.items()}


def read(path: str | Path) -> Flight:
    """A recording (``run.mcap``, or the first part of a split one) as arrays; raises
    ``recorder.analyze.AnalyzeError`` for a file that is not a complete mavswarm recording."""
    paths = recording_paths(Path(path))
    rows: list[tuple] = []

    def keep(st, tracks) -> None:
        t = st.header.stamp_ns * 1e-9
        for i, h, p, v in zip(*(a.tolist() for a in tracks)):
            rows.append((t, st.agent_id, i, h, p, v))

    obs, wall, cut = observe(paths, on_status=keep)
    metrics = obs.report(wall)
    metrics["recording_cut"] = cut
    t, x = obs.metrics.truth_history()
    tracks = np.array(rows, dtype=TRACK)
    if tracks.size:
        tracks = tracks[np.argsort(tracks["t"], kind="stable")]
    events = [{"t": e.header.stamp_ns * 1e-9, "kind": _KIND.get(e.kind, str(e.kind)), "agents": list(e.agents),
               "detail": e.detail} for e in obs.events]
    return Flight(obs.scenario, metrics, t, x, tracks, events, dict(obs.metrics.local_yaw), paths)
