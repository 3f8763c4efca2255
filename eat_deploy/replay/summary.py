"""Summary of a log: channels, types (by fingerprint), counts, rates, duration, gaps, damage.

``summarise(scan)`` returns the dict that ``eat-deploy replay LOG --json`` prints::

    {"events": N, "duration_s": s, "start_us": t0, "end_us": t1,
     "channels": {NAME: {"type": "leg_control_data_lcmt" | "unknown 0x..." | "mixed: a, b",
                         "count": n, "rate_hz": f, "bytes": b, "decode_errors": k,
                         "max_gap_ms": g, "gaps": m}},
     "damaged": bool, "damage_offset": int | null, "damage": [{"offset", "reason", "resumed_at",
     "skipped_bytes"}], "intact_events": n, "decode_errors": k, "gaps": [...], ...}

A *gap* is an interval between two messages of one channel longer than ``GAP_FACTOR`` times
the channel's median interval and at least ``GAP_MIN_MS``.  A *decode error* is a message whose
fingerprint is known but whose bytes do not decode (wrong length, a flipped byte in a string
length, ...).  Messages with an unknown fingerprint are counted under their fingerprint.
"""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np

from eat_deploy.replay.reader import LogScan
from lcm_types import type_of

GAP_FACTOR = 5.0
GAP_MIN_MS = 10.0
#: the gaps listed in full (the per-channel counts are always complete)
MAX_LISTED_GAPS = 20


def type_name(data: bytes) -> str:
    cls = type_of(data)
    if cls is not None:
        return cls.__name__
    if bytes(data[:13]) == b"lcm self test":  # udpm's start-up self test (LCM_SELF_TEST channel)
        return "LCM self-test"
    return f"unknown 0x{bytes(data[:8]).hex()}" if len(data) >= 8 else "unknown (shorter than a fingerprint)"


def decode(data: bytes):
    """The decoded message, or None (unknown type or undecodable bytes)."""
    cls = type_of(data)
    if cls is None:
        return None
    try:
        return cls.decode(data)
    except Exception:  # noqa: BLE001 - generated decoders raise ValueError, struct.error, UnicodeError...
        return None


def summarise(scan: LogScan, check_decode: bool = True) -> dict:
    by_channel: dict[str, list] = defaultdict(list)
    for e in scan.events:
        by_channel[e.channel].append(e)
    channels: dict[str, dict] = {}
    all_gaps: list[dict] = []
    total_errors = 0
    for name in sorted(by_channel):
        evs = by_channel[name]
        types = Counter(type_name(e.data) for e in evs)
        errors = 0
        if check_decode:
            errors = sum(1 for e in evs if type_of(e.data) is not None and decode(e.data) is None)
        total_errors += errors
        t = np.array([e.timestamp - evs[0].timestamp for e in evs], dtype=np.float64)  # u64 may exceed int64
        span = (t[-1] - t[0]) / 1e6 if len(t) > 1 else 0.0
        rate = (len(t) - 1) / span if span > 0 else 0.0
        dt = np.diff(t) / 1e3 if len(t) > 1 else np.zeros(0)
        n_gaps, max_gap = 0, float(dt.max()) if len(dt) else 0.0
        if len(dt) >= 2:
            limit = max(GAP_FACTOR * float(np.median(dt)), GAP_MIN_MS)
            idx = np.flatnonzero(dt > limit)
            n_gaps = len(idx)
            first = evs[0].timestamp - scan.events[0].timestamp
            for i in idx[:MAX_LISTED_GAPS]:
                all_gaps.append({"channel": name, "at_s": round((t[i] + first) / 1e6, 6),
                                 "gap_ms": round(float(dt[i]), 3)})
        if len(types) == 1:
            tname = next(iter(types))
        else:
            tname = "mixed: " + ", ".join(f"{k} x{v}" for k, v in types.most_common())
        channels[name] = {"type": tname, "count": len(evs), "rate_hz": round(rate, 3),
                          "bytes": sum(len(e.data) for e in evs), "decode_errors": errors,
                          "max_gap_ms": round(max_gap, 3), "gaps": n_gaps}
    if scan.events:
        t0 = min(e.timestamp for e in scan.events)
        t1 = max(e.timestamp for e in scan.events)
    else:
        t0 = t1 = 0
    all_gaps.sort(key=lambda g: g["at_s"])
    return {
        "log": str(scan.path),
        "bytes": scan.size,
        "events": len(scan.events),
        "duration_s": round((t1 - t0) / 1e6, 6),
        "start_us": t0,
        "end_us": t1,
        "channels": channels,
        "damaged": scan.damaged,
        "damage_offset": scan.damage_offset,
        "damage": [d.as_dict() for d in scan.damage],
        "intact_events": scan.intact_events,
        "decode_errors": total_errors,
        "eventnum_jumps": scan.eventnum_jumps,
        "time_reversals": scan.time_reversals,
        "gaps": all_gaps[:MAX_LISTED_GAPS],
    }


def print_summary(console, s: dict) -> None:
    """Human-readable summary (rich)."""
    from rich.table import Table

    if s["bytes"] == 0:
        console.print(f"[yellow]{s['log']} is empty[/]")
    console.print(f"[bold]{s['log']}[/]: {s['events']} events, {s['duration_s']:.3f} s, {s['bytes']} bytes")
    table = Table(show_edge=False, pad_edge=False)
    for col in ("channel", "type", "count", "rate [Hz]", "max gap [ms]", "gaps", "decode errors"):
        table.add_column(col, justify="left" if col in ("channel", "type") else "right")
    for name, c in s["channels"].items():
        table.add_row(name, c["type"], str(c["count"]), f"{c['rate_hz']:.1f}", f"{c['max_gap_ms']:.1f}",
                      str(c["gaps"]), str(c["decode_errors"]) if c["decode_errors"] else "")
    console.print(table)
    for g in s["gaps"]:
        console.print(f"gap: {g['channel']} silent for {g['gap_ms']:.1f} ms at {g['at_s']:.3f} s")
    if s["eventnum_jumps"]:
        console.print(f"event numbers jump {s['eventnum_jumps']} times (events lost or filtered out)")
    if s["time_reversals"]:
        console.print(f"timestamps go backwards {s['time_reversals']} times")
    if s["decode_errors"]:
        console.print(f"[yellow]{s['decode_errors']} messages do not decode as their type[/]")
    for d in s["damage"]:
        where = f"resumed at byte {d['resumed_at']}" if d["resumed_at"] is not None else "nothing readable after it"
        console.print(f"[bold red]damaged[/] at byte {d['offset']}: {d['reason']} ({d['skipped_bytes']} bytes "
                      f"skipped, {where})")
    if s["damaged"] and s["events"] == 0 and s["damage_offset"] == 0:
        console.print("[bold red]not an LCM log[/]: no readable event (no valid sync word 0xEDA1DA01 header)")
    elif s["damaged"]:
        console.print(f"[bold red]log damaged[/]: {s['intact_events']} intact events before byte "
                      f"{s['damage_offset']}; {s['events']} events readable in all")
