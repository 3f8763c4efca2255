"""The policy's inputs and outputs: the one observation builder and the one action map.

The training environment, the onboard controller (``eat-deploy run``), evaluation and log
replay all call these functions, so a policy sees bit-for-bit the same numbers in the
twin, in training and on the robot.

Observation (the EAT paper's state, legged_gym flat scales, robot joint order):

====  =========================================  =====  =======
 idx  block                                       dims  scale
====  =========================================  =====  =======
0-2   base linear velocity, body frame            3      2.0
3-5   base angular velocity, body frame           3      0.25
6-8   projected gravity (unit vector, body)       3      1.0
9-20  joint position minus the default pose       12     1.0
21-32 joint velocity                              12     0.05
33-44 previous action (raw)                       12     1.0
====  =========================================  =====  =======

Each block is a named term (:data:`TERMS`: dims, scale, training noise, what the controller reads on the
robot); the base linear velocity's source is the policy's own record (``config["obs"]["velocity_source"]``,
:data:`VELOCITY_SOURCES`), so the same layout serves a policy trained on ground truth and one trained on the
own estimate.

Layouts, by name (``LAYOUTS``; a checkpoint records its layout's blocks in ``config["obs"]``):

* ``v1``: the table above, 45-D.  The paper's state has no velocity command: these policies (the
  bundled ones) are trained for a fixed forward command (``FORWARD_COMMAND``).
* ``v1+command``: v1 with the command block (vx, vy, yaw rate, scales 2, 2, 0.25) appended, 48-D.
* ``v2``: what the robot can sense, 45-D: v1 without the base linear velocity, with the command block
  appended.  The robot's estimator, with the SPI controller's fixed contact phase, trusts every foot as
  a stance foot, so its velocity averages to zero while walking (docs/twin.md); walk-these-ways drops the
  block on its robot for the same reason.  The v2 experts' critic still sees the true velocity
  (:func:`privileged_observation`), the actor never does.

Action a (12, raw network output) -> joint targets q_des = default + scale * a, with
scale 0.25 and the abad joints at half that (rapid-locomotion ``hip_scale_reduction``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_twin import robot

OBS_VERSION = 1


@dataclass(frozen=True)
class ObsTerm:
    """One block of the observation: its name, size and scale, its training noise, and where it comes from."""

    name: str
    dims: int
    scale: float | tuple[float, ...]
    #: legged_gym's noise amplitude in the term's own units (uniform, times the env's noise level)
    noise: float
    #: what the controller reads on the robot
    source: str


#: every observation term, by name (legged_gym flat scales and noise)
TERMS = {t.name: t for t in (
    ObsTerm("base_lin_vel", 3, 2.0, 0.1, "the policy's velocity source (VELOCITY_SOURCES)"),
    ObsTerm("base_ang_vel", 3, 0.25, 0.2, "state_estimator omegaBody (the IMU's gyro)"),
    ObsTerm("projected_gravity", 3, 1.0, 0.05, "state_estimator quat"),
    ObsTerm("joint_pos", 12, 1.0, 0.01, "leg_control_data q minus the default pose"),
    ObsTerm("joint_vel", 12, 0.05, 1.5, "leg_control_data qd"),
    ObsTerm("last_action", 12, 1.0, 0.0, "the policy's previous action"),
    ObsTerm("command", 3, (2.0, 2.0, 0.25), 0.0, "the gamepad's sticks (DesiredStateCommand) or --command"),
)}
#: where ``base_lin_vel`` comes from, as a policy records it (``config["obs"]["velocity_source"]``)
VELOCITY_SOURCES = {
    "truth": "ground truth (simulation only; the bundled v1 policies were trained on it)",
    "robot": "the robot's state_estimator (every foot trusted: about zero while walking)",
    "own": "the contact-aided estimate eat-deploy run computes (sim_twin.own_estimator)",
}
#: the velocity source a training env's estimator gives (sim_twin.env.EnvConfig.estimator)
ESTIMATOR_SOURCE = {"cheater": "truth", "robot": "robot", "own": "own"}
#: the v1 blocks: (name, dims, scale)
OBS_LAYOUT = tuple((t.name, t.dims, t.scale) for t in TERMS.values() if t.name != "command")
OBS_DIM = sum(n for _, n, _ in OBS_LAYOUT)
ACT_DIM = robot.NUM_JOINTS
COMMAND_SCALE = np.array(TERMS["command"].scale)
COMMAND_BLOCK = ("command", 3, COMMAND_SCALE.tolist())
#: the observation layouts by name (module docstring)
LAYOUTS = {
    "v1": OBS_LAYOUT,
    "v1+command": (*OBS_LAYOUT, COMMAND_BLOCK),
    "v2": (*OBS_LAYOUT[1:], COMMAND_BLOCK),
}
#: the fixed forward command the v1 experts are trained for, and the default command [m/s, m/s, rad/s]
FORWARD_COMMAND = np.array([0.5, 0.0, 0.0])
#: the command ranges the v2 experts are trained over, (lo, hi) per axis: vx, vy [m/s], yaw rate [rad/s]
COMMAND_RANGES = ((-0.3, 1.0), (-0.3, 0.3), (-1.0, 1.0))
ACTION_SCALE = np.array([0.125, 0.25, 0.25] * robot.NUM_LEGS)
ACTION_CLIP = 100.0
OBS_CLIP = 100.0
_SCALES = np.concatenate([np.full(n, s) for _, n, s in OBS_LAYOUT]).astype(np.float32)


def noise_scales(layout: str) -> np.ndarray:
    """Each observation value's noise amplitude (term noise x scale) in a layout, float32."""
    return np.concatenate([np.full(TERMS[name].dims, TERMS[name].noise) * np.asarray(TERMS[name].scale)
                           for name, _, _ in LAYOUTS[layout]]).astype(np.float32)


