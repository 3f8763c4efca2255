"""Republish a log to an LCM URL: ``lcm-logplayer`` plus channel filter, seek and loop.

Timing follows the log's own timestamps (divided by ``speed``; ``speed <= 0`` publishes as fast
as possible), measured on a monotonic clock from the first published event, so a slow publish
never accumulates drift.  ``start_s`` seeks to that many seconds after the first event of the
log (the same origin as ``lcm-logfilter -s``); ``loops`` plays the selection that many times
(0: until interrupted).  Only the events the reader could read are published: the damaged
regions of a damaged log are skipped.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable

from eat_deploy.replay.reader import Event


def select(events: list[Event], channel_regex: str | None = None, start_s: float = 0.0) -> list[Event]:
    """The events to play: channel fully matching the regex (as LCM's subscribe), from ``start_s`` on."""
    pattern = re.compile(channel_regex) if channel_regex else None
    if not events:
        return []
    t_start = events[0].timestamp + int(round(start_s * 1e6))
    return [e for e in events if e.timestamp >= t_start and (pattern is None or pattern.fullmatch(e.channel))]


def republish(
    events: list[Event],
    lc,
    speed: float = 1.0,
    channel_regex: str | None = None,
    start_s: float = 0.0,
    loops: int = 1,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    on_event: Callable[[Event], None] | None = None,
) -> dict:
    """Publish the selected events on ``lc``; returns {"published": n, "loops": k, "channels": {...}}."""
    chosen = select(events, channel_regex, start_s)
    counts: dict[str, int] = {}
    played = 0
    published = 0
    while chosen and (loops == 0 or played < loops):
        t0_log = chosen[0].timestamp
        t0 = clock()
        for e in chosen:
            if speed > 0:
                due = t0 + (e.timestamp - t0_log) / 1e6 / speed
                wait = due - clock()
                if wait > 0:
                    sleep(wait)
            lc.publish(e.channel, e.data)
            published += 1
            counts[e.channel] = counts.get(e.channel, 0) + 1
            if on_event is not None:
                on_event(e)
        played += 1
    return {"published": published, "loops": played, "selected": len(chosen), "channels": counts}
