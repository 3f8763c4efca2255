"""The robot's LCM traffic as Foxglove messages: one builder for the live view and the MCAP export.

:class:`Scene` is fed raw LCM messages (``feed``: it only keeps the bytes, cheap enough for the
control thread) and turns the newest of them into one frame of Foxglove messages (``frame``):

==================== ======================== ==================================================
topic                schema                   content
==================== ======================== ==================================================
``/joint_states``    ``foxglove.JointStates`` ``leg_control_data``: q, qd, tau_est per joint
``/joint_targets``   ``foxglove.JointStates`` the newest command (``spi_debug_cmd``, ``eat_run_cmd``
                                              or the twin's ``leg_control_command``): q_des,
                                              qd_des, tau_ff
``/tf``              ``foxglove.FrameTransforms`` world -> trunk (``state_estimator`` p, quat) and
                                              trunk -> abad link -> thigh -> shank -> foot per leg
                                              (:func:`sim_twin.urdf.joints` at the measured q)
``/events``          ``foxglove.Log``         every controller mode change and safety event, and
                                              every guard mode change and takeover
``/controller``      JSON                     mode, safety event, timing: state age, inference, period
``/policy``          JSON                     the policy's action and targets (and command, live)
``/robot_description`` JSON ``{"data": URDF}`` the URDF (:func:`sim_twin.urdf.urdf`)
==================== ======================== ==================================================

Joint names are ``sim_twin.robot.JOINT_NAMES`` (``FR_abad`` ...), frame ids the URDF's link names.
Values are the wire's (joint zero offsets of ``run`` already applied to the targets, as sent).
Timestamps: the time the message arrived (live) or its log timestamp (export), in ns.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np
from foxglove.messages import FrameTransforms, JointStates, Log, LogLevel, Timestamp

from eat_deploy.viewer_json import NONFINITE, NONFINITE_SCHEMA
from lcm_types import eat_guard_status_t, eat_run_cmd_t, eat_telemetry_t
from lcm_types.channels import (
    APPLIED_COMMAND,
    COMMAND,
    GUARD_STATUS,
    LEG_DATA,
    RUN_COMMAND,
    STATE_ESTIMATOR,
    TELEMETRY,
    GuardMode,
    SafetyEvent,
)
from lcm_types.channels import GuardReason as Reason
from lcm_types.channels import RunMode as Mode
from lcm_types.fast import decode_leg_control_command, decode_leg_control_data, decode_state_estimator
from sim_twin import robot, urdf
from sim_twin.embodiment import STOCK, Embodiment

WORLD = "world"
JOINT_STATES = "/joint_states"
JOINT_TARGETS = "/joint_targets"
TF = "/tf"
EVENTS = "/events"
CONTROLLER = "/controller"
POLICY = "/policy"
ROBOT_DESCRIPTION = "/robot_description"
#: a frame per this many leg_control_data messages (20 ms at 500 Hz) where no controller step paces it
LEG_MESSAGES_PER_FRAME = 10
#: the LCM channels a scene reads
CHANNELS = (LEG_DATA, STATE_ESTIMATOR, COMMAND, RUN_COMMAND, APPLIED_COMMAND, TELEMETRY, GUARD_STATUS)
#: what run's live view hears on LCM (its own commands and telemetry come through ``Telemetry.taps``)
INCOMING = (LEG_DATA, STATE_ESTIMATOR, GUARD_STATUS)

_NUMBER = {"type": "number"}
_NUMBERS = {"type": "array", "items": _NUMBER}
CONTROLLER_SCHEMA = {
    "title": "eat_deploy.Controller", "type": "object",
    "description": "eat-deploy run's controller per step (eat_telemetry)",
    "properties": {
        "sequence": {"type": "integer"}, "mode": {"type": "integer"}, "mode_name": {"type": "string"},
        "safety_event": {"type": "integer"}, "safety_event_name": {"type": "string"},
        "state_age_ms": _NUMBER, "inference_ms": _NUMBER, "period_ms": _NUMBER, "distance_m": _NUMBER,
        "policy": {"type": "string"}, "embodiment": _NUMBERS, NONFINITE: NONFINITE_SCHEMA,
    },
}
POLICY_SCHEMA = {
    "title": "eat_deploy.Policy", "type": "object",
    "description": "the policy's raw action and the joint targets (robot order), and its command when known",
    "properties": {"action": _NUMBERS, "q_des": _NUMBERS, "command": _NUMBERS, "inference_ms": _NUMBER,
                   NONFINITE: NONFINITE_SCHEMA},
}
ROBOT_DESCRIPTION_SCHEMA = {
    "title": "std_msgs/String", "type": "object", "description": "the robot's URDF",
    "properties": {"data": {"type": "string"}},
}
#: topic -> JSON schema of the JSON topics (the others carry foxglove.messages)
JSON_SCHEMAS = {CONTROLLER: CONTROLLER_SCHEMA, POLICY: POLICY_SCHEMA, ROBOT_DESCRIPTION: ROBOT_DESCRIPTION_SCHEMA}
#: topic -> message class of the Foxglove-schema topics
MESSAGE_TYPES = {JOINT_STATES: JointStates, JOINT_TARGETS: JointStates, TF: FrameTransforms, EVENTS: Log}


def stamp(t_ns: int) -> Timestamp:
    """A Foxglove timestamp (seconds are uint32: a damaged log's time is clamped into range)."""
    sec, nsec = _sec_nsec(t_ns)
    return Timestamp(sec, nsec)


def _sec_nsec(t_ns: int) -> tuple[int, int]:
    t_ns = min(max(int(t_ns), 0), (2**32 - 1) * 1_000_000_000)
    return t_ns // 1_000_000_000, t_ns % 1_000_000_000


# --- protobuf wire format of the two 50 Hz messages, written directly -------------------------------
# foxglove-sdk's message classes cost ~3 us per object built from Python (30 objects per frame); these
# encoders write the same schemas' bytes (tests decode them with the advertised descriptors).
_VEC3 = struct.Struct("<BdBdBd")  # Vector3: double fields 1..3 (tag = field << 3 | 1)
#: a whole rotation field: tag 5 length-delimited, length 36, then the Quaternion's doubles x, y, z, w
_ROTATION = struct.Struct("<BBBdBdBdBd")
_JOINT3 = struct.Struct("<BdBdBd")  # JointState position 2, velocity 3, effort 5
_JOINT1 = struct.Struct("<Bd")  # JointState position only
_SMALL = [bytes((i,)) for i in range(128)]


def _varint(n: int) -> bytes:
    if n < 128:
        return _SMALL[n]
    out = bytearray()
    while n >= 128:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited field (wire type 2)."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _timestamp_field(t_ns: int) -> bytes:
    """Field 1, a google.protobuf.Timestamp (seconds, nanos)."""
    sec, nsec = _sec_nsec(t_ns)
    return _field(1, b"\x08" + _varint(sec) + b"\x10" + _varint(nsec))


def _rotation(x: float, y: float, z: float, w: float) -> bytes:
    return _ROTATION.pack(0x2A, 36, 0x09, x, 0x11, y, 0x19, z, 0x21, w)


_NAMES = [_field(1, name.encode()) for name in robot.JOINT_NAMES]  # JointState.name
#: JointStates.joints (field 2) headers with the name, for a JointState of 3 and of 1 double(s)
_JOINT_HEAD3 = [b"\x12" + _varint(len(n) + _JOINT3.size) + n for n in _NAMES]
_JOINT_HEAD1 = [b"\x12" + _varint(len(n) + _JOINT1.size) + n for n in _NAMES]


def joint_states(t_ns: int, position, velocity=None, effort=None) -> bytes:
    """A ``foxglove.JointStates`` of the 12 joints in robot order, encoded: position, velocity and effort, or
    position alone (``velocity`` and ``effort`` None).

    JointState: name 1, position 2, velocity 3, effort 5 (optional doubles); JointStates: timestamp 1, joints 2.
    """
    pos = np.asarray(position, dtype=np.float64).tolist()
    out = [_timestamp_field(t_ns)]
    if velocity is None and effort is None:
        for head, p in zip(_JOINT_HEAD1, pos, strict=True):
            out += (head, _JOINT1.pack(0x11, p))
    else:
        vel = np.asarray(velocity, dtype=np.float64).tolist()
        eff = np.asarray(effort, dtype=np.float64).tolist()
        for head, p, v, f in zip(_JOINT_HEAD3, pos, vel, eff, strict=True):
            out += (head, _JOINT3.pack(0x11, p, 0x19, v, 0x29, f))
    return b"".join(out)


class Links:
    """The link transforms of :func:`sim_twin.urdf.joints` as ``foxglove.FrameTransforms`` bytes; each link's
    constant part (frame ids, translation) is encoded once (the live view sends 17 transforms at 50 Hz).

    FrameTransform: timestamp 1, parent_frame_id 2, child_frame_id 3, translation 4, rotation 5.
    """

    def __init__(self, table: list[urdf.Joint]) -> None:
        self.table = table
        self._fixed = [_field(2, j.parent.encode()) + _field(3, j.child.encode()) + _field(4, _VEC3.pack(
            0x09, j.origin[0], 0x11, j.origin[1], 0x19, j.origin[2])) for j in table]
        self._trunk = _field(2, WORLD.encode()) + _field(3, urdf.TRUNK.encode())
        self._identity = _rotation(0.0, 0.0, 0.0, 1.0)
        self._rotating = [(j.axis, j.index) if j.axis is not None else None for j in table]

    def transforms(self, t_ns: int, q, p=None, quat_wxyz=None) -> bytes:
        """The body pose (world -> trunk, when the estimate is known) and every link at joint angles ``q``."""
        ts = _timestamp_field(t_ns)
        q = np.asarray(q, dtype=np.float64).tolist()
        out = []
        if p is not None and quat_wxyz is not None:
            w, x, y, z = np.asarray(quat_wxyz, dtype=np.float64).tolist()
            px, py, pz = np.asarray(p, dtype=np.float64).tolist()
            body = ts + self._trunk + _field(4, _VEC3.pack(0x09, px, 0x11, py, 0x19, pz)) + _rotation(x, y, z, w)
            out += (b"\x0a", _varint(len(body)), body)
        n_rot = len(self._identity)
        for fixed, rotating in zip(self._fixed, self._rotating, strict=True):
            if rotating is None:
                rot = self._identity
            else:
                (ax, ay, az), i = rotating
                half = q[i] / 2
                s = math.sin(half)
                rot = _rotation(ax * s, ay * s, az * s, math.cos(half))
            out += (b"\x0a", _varint(len(ts) + len(fixed) + n_rot), ts, fixed, rot)
        return b"".join(out)


def frame_transforms(t_ns: int, table: list[urdf.Joint], q, p=None, quat_wxyz=None) -> bytes:
    """One-off :meth:`Links.transforms` (tests, tools)."""
    return Links(table).transforms(t_ns, q, p, quat_wxyz)


def log(t_ns: int, level, name: str, message: str) -> bytes:
    """An encoded ``foxglove.Log`` (rare: built with foxglove-sdk's class)."""
    return Log(timestamp=stamp(t_ns), level=level, name=name, message=message).encode()


def _label(enum_cls, value: int) -> str:
    try:
        member = enum_cls(value)
    except ValueError:
        return f"code {value}"
    return member.label if hasattr(member, "label") else member.name.lower().replace("_", " ")


@dataclass
class _Latest:
    data: bytes | None = None
    t_ns: int = 0
    channel: str = ""


@dataclass
class Scene:
    """The newest state of the robot from its LCM messages; :meth:`frame` turns it into Foxglove messages."""

    embodiment: Embodiment = STOCK
    #: the policy's command, where the caller knows it (the live run: the controller's)
    command: np.ndarray | None = None
    _leg: _Latest = field(default_factory=_Latest)
    _estimate: _Latest = field(default_factory=_Latest)
    _command: _Latest = field(default_factory=_Latest)
    _telemetry: list[tuple[bytes, int]] = field(default_factory=list)
    _guard: list[tuple[bytes, int]] = field(default_factory=list)
    _legs_since_frame: int = 0
    _leg_is_new: bool = False
    _mode: int | None = None
    _guard_state: tuple[int, int] | None = None
    _last_telemetry_us: int | None = None

    def __post_init__(self) -> None:
        self.table = urdf.joints(self.embodiment)
        self.links = Links(self.table)

    def urdf(self) -> str:
        return urdf.urdf(self.embodiment)

    # --- input: cheap, any thread that owns the scene -------------------------------------------
    def feed(self, channel: str, data: bytes, t_ns: int) -> None:
        if channel == LEG_DATA:
            self._leg.data, self._leg.t_ns = data, t_ns
            self._legs_since_frame += 1
            self._leg_is_new = True
        elif channel == STATE_ESTIMATOR:
            self._estimate.data, self._estimate.t_ns = data, t_ns
        elif channel in (COMMAND, RUN_COMMAND, APPLIED_COMMAND):
            self._command.data, self._command.t_ns, self._command.channel = data, t_ns, channel
        elif channel == TELEMETRY:
            self._telemetry.append((data, t_ns))
        elif channel == GUARD_STATUS:
            self._guard.append((data, t_ns))

    def due(self) -> bool:
        """A frame is due: LEG_MESSAGES_PER_FRAME leg_control_data messages since the last one."""
        return self._legs_since_frame >= LEG_MESSAGES_PER_FRAME

    def discard(self) -> None:
        """Forget the queued events (nobody is watching)."""
        self._telemetry.clear()
        self._guard.clear()
        self._legs_since_frame = 0

    # --- output ---------------------------------------------------------------------------------
    def frame(self) -> list[tuple[str, int, object]]:
        """(topic, t_ns, message) for everything new since the last frame: the encoded protobuf of a
        ``MESSAGE_TYPES`` topic, or the dict of a ``JSON_SCHEMAS`` one."""
        out: list[tuple[str, int, object]] = []
        self._legs_since_frame = 0
        if self._leg.data is not None and self._leg_is_new:
            self._leg_is_new = False
            out += self._joint_frame()
        out += self._events()
        return out

    def _joint_frame(self) -> list[tuple[str, int, object]]:
        try:
            leg = decode_leg_control_data(self._leg.data)
        except ValueError:
            return []
        t = self._leg.t_ns
        out: list[tuple[str, int, object]] = [(JOINT_STATES, t, joint_states(t, leg["q"], leg["qd"], leg["tau_est"]))]
        p = quat = None
        if self._estimate.data is not None:
            try:
                est = decode_state_estimator(self._estimate.data)
                p, quat = est["p"], est["quat"]
            except ValueError:
                pass
        out.append((TF, t, self.links.transforms(t, leg["q"], p, quat)))
        target = self._targets()
        if target is not None:
            out.append((JOINT_TARGETS, self._command.t_ns, target))
        return out

    def _targets(self) -> bytes | None:
        c = self._command
        if c.data is None:
            return None
        try:
            if c.channel == RUN_COMMAND:
                return joint_states(c.t_ns, eat_run_cmd_t.decode(c.data).q_des)
            cmd = decode_leg_control_command(c.data)
        except (ValueError, struct.error):
            return None
        return joint_states(c.t_ns, cmd["q_des"], cmd["qd_des"], cmd["tau_ff"])

    def _events(self) -> list[tuple[str, int, object]]:
        out: list[tuple[str, int, object]] = []
        last = None
        for data, t in self._telemetry:
            try:
                m = eat_telemetry_t.decode(data)
            except (ValueError, struct.error):
                continue
            if m.mode != self._mode:
                level = LogLevel.Warning if m.mode == Mode.DAMPING else LogLevel.Info
                out.append((EVENTS, t, log(t, level, "run", f"mode {_label(Mode, m.mode)}")))
                self._mode = m.mode
            if m.safety_event:
                out.append((EVENTS, t, log(t, LogLevel.Error, "run",
                                           f"safety event: {_label(SafetyEvent, m.safety_event)}")))
            last = (m, t)
        self._telemetry.clear()
        if last is not None:
            out += self._controller(*last)
        for data, t in self._guard:
            try:
                g = eat_guard_status_t.decode(data)
            except (ValueError, struct.error):
                continue
            if (g.mode, g.reason) != self._guard_state:
                self._guard_state = (g.mode, g.reason)
                level = LogLevel.Error if g.reason else LogLevel.Info
                why = f", takeover: {_label(Reason, g.reason)}" if g.reason else ""
                out.append((EVENTS, t, log(t, level, "guard", f"guard {_label(GuardMode, g.mode)}{why}")))
        self._guard.clear()
        return out

    def _controller(self, m: eat_telemetry_t, t: int) -> list[tuple[str, int, object]]:
        period = (m.timestamp_us - self._last_telemetry_us) / 1e3 if self._last_telemetry_us is not None else None
        self._last_telemetry_us = m.timestamp_us
        state = {
            "sequence": m.sequence, "mode": m.mode, "mode_name": _label(Mode, m.mode),
            "safety_event": m.safety_event, "safety_event_name": _label(SafetyEvent, m.safety_event),
            "state_age_ms": m.state_age_ms, "inference_ms": m.inference_ms, "distance_m": m.distance_m,
            "policy": m.policy, "embodiment": list(m.embodiment),
        }
        if period is not None:  # none before the second step
            state["period_ms"] = period
        out: list[tuple[str, int, object]] = [(CONTROLLER, t, state)]
        if m.mode == Mode.POLICY:
            policy = {"action": list(m.action), "q_des": list(m.q_des), "inference_ms": m.inference_ms}
            if self.command is not None:
                policy["command"] = np.asarray(self.command, dtype=np.float64).tolist()
            out.append((POLICY, t, policy))
        return out

    def robot_description(self, t_ns: int) -> tuple[str, int, dict]:
        return ROBOT_DESCRIPTION, t_ns, {"data": self.urdf()}


__all__ = ["CHANNELS", "JSON_SCHEMAS", "MESSAGE_TYPES", "Scene", "frame_transforms", "joint_states"]
