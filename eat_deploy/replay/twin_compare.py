"""``eat-deploy replay --twin``: drive the twin with a log's commands and compare its joint response
with the logged state, per joint.

The replay itself (segments, each started from the logged state, commands at their logged times,
free or fixed base) is :mod:`sim_twin.log_replay`; this module reports on it.
"""

from __future__ import annotations

from eat_deploy.replay.reader import Event
from sim_twin.log_replay import NoTrajectory, error_report, extract, make_twin, residuals, segments

__all__ = ["NoTrajectory", "compare", "make_twin"]


def compare(events: list[Event], params: dict | None = None, embodiment=None, base: str = "free",
            segment_s: float = 0.5, start_s: float = 0.0, end_s: float | None = None) -> dict:
    """Drive a twin with the log's commands; per-joint error against the logged joint angles."""
    traj = extract(events)
    segs = segments(traj, segment_s, start_s, end_s)
    if not segs:
        raise NoTrajectory("no segment with both commands and joint state")
    twin = make_twin(params, embodiment, base)
    rep = error_report(residuals(twin, traj, segs, base))
    rep.update({"segments": len(segs), "segment_s": segment_s, "base": base,
                "duration_s": round(float(sum(traj.t_state[j] - traj.t_state[i] for i, j in segs)), 4)})
    return rep
