"""The Foxglove live view (``run --foxglove``, ``twin --foxglove``), the Foxglove topics of ``replay --export-mcap``,
the shipped layout, and ``bench loop --foxglove``.

The live test needs the private network namespace (udpm between the processes)::

    scripts/netns-run python -m pytest -q tests/test_live_view.py

A WebSocket client written here with the ``websockets`` package speaks Foxglove's protocol (subprotocol
``foxglove.sdk.v1``: ``advertise``, ``subscribe``, binary message frames ``0x01, uint32 subscription,
uint64 log time, payload``; ``fetchAsset``, answered by ``0x04, uint32 request, uint8 status, uint32 error
length, error, data``) and decodes the protobuf payloads with the FileDescriptorSet each channel advertises.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import struct
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET

import lcm
import numpy as np
import pytest
from conftest import NETNS_URL
from sessions import interrupt_and_wait, wait_for_twin_state

from lcm_types.channels import COMMAND, LEG_DATA, STATE_ESTIMATOR
from lcm_types.fast import decode_leg_control_command, decode_leg_control_data, decode_state_estimator

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

URL = NETNS_URL
CLI = [sys.executable, "-m", "eat_deploy.cli"]
SHAPE = "0.3,0.2,0.2"
LEGS = ("FR", "FL", "HR", "HL")
URDF_URI = "package://eat_deploy/mini_cheetah.urdf"
netns = pytest.mark.netns


# --- a Foxglove WebSocket client ----------------------------------------------------------------------
def message_class(name: str, schema_b64: str):
    """The protobuf class of ``name`` from a channel's advertised schema (base64 FileDescriptorSet)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


