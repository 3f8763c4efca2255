"""Drive the twin with a log's commands and sample its joints where the log has the robot's.

The events (objects with ``timestamp`` [us], ``channel`` and ``data``, e.g. the events of an
LCM log) must hold the commands (``spi_debug_cmd``, ``leg_control_command_lcmt``: the twin and
the stock robot use q_des, kp_joint, kd_joint) and the joint state (``leg_control_data``), with
timestamps in **real time** (a robot log, or a ``--realtime`` twin; a ``--free-run`` or
lock-step twin stamps wall-clock time that is not simulated time).

The log is cut into segments (:func:`segments`); each segment starts the twin from the logged
state at its first ``leg_control_data`` (joint q, qd; with ``base="free"`` also the base pose and
velocity from ``state_estimator``), with the command in force at that instant, then replays the
commands at their logged times (each 2 ms controller tick takes the commands logged up to it,
after the twin's latency, as the robot does) and samples the twin's joints at the logged state
times (:func:`simulate_segment`).  Short segments keep the comparison about the actuation, not
about a slowly diverging floating base.

``base="fixed"``: the robot hangs on a stand, feet clear of the ground: the twin's trunk is held
up, immovable (``Twin(fixed_base=True)``, sim_twin.model).  That is the calibration pose of
``eat-deploy calibrate twin`` (calibration.twin_id, docs/calibration.md); ``eat-deploy replay
--twin`` compares with it (eat_deploy.replay.twin_compare).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from lcm_types.channels import COMMAND, LEG_DATA, STATE_ESTIMATOR
from lcm_types.fast import decode_leg_control_command, decode_leg_control_data, decode_state_estimator

CONTROL_TICK = 0.002
BASES = ("free", "fixed")


class NoTrajectory(Exception):
    """The log lacks commands or joint state to compare."""


@dataclass
class Trajectory:
    t0_us: int
    t_cmd: np.ndarray  # (Nc,) s since t0
    q_des: np.ndarray  # (Nc, 12)
    kp: np.ndarray
    kd: np.ndarray
    t_state: np.ndarray  # (Ns,)
    q: np.ndarray  # (Ns, 12)
    qd: np.ndarray
    t_est: np.ndarray  # (Ne,)
    position: np.ndarray  # (Ne, 3)
    quat: np.ndarray  # (Ne, 4)
    v_world: np.ndarray  # (Ne, 3)
    omega_body: np.ndarray  # (Ne, 3)

    @property
    def duration(self) -> float:
        return float(self.t_state[-1] - self.t_state[0]) if len(self.t_state) else 0.0


def extract(events: Iterable, command_channel: str = COMMAND) -> Trajectory:
    cmds, states, ests = [], [], []
    for e in events:
        try:
            if e.channel == command_channel:
                c = decode_leg_control_command(e.data)
                cmds.append((e.timestamp, c["q_des"], c["kp_joint"], c["kd_joint"]))
            elif e.channel == LEG_DATA:
                s = decode_leg_control_data(e.data)
                states.append((e.timestamp, s["q"], s["qd"]))
            elif e.channel == STATE_ESTIMATOR:
                s = decode_state_estimator(e.data)
                ests.append((e.timestamp, s["p"], s["quat"], s["vWorld"], s["omegaBody"]))
        except ValueError:
            continue  # damaged message: skipped
    if not cmds:
        raise NoTrajectory(f"no commands on {command_channel!r} to drive the twin with")
    if len(states) < 2:
        raise NoTrajectory(f"no joint state on {LEG_DATA!r} to compare with")
    cmds.sort(key=lambda c: c[0])
    states.sort(key=lambda s: s[0])
    ests.sort(key=lambda s: s[0])
    t0 = states[0][0]

    def arr(rows, i, width):
        return np.array([r[i] for r in rows], dtype=np.float64).reshape(len(rows), width)

    return Trajectory(
        t0_us=t0,
        t_cmd=np.array([(c[0] - t0) / 1e6 for c in cmds]),
        q_des=arr(cmds, 1, 12), kp=arr(cmds, 2, 12), kd=arr(cmds, 3, 12),
        t_state=np.array([(s[0] - t0) / 1e6 for s in states]),
        q=arr(states, 1, 12), qd=arr(states, 2, 12),
        t_est=np.array([(s[0] - t0) / 1e6 for s in ests]) if ests else np.zeros(0),
        position=arr(ests, 1, 3), quat=arr(ests, 2, 4), v_world=arr(ests, 3, 3), omega_body=arr(ests, 4, 3),
    )


def make_twin(params: dict | None = None, embodiment=None, base: str = "free"):
    """A twin with ``params`` (keyword arguments of Twin, as load_twin_params returns them),
    free or held on a stand (``base`` ``"fixed"``).  Its ``state_estimator`` is ground truth unless ``params``
    say otherwise: a replay compares joints, and a log it makes can seed a free base from it."""
    from sim_twin.embodiment import STOCK
    from sim_twin.twin import Twin

    if base not in BASES:
        raise ValueError(f"base must be free or fixed, got {base!r}")
    return Twin(embodiment or STOCK, fixed_base=base == "fixed", **{"estimator": "cheater", **dict(params or {})})


def segments(traj: Trajectory, segment_s: float, start_s: float = 0.0, end_s: float | None = None,
             max_segments: int | None = None) -> list[tuple[int, int]]:
    """(first, last) state indices of consecutive windows that start after the first command."""
    t = traj.t_state
    first_ok = np.searchsorted(t, max(traj.t_cmd[0], start_s))
    end = t[-1] if end_s is None else min(end_s, t[-1])
    out = []
    i = int(first_ok)
    while i < len(t) - 1 and t[i] < end - 1e-9:
        j = int(np.searchsorted(t, min(t[i] + segment_s, end) + 1e-9) - 1)
        if j <= i:
            break
        out.append((i, j))
        if max_segments is not None and len(out) >= max_segments:
            break
        i = j
    return out


def _nearest(t_arr: np.ndarray, t: float) -> int:
    i = int(np.searchsorted(t_arr, t))
    if i >= len(t_arr):
        return len(t_arr) - 1
    if i > 0 and abs(t_arr[i - 1] - t) <= abs(t_arr[i] - t):
        return i - 1
    return i


def simulate_segment(twin, traj: Trajectory, i0: int, i1: int, base: str = "free") -> np.ndarray:
    """Twin joint angles at the logged state times t_state[i0..i1] (rows), starting from state i0."""
    from sim_twin.twin import JointCommand

    t_start = traj.t_state[i0]
    qpos = twin.model.key("default").qpos.copy()
    qpos[7:] = traj.q[i0]
    use_base = base == "free" and len(traj.t_est) > 0
    if use_base:
        k = _nearest(traj.t_est, t_start)
        qpos[:3] = traj.position[k]
        quat = traj.quat[k]
        qpos[3:7] = quat / max(np.linalg.norm(quat), 1e-9)
    twin.reset(qpos=qpos)
    twin.data.qvel[6:] = traj.qd[i0]
    if use_base:
        twin.data.qvel[:3] = traj.v_world[k]
        twin.data.qvel[3:6] = traj.omega_body[k]
    latency = twin.latency_s
    # the command in force and those still in the latency pipeline at t_start
    ic = int(np.searchsorted(traj.t_cmd, t_start + 1e-9))  # commands [0, ic) were sent by t_start
    if ic == 0:
        raise NoTrajectory("segment starts before the first command")
    # (a log that starts with a command: that command is taken as already in force)
    active = max(int(np.searchsorted(traj.t_cmd, t_start - latency + 1e-9)) - 1, 0)
    first_pending = active

    def command(j: int):
        return JointCommand.spi_debug(traj.q_des[j], traj.kp[j], traj.kd[j])

    try:
        for j in range(first_pending, ic):
            # due at t_cmd + latency, i.e. (t_cmd - t_start) + latency from the reset
            twin.latency_s = max(0.0, traj.t_cmd[j] - t_start + latency) if j > active else 0.0
            twin.set_command(command(j))
    finally:
        twin.latency_s = latency
    t_end = traj.t_state[i1]
    n_ticks = int(np.ceil((t_end - t_start) / CONTROL_TICK + 1e-9)) + 1
    every = max(1, round(CONTROL_TICK / twin.dt))
    ts = np.arange(n_ticks) * CONTROL_TICK
    qs = np.empty((n_ticks, 12))
    jc = ic
    nc = len(traj.t_cmd)
    for k in range(n_ticks):
        tk = ts[k]
        while jc < nc and traj.t_cmd[jc] - t_start <= tk + 1e-9:
            twin.set_command(command(jc))
            jc += 1
        qs[k] = twin.data.qpos[7:]
        if k < n_ticks - 1:
            twin.step(every)
    t_rel = traj.t_state[i0:i1 + 1] - t_start
    return np.stack([np.interp(t_rel, ts, qs[:, j]) for j in range(12)], axis=1)


def residuals(twin, traj: Trajectory, segs: list[tuple[int, int]], base: str) -> np.ndarray:
    """(n_samples, 12) twin minus logged joint angle over all segments (first sample excluded)."""
    out = []
    for i0, i1 in segs:
        sim = simulate_segment(twin, traj, i0, i1, base)
        out.append(sim[1:] - traj.q[i0 + 1:i1 + 1])
    return np.concatenate(out) if out else np.zeros((0, 12))


def error_report(res: np.ndarray) -> dict:
    from sim_twin import robot

    if len(res) == 0:
        return {"samples": 0}
    rms = np.sqrt(np.mean(res**2, axis=0))
    mx = np.max(np.abs(res), axis=0)
    return {
        "samples": int(len(res)),
        "rms_rad": float(np.sqrt(np.mean(res**2))),
        "max_rad": float(mx.max()),
        "per_joint_rms_rad": [round(float(v), 6) for v in rms],
        "per_joint_max_rad": [round(float(v), 6) for v in mx],
        "joint_names": list(robot.JOINT_NAMES),
    }
