"""Every viewer opens our data: the JSON schemas of the MCAP export and the live view load in Foxglove Studio's
and Lichtblick's JSON-schema parser, every JSON message matches its schema, and the live server's subprotocol.

The rules of that parser (``parseJsonSchema`` in their mcap-support package), as checked by
:func:`schema_problems`: the top level is an object; every property has exactly one ``"type"``, a string (a
list of types such as ``["number", "null"]`` is rejected), among object, array, number, integer, string and
boolean; an array has ``"items"`` (checked by the same rules); an object has ``"properties"`` (each checked by
the same rules).  :func:`message_problems` checks a message against such a schema: each value's JSON type is
its property's (an integer is a number too; ``null`` is no type of ours), arrays item by item.
"""

from __future__ import annotations

import asyncio
import json
import math

import pytest

from eat_deploy import viewer_json
from eat_deploy.live import scene as sc
from lcm_types.channels import LEG_DATA, STATE_ESTIMATOR, TELEMETRY

TYPES = {"object", "array", "number", "integer", "string", "boolean"}


def schema_problems(schema: dict, path: str = "") -> list[str]:
    t = schema.get("type")
    if not isinstance(t, str) or t not in TYPES:
        return [f"{path or '/'}: type {t!r} is not one of {sorted(TYPES)}"]
    out = []
    if t == "array":
        if "items" not in schema:
            return [f"{path}: array without items"]
        out += schema_problems(schema["items"], path + "[]")
    if t == "object":
        if "properties" not in schema:
            return [f"{path or '/'}: object without properties"]
        for name, prop in schema["properties"].items():
            out += schema_problems(prop, f"{path}.{name}")
    return out


def message_problems(schema: dict, value, path: str = "") -> list[str]:
    t = schema["type"]
    ok = {"object": isinstance(value, dict), "array": isinstance(value, list), "string": isinstance(value, str),
          "boolean": isinstance(value, bool), "integer": isinstance(value, int) and not isinstance(value, bool),
          "number": isinstance(value, int | float) and not isinstance(value, bool)}[t]
    if not ok:
        return [f"{path or '/'}: {value!r} is not {t}"]
    if t == "array":
        return [p for i, v in enumerate(value) for p in message_problems(schema["items"], v, f"{path}[{i}]")]
    if t == "object":
        return [p for k, v in value.items()
                for p in (message_problems(schema["properties"][k], v, f"{path}.{k}") if k in schema["properties"]
                          else [f"{path}.{k}: not in the schema"])]
    return []


@pytest.fixture(scope="module")
def mcap_file(tmp_path_factory):
    """A short controller + twin run over memq, logged, with one telemetry of non-finite values, exported."""
    import dataclasses

    from eat_deploy.control.in_process import run_logged
    from eat_deploy.policy.base import load_policy
    from eat_deploy.replay.export import export_mcap
    from eat_deploy.replay.reader import scan_log
    from lcm_types import eat_telemetry_t
    from sim_twin.embodiment import Embodiment

    d = tmp_path_factory.mktemp("mcap")
    log = d / "run.lcmlog"
    assert run_logged(load_policy("stand"), Embodiment(0.3, 0.2, 0.2), seconds=0.5, log=log)["exit_code"] == 0
    events = scan_log(log).events
    last = next(e for e in reversed(events) if e.channel == TELEMETRY)
    bad = eat_telemetry_t.decode(last.data)
    bad.mode, bad.distance_m = 3, -math.inf
    bad.action = [math.nan if i == 2 else v for i, v in enumerate(bad.action)]
    bad.q_des = [math.inf if i == 0 else v for i, v in enumerate(bad.q_des)]
    events.append(dataclasses.replace(last, data=bad.encode(), timestamp=last.timestamp + 1,
                                      eventnum=events[-1].eventnum + 1))
    export_mcap(events, d / "run.mcap")
    return d / "run.mcap"


def test_every_exported_schema_loads_and_every_json_message_matches_it(mcap_file):
    from mcap.reader import make_reader

    checked: dict[str, int] = {}
    nonfinite = []
    with open(mcap_file, "rb") as f:
        reader = make_reader(f)
        for schema in reader.get_summary().schemas.values():
            if schema.encoding == "jsonschema":
                assert schema_problems(json.loads(schema.data)) == [], schema.name
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding != "json":
                continue
            msg = json.loads(message.data)
            problems = message_problems(json.loads(schema.data), msg)
            assert problems == [], (channel.topic, problems[:5])
            checked[channel.topic] = checked.get(channel.topic, 0) + 1
            nonfinite += [(channel.topic, msg[viewer_json.NONFINITE])] if viewer_json.NONFINITE in msg else []
    assert {LEG_DATA, STATE_ESTIMATOR, TELEMETRY, "/controller", "/policy"} <= set(checked), checked
    assert checked["/controller"] >= 10
    # the non-finite telemetry: numbers (+-1e999, read back as +-inf), each one named
    assert (TELEMETRY, ["action[2]=nan", "q_des[0]=inf", "distance_m=-inf"]) in nonfinite, nonfinite
    assert ("/policy", ["action[2]=nan", "q_des[0]=inf"]) in nonfinite, nonfinite
    assert ("/controller", ["distance_m=-inf"]) in nonfinite, nonfinite


def test_the_live_scene_messages_match_their_advertised_schemas(mcap_file):
    """The live view's JSON topics (/controller, /policy, /robot_description): the first /controller message has
    no period (left out, not null); every message of the run matches the schema the server advertises."""
    from mcap.reader import make_reader

    ctl = []
    with open(mcap_file, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=list(sc.JSON_SCHEMAS)):
            msg = json.loads(message.data)
            assert message_problems(sc.JSON_SCHEMAS[channel.topic], msg) == [], (channel.topic, msg)
            if channel.topic == sc.CONTROLLER:
                ctl.append(msg)
    assert "period_ms" not in ctl[0] and all("period_ms" in m for m in ctl[1:]), ctl[:2]
    for schema in sc.JSON_SCHEMAS.values():
        assert schema_problems(schema) == []


def test_non_finite_floats_are_numbers_named_in_nonfinite():
    text = viewer_json.dumps({"a": [1.0, math.nan], "b": -math.inf, "c": "1e999"})
    assert text == b'{"a":[1.0,1e999],"b":-1e999,"c":"1e999","nonfinite":["a[1]=nan","b=-inf"]}'
    assert json.loads(text)["b"] == -math.inf


def test_a_client_offering_only_the_old_subprotocol_is_refused():
    """The server speaks foxglove.sdk.v1 only: a client offering only foxglove.websocket.v1 (older Foxglove,
    Lichtblick before late 2025) gets HTTP 400 (docs/robot.md, "Live view in Foxglove")."""
    websockets = pytest.importorskip("websockets")
    pytest.importorskip("foxglove")
    from eat_deploy.live.server import start
    from sim_twin.embodiment import STOCK

    live = start(0, STOCK)
    try:
        async def connect(protocol: str):
            async with websockets.connect(f"ws://127.0.0.1:{live.port}", subprotocols=[protocol]) as ws:
                return ws.subprotocol

        assert asyncio.run(connect("foxglove.sdk.v1")) == "foxglove.sdk.v1"
        with pytest.raises(websockets.InvalidStatus) as refused:
            asyncio.run(connect("foxglove.websocket.v1"))
        assert refused.value.response.status_code == 400
    finally:
        live.close()