def layout_dim(layout: str) -> int:
    """Observation dims of a named layout."""
    return sum(n for _, n, _ in LAYOUTS[layout])


def senses_lin_vel(layout: str) -> bool:
    """True when the layout holds the base linear velocity (v1 ones)."""
    return LAYOUTS[layout][0][0] == "base_lin_vel"


def takes_command(layout: str) -> bool:
    return LAYOUTS[layout][-1][0] == "command"


def block_slice(layout: str, name: str) -> slice:
    """Where block ``name`` sits in an observation of ``layout``."""
    start = 0
    for block, n, _ in LAYOUTS[layout]:
        if block == name:
            return slice(start, start + n)
        start += n
    raise KeyError(f"layout {layout} has no block {name!r}")


def layout_named(blocks) -> str | None:
    """The name of the layout whose blocks ``[[name, dims, scale], ...]`` are, None if none is."""
    names = [tuple(b[:2]) for b in blocks or []]
    return next((k for k, v in LAYOUTS.items() if [(n, d) for n, d, _ in v] == names), None)


def layout_metadata(layout: str = "v1", velocity_source: str = "truth") -> dict:
    """What a dataset or checkpoint records about its observations (``velocity_source``: VELOCITY_SOURCES; only
    for a layout with ``base_lin_vel``)."""
    if velocity_source not in VELOCITY_SOURCES:
        raise ValueError(f"velocity source must be one of {', '.join(VELOCITY_SOURCES)}, got {velocity_source!r}")
    return {
        "obs_version": OBS_VERSION,
        "layout": layout,
        "velocity_source": velocity_source if senses_lin_vel(layout) else None,
        "obs_layout": [[name, n, s] for name, n, s in LAYOUTS[layout]],
        "obs_dim": layout_dim(layout),
        "act_dim": ACT_DIM,
        "action_scale": ACTION_SCALE.tolist(),
        "default_pose": robot.DEFAULT_POSE.tolist(),
        "joint_order": list(robot.JOINT_NAMES),
        "forward_command": FORWARD_COMMAND.tolist(),
    }


def projected_gravity(quat_wxyz: np.ndarray) -> np.ndarray:
    """Gravity direction (0, 0, -1) in the body frame for unit quaternions (..., 4) w, x, y, z."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # third row of R(q), negated: R^T (0, 0, -1)
    return -np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1)


def build_observation(
    base_lin_vel: np.ndarray | None,
    base_ang_vel: np.ndarray,
    gravity: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    last_action: np.ndarray,
    command: np.ndarray | None = None,
) -> np.ndarray:
    """The policy observation (..., 45) float32 of v1, (..., 48) with a command block (v1+command), or
    without ``base_lin_vel`` (None) and with the command, (..., 45) of v2."""
    raw = np.concatenate([base_ang_vel, gravity, np.asarray(q) - robot.DEFAULT_POSE, qd, last_action], axis=-1)
    if base_lin_vel is None:
        obs = raw.astype(np.float32) * _SCALES[3:]
    else:
        obs = np.concatenate([base_lin_vel, raw], axis=-1).astype(np.float32) * _SCALES
    if command is not None:
        cmd = np.broadcast_to(np.asarray(command) * COMMAND_SCALE, (*obs.shape[:-1], 3)).astype(np.float32)
        obs = np.concatenate([obs, cmd], axis=-1)
    return np.clip(obs, -OBS_CLIP, OBS_CLIP)


def privileged_observation(base_lin_vel: np.ndarray) -> np.ndarray:
    """What a v2 critic sees beyond the actor's observation: the true body-frame linear velocity, v1-scaled."""
    return (np.asarray(base_lin_vel) * _SCALES[:3]).astype(np.float32)


def action_to_q_des(action: np.ndarray) -> np.ndarray:
    """Joint position targets (..., 12) for a raw policy action (..., 12)."""
    return robot.DEFAULT_POSE + ACTION_SCALE * np.clip(action, -ACTION_CLIP, ACTION_CLIP)


def q_des_to_action(q_des: np.ndarray) -> np.ndarray:
    """Inverse of :func:`action_to_q_des` (within the clip), for log analysis."""
    return (np.asarray(q_des) - robot.DEFAULT_POSE) / ACTION_SCALE
