"""Export a log to MCAP (Foxglove's schemas for the 3D scene, JSON for every LCM message) and to CSV.

MCAP, two parts:

* the LCM messages: one MCAP channel per (LCM channel, type); topic = the LCM channel name; schema
  name = the LCM type name, encoding ``jsonschema`` generated from the lcm-gen class (field names,
  LCM types, array dimensions); message encoding ``json``; ``log_time`` = ``publish_time`` = the LCM
  timestamp in ns; ``sequence`` = the LCM event number (mod 2^32).  Messages whose type is unknown
  or that do not decode are exported too, as schema ``lcm_raw`` (``{"fingerprint": hex,
  "data_base64": ...}``), so these topics hold exactly one message per readable LCM event.
  Every float is a JSON number (one ``"type"`` per schema field, as Foxglove's and Lichtblick's parser
  needs): non-finite ones are written +-1e999 and named in the message's ``nonfinite`` list
  (:mod:`eat_deploy.viewer_json`).
* the scene, the live view's topics and schemas (:mod:`eat_deploy.live.scene`: ``/joint_states``,
  ``/tf`` ... as ``foxglove.JointStates``, ``foxglove.FrameTransforms`` ... protobuf, and the JSON
  ones), one frame per 10 ``leg_control_data`` messages, for the log's embodiment (the telemetry's,
  else the twin's status, else stock).  The URDF is on ``/robot_description`` and attached as
  ``mini_cheetah.urdf``.  Scene topics start with ``/``; LCM channel names do not.

CSV: one file per channel (``<channel>.csv``), a header row, then one row per message:
``timestamp_us, t_s`` (seconds since the first event of the log), ``eventnum``, then every
field flattened (``q_0`` .. ``q_11``; ``map_3_4`` for 2-D arrays).  Channels whose type is
unknown are skipped and reported.
"""

from __future__ import annotations

import base64
import csv
import json
import re
import struct
from pathlib import Path

from eat_deploy import viewer_json
from eat_deploy.replay.reader import Event
from lcm_types import eat_telemetry_t, eat_twin_status_t, type_of
from sim_twin.embodiment import STOCK, Embodiment

_JSON_TYPES = {"int8_t": "integer", "int16_t": "integer", "int32_t": "integer", "int64_t": "integer",
               "byte": "integer", "float": "number", "double": "number", "string": "string",
               "boolean": "boolean"}
RAW_SCHEMA = {"type": "object", "title": "lcm_raw", "description": "an LCM message that did not decode",
              "properties": {"fingerprint": {"type": "string"}, "data_base64": {"type": "string"}}}


def json_schema(cls) -> dict:
    """A JSON schema for an lcm-gen Python class."""
    props = {}
    for name, tname, dims in zip(cls.__slots__, cls.__typenames__, cls.__dimensions__, strict=True):
        item = {"type": _JSON_TYPES[tname]}  # our LCM types nest no other type
        if dims:
            for d in reversed(dims):
                arr = {"type": "array", "items": item}
                if isinstance(d, int):
                    arr["minItems"] = arr["maxItems"] = d
                item = arr
        item["description"] = f"LCM {tname}" + "".join(f"[{d}]" for d in (dims or []))
        props[name] = item
    props[viewer_json.NONFINITE] = viewer_json.NONFINITE_SCHEMA
    doc = (cls.__doc__ or "").strip().splitlines()
    return {"type": "object", "title": cls.__name__, "description": doc[0] if doc else cls.__name__,
            "properties": props}


def _plain(v):
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, bytes | bytearray):
        return list(v)
    return v


def message_dict(msg) -> dict:
    """The fields of a decoded LCM message (floats as they are: :func:`eat_deploy.viewer_json.dumps` writes them)."""
    return {name: _plain(getattr(msg, name)) for name in msg.__slots__}


def _decode(data: bytes):
    cls = type_of(data)
    if cls is None:
        return None, None
    try:
        return cls, cls.decode(data)
    except Exception:  # noqa: BLE001 - damaged payload
        return cls, None


