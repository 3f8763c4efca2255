"""Export a log to MCAP (JSON messages with JSON schemas: Foxglove, PlotJuggler) and to CSV.

MCAP: one MCAP channel per (LCM channel, type); topic = the LCM channel name; schema name = the
LCM type name, encoding ``jsonschema`` generated from the lcm-gen class (field names, LCM
types, array dimensions); message encoding ``json``; ``log_time`` = ``publish_time`` = the LCM
timestamp in ns; ``sequence`` = the LCM event number (mod 2^32).  Messages whose type is
unknown or that do not decode are exported too, as schema ``lcm_raw``
(``{"fingerprint": hex, "data_base64": ...}``), so the MCAP holds exactly one message per
readable LCM event.  Non-finite floats become JSON ``null``.

CSV: one file per channel (``<channel>.csv``), a header row, then one row per message:
``timestamp_us, t_s`` (seconds since the first event of the log), ``eventnum``, then every
field flattened (``q_0`` .. ``q_11``; ``map_3_4`` for 2-D arrays).  Channels whose type is
unknown are skipped and reported.
"""

from __future__ import annotations

import base64
import csv
import json
import math
import re
from pathlib import Path

from eat_deploy.replay.reader import Event
from lcm_types import type_of

_JSON_TYPES = {"int8_t": "integer", "int16_t": "integer", "int32_t": "integer", "int64_t": "integer",
               "byte": "integer", "float": "number", "double": "number", "string": "string",
               "boolean": "boolean"}
RAW_SCHEMA = {"type": "object", "title": "lcm_raw", "description": "an LCM message that did not decode",
              "properties": {"fingerprint": {"type": "string"}, "data_base64": {"type": "string"}}}


def json_schema(cls) -> dict:
    """A JSON schema for an lcm-gen Python class."""
    props = {}
    for name, tname, dims in zip(cls.__slots__, cls.__typenames__, cls.__dimensions__, strict=True):
        item = {"type": [_JSON_TYPES.get(tname, "object"), "null"] if tname in ("float", "double")
                else _JSON_TYPES.get(tname, "object")}
        if dims:
            for d in reversed(dims):
                arr = {"type": "array", "items": item}
                if isinstance(d, int):
                    arr["minItems"] = arr["maxItems"] = d
                item = arr
        item["description"] = f"LCM {tname}" + "".join(f"[{d}]" for d in (dims or []))
        props[name] = item
    doc = (cls.__doc__ or "").strip().splitlines()
    return {"type": "object", "title": cls.__name__, "description": doc[0] if doc else cls.__name__,
            "properties": props}


def _plain(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, bytes | bytearray):
        return list(v)
    return v


def message_dict(msg) -> dict:
    return {name: _plain(getattr(msg, name)) for name in msg.__slots__}


def _decode(data: bytes):
    cls = type_of(data)
    if cls is None:
        return None, None
    try:
        return cls, cls.decode(data)
    except Exception:  # noqa: BLE001 - damaged payload
        return cls, None


def export_mcap(events: list[Event], path: str | Path) -> dict:
    """Write the MCAP; returns {"messages": n, "channels": {topic: n}, "raw": n}."""
    from mcap.writer import Writer

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    counts: dict[str, int] = {}
    raw = 0
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="eat-deploy replay")
        schemas: dict[str, int] = {}
        channels: dict[tuple[str, str], int] = {}

        def schema_id(name: str, schema: dict) -> int:
            if name not in schemas:
                schemas[name] = w.register_schema(name=name, encoding="jsonschema",
                                                  data=json.dumps(schema).encode())
            return schemas[name]

        for e in events:
            cls, msg = _decode(e.data)
            if msg is not None:
                sname, payload = cls.__name__, message_dict(msg)
                sid = schema_id(sname, json_schema(cls))
            else:
                raw += 1
                sname = "lcm_raw"
                payload = {"fingerprint": bytes(e.data[:8]).hex(),
                           "data_base64": base64.b64encode(e.data).decode()}
                sid = schema_id(sname, RAW_SCHEMA)
            key = (e.channel, sname)
            if key not in channels:
                channels[key] = w.register_channel(topic=e.channel, message_encoding="json", schema_id=sid)
            t_ns = min(int(e.timestamp) * 1000, 2**64 - 1)  # a damaged timestamp may not fit
            w.add_message(channel_id=channels[key], log_time=t_ns, publish_time=t_ns,
                          sequence=e.eventnum & 0xFFFFFFFF,
                          data=json.dumps(payload, allow_nan=False, separators=(",", ":")).encode())
            counts[e.channel] = counts.get(e.channel, 0) + 1
        w.finish()
    return {"path": str(path), "messages": sum(counts.values()), "channels": counts, "raw": raw}


def read_mcap_counts(path: str | Path) -> dict[str, int]:
    """Messages per topic of an MCAP file, counted by reading every message back (tests, checks)."""
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            json.loads(message.data)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def _flat(name: str, value, out: dict) -> None:
    if isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _flat(f"{name}_{i}", v, out)
    elif isinstance(value, bytes | bytearray):
        out[name] = value.hex()
    else:
        out[name] = value


def _safe_filename(channel: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", channel) or "_"


def export_csv(events: list[Event], directory: str | Path) -> dict:
    """One CSV per channel; returns {"files": {channel: path}, "rows": {channel: n}, "skipped": {...}}."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    t0 = min((e.timestamp for e in events), default=0)
    writers: dict[str, tuple] = {}
    rows: dict[str, int] = {}
    skipped: dict[str, int] = {}
    try:
        for e in events:
            cls, msg = _decode(e.data)
            if msg is None:
                skipped[e.channel] = skipped.get(e.channel, 0) + 1
                continue
            flat: dict = {"timestamp_us": e.timestamp, "t_s": f"{(e.timestamp - t0) / 1e6:.6f}",
                          "eventnum": e.eventnum}
            for name in msg.__slots__:
                _flat(name, getattr(msg, name), flat)
            key = e.channel
            if key not in writers:
                fname = _safe_filename(key)
                path = directory / f"{fname}.csv"
                n = 1
                while any(w[2] == path for w in writers.values()):
                    n += 1
                    path = directory / f"{fname}_{n}.csv"
                fh = open(path, "w", newline="")  # noqa: SIM115 - closed below
                wr = csv.DictWriter(fh, fieldnames=list(flat), extrasaction="ignore")
                wr.writeheader()
                writers[key] = (fh, wr, path, cls)
            fh, wr, path, cls0 = writers[key]
            if cls is not cls0:  # a second type on the same channel: not representable in one table
                skipped[key] = skipped.get(key, 0) + 1
                continue
            wr.writerow(flat)
            rows[key] = rows.get(key, 0) + 1
    finally:
        for fh, *_ in writers.values():
            fh.close()
    return {"directory": str(directory), "files": {k: str(v[2]) for k, v in writers.items()}, "rows": rows,
            "skipped": skipped}