async def watch(port: int, timeout: float) -> dict:
    """Subscribe to every channel of the server on ``port`` until it goes away (or ``timeout``); fetch the URDF.

    Returns {"channels": {topic: advertised channel}, "messages": {topic: [(receive time, log time, message)]},
    "asset": bytes | None}."""
    out = {"channels": {}, "messages": {}, "asset": None}
    classes, by_sub = {}, {}
    try:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                      max_size=None) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            end = time.monotonic() + timeout
            await ws.send(json.dumps({"op": "fetchAsset", "uri": URDF_URI, "requestId": 1}))
            while time.monotonic() < end:
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        subs = []
                        for ch in msg["channels"]:
                            sid = len(by_sub) + 1
                            by_sub[sid] = ch["topic"]
                            out["channels"][ch["topic"]] = ch
                            if ch["encoding"] == "protobuf":
                                classes[ch["topic"]] = message_class(ch["schemaName"], ch["schema"])
                            subs.append({"id": sid, "channelId": ch["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    continue
                if frame[0] == 1:  # kept as received, decoded after the session (this process must keep up)
                    sid, log_time = struct.unpack_from("<IQ", frame, 1)
                    out["messages"].setdefault(by_sub[sid], []).append((time.monotonic(), log_time, frame[13:]))
                elif frame[0] == 4:
                    request, status, n = struct.unpack_from("<IBI", frame, 1)
                    assert request == 1 and status == 0, frame[10:10 + n]
                    out["asset"] = frame[10 + n:]
    except (websockets.ConnectionClosed, ConnectionError, OSError):
        pass  # the server stopped with its process
    for topic, samples in out["messages"].items():
        decode = classes[topic].FromString if topic in classes else json.loads
        samples[:] = [(t, log_time, decode(payload)) for t, log_time, payload in samples]
    return out


class LcmTap(threading.Thread):
    """Everything on the state and command channels, as the robot's side sees it (kept raw, decoded at the end:
    this process must keep up with 2000 datagrams a second on a loaded machine)."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.lc = lcm.LCM(URL + "&recv_buf_size=8388608")
        self.raw: dict[str, list[bytes]] = {LEG_DATA: [], STATE_ESTIMATOR: [], COMMAND: []}
        self.lc.subscribe(LEG_DATA, self._on_leg)
        for channel in (STATE_ESTIMATOR, COMMAND):
            self.lc.subscribe(channel, lambda c, d: self.raw[c].append(d))
        self.leg_times: list[float] = []
        self.stop = threading.Event()

    def _on_leg(self, channel: str, data: bytes) -> None:
        self.raw[channel].append(data)
        self.leg_times.append(time.monotonic())

    def run(self) -> None:
        while not self.stop.is_set():
            self.lc.handle_timeout(50)

    def loss(self) -> float:
        """The share of the twin's 500 Hz leg_control_data this listener missed."""
        t = self.leg_times
        return max(0.0, 1.0 - (len(t) - 1) / (500.0 * (t[-1] - t[0])))

    def decoded(self) -> tuple[list, list, list]:
        """(leg_control_data, state_estimator, spi_debug_cmd) messages heard, decoded."""
        return ([decode_leg_control_data(d) for d in self.raw[LEG_DATA]],
                [decode_state_estimator(d) for d in self.raw[STATE_ESTIMATOR]],
                [decode_leg_control_command(d) for d in self.raw[COMMAND]])


def key(values) -> tuple[float, ...]:
    """float32 values as the doubles they are on the Foxglove side (exact)."""
    return tuple(np.asarray(values, dtype=np.float32).astype(np.float64).tolist())


def joints(msg) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    names = [j.name for j in msg.joints]
    return (names, np.array([j.position for j in msg.joints]), np.array([j.velocity for j in msg.joints]),
            np.array([j.effort for j in msg.joints]))


def rotate(quat, v) -> np.ndarray:
    x, y, z, w = quat
    u = np.array([x, y, z])
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def feet_in_hip_frames(tf) -> dict[str, np.ndarray]:
    """Each foot's position relative to its abad pivot, in trunk axes, composed along trunk -> ... -> foot."""
    by_child = {t.child_frame_id: t for t in tf.transforms}
    out = {}
    for leg in LEGS:
        pos, quat, parent = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), "trunk"
        for child in (f"{leg}_abad_link", f"{leg}_thigh", f"{leg}_shank", f"{leg}_foot"):
            t = by_child[child]
            assert t.parent_frame_id == parent
            pos = pos + rotate(quat, np.array([t.translation.x, t.translation.y, t.translation.z]))
            quat = quat_mul(quat, np.array([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w]))
            if parent == "trunk":
                hip = pos.copy()
            parent = child
        out[leg] = pos - hip
    return out


def quat_mul(a, b) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def rate_hz(samples) -> float:
    """Messages per second by their log time (the server's stamp: when the state arrived there)."""
    t = [s[1] / 1e9 for s in samples]
    return (len(t) - 1) / (t[-1] - t[0])


# --- the live view against the twin ---------------------------------------------------------------
def _cli(*args: str) -> subprocess.Popen:
    env = dict(os.environ, TERM="dumb", PYTHONUNBUFFERED="1")
    env.pop("LCM_DEFAULT_URL", None)
    return subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _realtime_permitted() -> bool:
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def _live_port(proc: subprocess.Popen, timeout: float = 60.0) -> int:
    """The port from the ``live view: ws://127.0.0.1:PORT`` line on stderr."""
    end = time.monotonic() + timeout
    lines = []
    while time.monotonic() < end:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("live view: ws://"):
            return int(line.split()[2].rsplit(":", 1)[1])
    raise AssertionError(f"no live view line: {lines}")


@netns
def test_live_view_of_run_and_twin_carries_the_lcm_traffic():
    twin = _cli("twin", "--lcm-url", URL, "--quiet", "--rt-priority", "10", "--embodiment", SHAPE, "--foxglove",
                "--foxglove-port", "0")
    tap, run = LcmTap(), None
    try:
        twin_port = _live_port(twin)
        wait_for_twin_state(URL, twin)
        tap.start()
        # real-time priority where permitted: the view publishes only in a step's spare time, which a starved
        # normal-priority run on the loaded 2-core machine does not always have
        run = _cli("run", "--no-guard", "--policy", "stand", "--embodiment", SHAPE, "--lcm-url", URL, "--yes",
                   "--seconds", "2", "--json", "--wait-timeout", "20", "--foxglove", "--foxglove-port", "0",
                   "--rt-priority", "20" if _realtime_permitted() else "0")
        run_port = _live_port(run)

        async def both():
            return await asyncio.gather(watch(run_port, 60), watch(twin_port, 8))

        seen_run, seen_twin = asyncio.run(both())
        out, err = run.communicate(timeout=60)
    finally:
        if run is not None and run.poll() is None:
            run.kill()
        interrupt_and_wait(twin)
        tap.stop.set()
    assert run.returncode in (0, 4), err  # 4: a VM stall ended it on stale state (tests/sessions.py); the view ran
    summary = json.loads(out)

    # the schemas are Foxglove's, protobuf with their descriptors
    chans = seen_run["channels"]
    assert chans["/joint_states"]["schemaName"] == "foxglove.JointStates"
    assert chans["/joint_targets"]["schemaName"] == "foxglove.JointStates"
    assert chans["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert chans["/events"]["schemaName"] == "foxglove.Log"
    assert all(chans[t]["schemaEncoding"] == "protobuf" for t in ("/joint_states", "/tf", "/events"))

    tap.join(5)
    heard_legs, heard_estimates, heard_commands = tap.decoded()
    legs = {}
    for m in heard_legs:
        legs.setdefault(key(m["q"]), []).append(m)
    estimates = {key(m["p"]) for m in heard_estimates}
    targets = {key(m["q_des"]) for m in heard_commands}
    for name, seen in (("run", seen_run), ("twin", seen_twin)):
        states = seen["messages"]["/joint_states"]
        assert rate_hz(states) == pytest.approx(50, abs=12), (name, rate_hz(states), summary)  # per step / 10 states
        tf_at = {s[1]: s[2] for s in seen["messages"]["/tf"]}
        assert len(states) >= 40
        missing = unheard = 0
        for _, t, msg in states:
            names, q, qd, tau = joints(msg)
            assert names[:3] == ["FR_abad", "FR_hip", "FR_knee"] and len(names) == 12
            match = legs.get(tuple(q.tolist()))
            if not match:  # the state of a udpm datagram this busy listener dropped
                unheard += 1
                continue
            assert any(key(m["qd"]) == tuple(qd.tolist()) and key(m["tau_est"]) == tuple(tau.tolist()) for m in match)
            tf = tf_at.get(t)  # the transforms of the same state (the last frame's may be cut off at the end)
            if tf is None:
                missing += 1
                continue
            trunk = next(x for x in tf.transforms if x.child_frame_id == "trunk")
            assert trunk.parent_frame_id == "world"
            if (trunk.translation.x, trunk.translation.y, trunk.translation.z) not in estimates:
                unheard += 1  # a state_estimator datagram the listener dropped
            feet = feet_in_hip_frames(tf)  # the transform chain ends where the robot says each foot is
            p = np.asarray(match[0]["p"], dtype=np.float64).reshape(4, 3)
            for i, leg in enumerate(LEGS):
                np.testing.assert_allclose(feet[leg], p[i], atol=2e-5)
        assert missing <= 2, missing
        # a frame this listener cannot check is one whose datagram it dropped: no more than it drops overall
        loss = tap.loss()
        assert loss < 0.3 and unheard <= (2 * loss + 0.03) * len(states), (unheard, len(states), loss)
    # run's targets are the commands it sent; the twin's what it applied (the same, as the stock robot holds them)
    sent = seen_run["messages"]["/joint_targets"]
    assert len(sent) >= 40 and all(tuple(joints(m)[1].tolist()) in targets for _, _, m in sent)
    applied = [tuple(joints(m)[1].tolist()) for _, _, m in seen_twin["messages"]["/joint_targets"]]
    applied = [q for q in applied if any(q)]  # before run's first command the twin applies none (zeros)
    assert applied and all(q in targets for q in applied)
    # the controller's modes arrive as Foxglove logs, its timing as JSON
    events = [m.message for _, _, m in seen_run["messages"]["/events"]]
    assert "mode standing up" in events and "mode policy" in events
    ctl = [m for _, _, m in seen_run["messages"]["/controller"]]
    assert {"standing up", "policy"} <= {m["mode_name"] for m in ctl}
    assert all(m["state_age_ms"] is not None for m in ctl)
    # the URDF: served as an asset and published, its links the frames of /tf, the twin's shank length
    for seen in (seen_run, seen_twin):
        robot = ET.fromstring(seen["asset"])
        links = {link.get("name") for link in robot.iter("link")}
        frames = {t.child_frame_id for t in seen["messages"]["/tf"][-1][2].transforms} | {"trunk"}
        assert links == frames - {"world"} | {"trunk"} and len(links) == 17
        foot = next(j for j in robot.iter("joint") if j.get("name") == "FR_foot_fixed")
        assert float(foot.find("origin").get("xyz").split()[2]) == pytest.approx(-0.2)
        assert seen["messages"]["/robot_description"][0][2]["data"].encode() == seen["asset"]


# --- the MCAP export ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    """A short controller + twin run in one process over memq, logged by the controller (--log)."""
    from eat_deploy.control.in_process import run_logged
    from eat_deploy.policy.base import load_policy
    from sim_twin.embodiment import Embodiment

    log = tmp_path_factory.mktemp("logs") / "run.lcmlog"
    assert run_logged(load_policy("stand"), Embodiment.parse(SHAPE), seconds=0.5, log=log)["exit_code"] == 0
    return log


def test_exported_mcap_has_foxglove_schemas_and_the_logs_values(run_log, tmp_path):
    from mcap.reader import make_reader

    from eat_deploy.replay.reader import scan_log

    out = tmp_path / "run.mcap"
    r = subprocess.run([*CLI, "replay", str(run_log), "--export-mcap", str(out), "--json"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["mcap"]["embodiment"] == pytest.approx([0.3, 0.2, 0.2])
    events = scan_log(run_log).events
    leg_events = [e for e in events if e.channel == LEG_DATA]
    legs: dict[int, list] = {}
    for e in leg_events:
        legs.setdefault(e.timestamp * 1000, []).append(decode_leg_control_data(e.data))
    messages: dict[str, list] = {}
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        for schema, channel, message in reader.iter_messages():
            if channel.topic.startswith("/"):
                if channel.message_encoding == "protobuf":
                    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                    pool = descriptor_pool.DescriptorPool()
                    for fd in fds.file:
                        pool.Add(fd)
                    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                    decoded = cls.FromString(message.data)
                else:
                    decoded = json.loads(message.data)
                messages.setdefault(channel.topic, []).append((message.log_time, decoded))
        attachments = list(reader.iter_attachments())
    assert {t: (schemas[t].name, schemas[t].encoding) for t in ("/joint_states", "/tf", "/joint_targets", "/events")} \
        == {"/joint_states": ("foxglove.JointStates", "protobuf"), "/tf": ("foxglove.FrameTransforms", "protobuf"),
            "/joint_targets": ("foxglove.JointStates", "protobuf"), "/events": ("foxglove.Log", "protobuf")}
    states = messages["/joint_states"]
    n = len(leg_events)  # one frame per 10 leg_control_data (50 Hz), and the last one at the end
    assert len(states) == n // 10 + (n % 10 > 0)
    for t, msg in states:  # each is a leg_control_data logged at its time
        _, q, qd, tau = joints(msg)
        assert any(tuple(q.tolist()) == key(m["q"]) and tuple(tau.tolist()) == key(m["tau_est"]) for m in legs[t])
        assert msg.timestamp.seconds * 10**9 + msg.timestamp.nanos == t
    tf = messages["/tf"][-1][1]
    assert {x.child_frame_id for x in tf.transforms} >= {"trunk", "FR_abad_link", "HL_shank", "HL_foot"}
    feet = feet_in_hip_frames(tf)
    last = legs[messages["/tf"][-1][0]][-1]
    np.testing.assert_allclose(feet["HL"], np.asarray(last["p"], dtype=np.float64).reshape(4, 3)[3], atol=2e-5)
    logged = [m.message for _, m in messages["/events"]]
    assert [e for e in logged if e in ("mode standing up", "mode policy", "mode damping")] == [
        "mode standing up", "mode policy", "mode damping"], logged
    urdf = messages["/robot_description"][0][1]["data"]
    assert [a.name for a in attachments] == ["mini_cheetah.urdf"] and attachments[0].data.decode() == urdf
    foot = next(j for j in ET.fromstring(urdf).iter("joint") if j.get("name") == "HL_foot_fixed")
    assert float(foot.find("origin").get("xyz").split()[2]) == pytest.approx(-0.2)  # the log's hind tibia
    assert s["mcap"]["scene"]["/joint_states"] == len(states)


# --- the layout, the missing extra, bench loop ------------------------------------------------------------
def test_the_shipped_layout_is_the_generated_one_and_names_published_topics():
    from eat_deploy.live import scene
    from eat_deploy.live.layout import LAYOUT_FILE, layout_json

    text = LAYOUT_FILE.read_text()
    assert text == layout_json(), "eat_deploy/live/layout.json is stale: python -m eat_deploy.live.layout"
    topics = set(scene.MESSAGE_TYPES) | set(scene.JSON_SCHEMAS)
    found = set()

    def walk(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k in ("value", "topicToRender", "topic") and isinstance(v, str):
                    found.add(v.split(".")[0])
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    layout = json.loads(text)
    walk(layout)
    assert found and found <= topics, found - topics
    assert URDF_URI in text


def test_run_foxglove_without_the_extra_says_which_extra_in_one_line():
    from test_cli import cli, one_line

    res = cli("run", "--policy", "stand", "--embodiment", SHAPE, "--lcm-url", "memq://", "--seconds", "1",
              "--rt-priority", "0", "--foxglove", blocked="foxglove")
    assert res.returncode == 2, res.stderr
    line = one_line(res.stderr)
    assert line.startswith("error: eat-deploy run needs foxglove-sdk: pip install ") and "[foxglove]" in line


def test_bench_loop_foxglove_measures_both_in_one_run():
    r = subprocess.run([*CLI, "bench", "loop", "--foxglove", "--seconds", "1", "--policy", "stand", "--embodiment",
                        SHAPE, "--rt-priority", "0", "--json"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    run, plain, live = res["run"], res["plain"], res["foxglove"]
    assert run["seconds"] == pytest.approx(2.0, abs=0.05)  # one run, the publishing on in every other second
    assert plain["policy_steps"] >= 35 and live["policy_steps"] >= 35
    assert plain["policy_steps"] + live["policy_steps"] <= run["policy_steps"]
    assert run["live_frames"] >= 35 and run["client_messages"] >= 3 * 35  # the client really received them
    assert run["client_topics"]["/joint_states"] >= 35
    assert res["difference"]["state_to_command_p99_ms"] == pytest.approx(
        live["state_to_command_p99_ms"] - plain["state_to_command_p99_ms"], abs=1e-3)


def test_bench_loop_that_measured_nothing_fails_in_one_line():
    r = subprocess.run([*CLI, "bench", "loop", "--seconds", "1", "--policy", "eat", "--embodiment", "0.45,0.35,0.1",
                        "--rt-priority", "0", "--json"], capture_output=True, text=True, timeout=180)
    assert r.returncode != 0 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: bench loop measured nothing: "), r.stderr