def log_embodiment(events: list[Event]) -> Embodiment:
    """The shape the log's robot had: the first telemetry's, else the twin status's, else the stock robot."""
    for wanted in (eat_telemetry_t, eat_twin_status_t):
        for e in events:
            if type_of(e.data) is wanted:
                try:
                    return Embodiment.from_sequence(wanted.decode(e.data).embodiment)
                except (ValueError, struct.error):
                    continue
    return STOCK


class _SceneWriter:
    """The live view's scene topics (:mod:`eat_deploy.live.scene`) into an open MCAP writer."""

    def __init__(self, w, embodiment: Embodiment) -> None:
        from eat_deploy.live import scene as sc

        self.sc, self.w = sc, w
        self.scene = sc.Scene(embodiment)
        self.channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        for topic, cls in sc.MESSAGE_TYPES.items():
            schema = cls.get_schema()
            sid = w.register_schema(name=schema.name, encoding=schema.encoding, data=schema.data)
            self.channels[topic] = w.register_channel(topic=topic, message_encoding=schema.encoding, schema_id=sid)
        for topic, js in sc.JSON_SCHEMAS.items():
            sid = w.register_schema(name=js["title"], encoding="jsonschema", data=json.dumps(js).encode())
            self.channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self.described = False

    def feed(self, channel: str, data: bytes, t_ns: int) -> None:
        self.scene.feed(channel, data, t_ns)
        if self.scene.due():
            self.flush(t_ns)

    def flush(self, t_ns: int) -> None:
        frame = self.scene.frame()
        if not self.described and frame:
            self.described = True
            frame.insert(0, self.scene.robot_description(t_ns))
            urdf = self.scene.urdf().encode()
            self.w.add_attachment(create_time=t_ns, log_time=t_ns, name="mini_cheetah.urdf",
                                  media_type="application/xml", data=urdf)
        for topic, t, msg in frame:
            data = viewer_json.dumps(msg) if isinstance(msg, dict) else msg
            self.w.add_message(channel_id=self.channels[topic], log_time=t, publish_time=t, sequence=0, data=data)
            self.counts[topic] = self.counts.get(topic, 0) + 1


def export_mcap(events: list[Event], path: str | Path) -> dict:
    """Write the MCAP; returns {"messages": n, "channels": {topic: n}, "raw": n, "scene": {topic: n},
    "embodiment": [T, F, H]} (messages and channels: the LCM part)."""
    from mcap.writer import Writer

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    counts: dict[str, int] = {}
    raw = 0
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="eat-deploy replay")
        embodiment = log_embodiment(events)
        scene = _SceneWriter(w, embodiment)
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
                          data=viewer_json.dumps(payload))
            counts[e.channel] = counts.get(e.channel, 0) + 1
            if msg is not None:
                scene.feed(e.channel, e.data, t_ns)
        if events:
            scene.flush(t_ns)
        w.finish()
    return {"path": str(path), "messages": sum(counts.values()), "channels": counts, "raw": raw,
            "scene": scene.counts, "embodiment": embodiment.to_list()}


def is_scene_topic(topic: str) -> bool:
    """A topic of the scene part (``/joint_states`` ...), not an LCM channel."""
    return topic.startswith("/")


def read_mcap_counts(path: str | Path, scene: bool = False) -> dict[str, int]:
    """Messages per LCM channel of an MCAP file (``scene``: the scene topics too), counted by reading every
    message back: JSON parsed, protobuf parsed with the schema's descriptor."""
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if is_scene_topic(channel.topic) and not scene:
                continue
            if channel.message_encoding == "json":
                json.loads(message.data)
            else:
                protobuf_class(schema.name, schema.data).FromString(message.data)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def protobuf_class(name: str, descriptor_set: bytes):
    """The protobuf message class of ``name`` from a serialized FileDescriptorSet (an MCAP protobuf schema)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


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
