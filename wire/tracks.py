"""An agent's confirmed neighbour tracks in its ``AgentStatus``, packed: four numeric arrays (fields 19-22)
instead of a ``Track`` message each (field 4, what older recordings hold). Written by the agent, read by
whatever analyses or draws them (the recorder's metrics, ``recorder.flight``, the live view)."""

from __future__ import annotations

import numpy as np

from mavswarm.wire import codec, pb


def put(st: pb.AgentStatus, ids: np.ndarray, hits: np.ndarray, rel: np.ndarray, vrel: np.ndarray) -> None:
    """N tracks into status ``st``: ``ids``, ``hits`` (N,) non-negative integers (kept as 32 bits), ``rel``, ``vrel``
    (N, 3), as the arrays' bytes (a 72-track status built in 23-26 us, against 135-161 with a message a track)."""
    codec.extend_arrays(st, track_ids=ids, track_hits=hits, tracks_p_rel_local=rel, tracks_v_rel_local=vrel)


def of(st: pb.AgentStatus) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ids (N,), hits (N,), positions (N, 3), velocities (N, 3)) of a status's tracks, packed or (an older
    recording's) one message each. Raises ``codec.Malformed`` when the packed arrays disagree in length or a
    number is not finite."""
    if st.tracks:
        t = st.tracks
        ids = np.array([tr.id for tr in t], np.int64)
        hits = np.array([tr.hits for tr in t], np.int64)
        rel = np.array([(tr.p_rel_local.x, tr.p_rel_local.y, tr.p_rel_local.z) for tr in t], float)
        vrel = np.array([(tr.v_rel_local.x, tr.v_rel_local.y, tr.v_rel_local.z) for tr in t], float)
    else:
        ids, hits = np.array(st.track_ids, np.int64), np.array(st.track_hits, np.int64)
        rel = np.array(st.tracks_p_rel_local, float)
        vrel = np.array(st.tracks_v_rel_local, float)
        n = ids.size
        if hits.size != n or rel.size != 3 * n or vrel.size != 3 * n:
            raise codec.Malformed(f"status of agent {st.agent_id}: {n} track ids, {hits.size} hits counts, "
                                  f"{rel.size} position and {vrel.size} velocity values (3 a track)")
    if not (np.isfinite(rel).all() and np.isfinite(vrel).all()):
        raise codec.Malformed(f"status of agent {st.agent_id}: a track with a non-finite position or velocity")
    return ids, hits, rel.reshape(-1, 3), vrel.reshape(-1, 3)
