"""The one policy step: observation -> policy -> action check -> PD targets -> clamp.

Every place that runs a policy on a robot, real or simulated, goes through here: the onboard
controller (``eat-deploy run`` / ``demo``), the evolution twin trial (``evolve --twin``),
``replay --check-policy``, the expert gate and the batched evaluation (the last two vectorised
over the batch axis, :mod:`eat_deploy.control.batched_step`).  What a policy takes is read
from its config by :meth:`ObsSpec.from_config` alone, so a command-conditioned policy gets its
command everywhere or nowhere, and a v2 policy never sees a linear velocity anywhere.

The observation builder and the action map are :mod:`sim_twin.policy_io`'s (the training env
uses them too); the action check and the clamp are the safety layer's
(:func:`~eat_deploy.control.safety.check_action`, :func:`~eat_deploy.control.safety.clamp_q_des`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from eat_deploy.control import safety
from eat_deploy.control.safety import Check, SafetyEvent
from eat_deploy.policy.base import PolicyError
from sim_twin import robot
from sim_twin.policy_io import (
    ACT_DIM,
    ACTION_SCALE,
    FORWARD_COMMAND,
    LAYOUTS,
    VELOCITY_SOURCES,
    action_to_q_des,
    build_observation,
    layout_dim,
    layout_named,
    projected_gravity,
    senses_lin_vel,
    takes_command,
)

#: dims of the velocity command block (vx, vy, yaw rate)
COMMAND_DIM = 3
#: the layout of a policy whose config names none (older checkpoints), by its observation dims
_LAYOUT_BY_DIM = {layout_dim(name): name for name in ("v1", "v1+command")}


@dataclass(frozen=True)
class ObsSpec:
    """The observation a policy takes: one of :data:`sim_twin.policy_io.LAYOUTS` (v1, v1+command, v2), and where
    the base velocity it was trained on came from (:data:`sim_twin.policy_io.VELOCITY_SOURCES`; None without one)."""

    layout: str = "v1"
    velocity_source: str | None = "truth"

    def __post_init__(self) -> None:
        if not senses_lin_vel(self.layout):  # a layout without base_lin_vel has no velocity source
            object.__setattr__(self, "velocity_source", None)

    @property
    def obs_dim(self) -> int:
        return layout_dim(self.layout)

    @property
    def takes_command(self) -> bool:
        return takes_command(self.layout)

    @property
    def senses_lin_vel(self) -> bool:
        return senses_lin_vel(self.layout)

    @property
    def command(self) -> np.ndarray | None:
        """The default command the block carries (``FORWARD_COMMAND``), None without the block."""
        return FORWARD_COMMAND if self.takes_command else None

    @classmethod
    def from_config(cls, config: dict | None) -> ObsSpec:
        """THE reader of a policy's observation layout (``config["obs"]``, else its architecture's dims).

        Refuses a layout this project cannot build, and an action scale or default pose other than
        the action map's: such a policy would be fed or obeyed wrongly.
        """
        cfg = config or {}
        obs = cfg.get("obs") or {}
        if obs.get("obs_layout"):
            layout = layout_named(obs["obs_layout"])
            if layout is None:
                raise PolicyError(f"the policy takes observation blocks {[b[0] for b in obs['obs_layout']]}; the "
                                  f"observation builder makes the layouts {', '.join(LAYOUTS)} only")
        else:
            dims = (obs.get("obs_dim"), (cfg.get("architecture") or {}).get("obs_dim"), cfg.get("obs_dim"))
            dim = next((int(d) for d in dims if d is not None), layout_dim("v1"))
            if dim not in _LAYOUT_BY_DIM:
                raise PolicyError(f"the policy takes {dim} observation dims; the observation builder makes 45 "
                                  f"(or 48 with the command block)")
            layout = _LAYOUT_BY_DIM[dim]
        source = obs.get("velocity_source", "truth") if senses_lin_vel(layout) else None
        if source is not None and source not in VELOCITY_SOURCES:
            raise PolicyError(f"the policy was trained on velocity source {source!r}; known: "
                              f"{', '.join(VELOCITY_SOURCES)}")
        for key, ours in (("action_scale", ACTION_SCALE), ("default_pose", robot.DEFAULT_POSE)):
            theirs = obs.get(key)
            if theirs is not None and (np.shape(theirs) != ours.shape or not np.allclose(theirs, ours, atol=1e-6)):
                raise PolicyError(f"the policy was trained with {key} {list(theirs)}; the action map uses "
                                  f"{ours.tolist()}")
        return cls(layout, source)

    @classmethod
    def of(cls, policy) -> ObsSpec:
        """The spec of a policy object (its ``config``)."""
        return cls.from_config(getattr(policy, "config", None))

    def observe(self, v_body, omega_body, quat, q, qd, last_action, command=None) -> np.ndarray:
        """The observation (..., obs_dim) float32 from body-frame rates, orientation (w, x, y, z) and joints;
        ``command`` (vx, vy, yaw rate) fills the command block (default :attr:`command`)."""
        cmd = (self.command if command is None else np.asarray(command, dtype=float)) if self.takes_command else None
        return build_observation(v_body if self.senses_lin_vel else None, omega_body, projected_gravity(quat), q, qd,
                                 last_action, cmd)

    def complete(self, logged: np.ndarray) -> np.ndarray:
        """The policy's observation from the 45 values telemetry logs: itself, or for v1+command the v1 values with
        the default command block appended (telemetry has no room for it)."""
        logged = np.asarray(logged, dtype=np.float32)
        if logged.shape[-1] == self.obs_dim:
            return logged
        z3, z12 = np.zeros(3), np.zeros(12)
        block = build_observation(z3, z3, z3, robot.DEFAULT_POSE, z12, z12, self.command)[45:]
        return np.concatenate([logged, np.broadcast_to(block, (*logged.shape[:-1], COMMAND_DIM))], axis=-1)

    def zeros(self, batch: int = 1) -> np.ndarray:
        return np.zeros((batch, self.obs_dim), dtype=np.float32)


@dataclass
class StepResult:
    """One step's outcome: send ``q_des`` when ``ok``, else ``check`` says why not."""

    obs: np.ndarray
    #: raw action (12,) float32; None when the policy raised
    action: np.ndarray | None
    #: clamped joint targets (12,) [rad]; None unless ok
    q_des: np.ndarray | None
    clamped: bool
    #: wall time of the policy call [s]
    inference_s: float
    check: Check

    @property
    def ok(self) -> bool:
        return self.check.ok


def step(policy, obs: np.ndarray, previous_q_des: np.ndarray | None) -> StepResult:
    """Act on one observation, check the action, map it to PD targets and clamp them.

    ``previous_q_des`` is the last command sent (the rate limit's reference; None: joint limits
    only).  A policy that raises is a bad action too, never an exception: the caller must still
    be able to send damping.
    """
    t0 = time.perf_counter()
    try:
        action = np.asarray(policy.act(obs[None, :]), dtype=np.float32).reshape(-1)
    except Exception as exc:  # noqa: BLE001 - any failure of the policy is a bad action
        problem = Check(SafetyEvent.NON_FINITE, f"policy raised {type(exc).__name__}: {exc}")
        return StepResult(obs, None, None, False, 0.0, problem)
    inference_s = time.perf_counter() - t0
    check = safety.check_action(action)
    if not check.ok:
        return StepResult(obs, action, None, False, inference_s, check)
    q_des, clamped = pd_targets(action, previous_q_des)
    check = safety.check_finite("q_des", q_des)
    if not check.ok:
        return StepResult(obs, action, None, False, inference_s, check)
    return StepResult(obs, action, q_des, clamped, inference_s, check)


# --- the same step over a batch of robots ---------------------------------------------------------------
def valid_actions(actions: np.ndarray) -> np.ndarray:
    """(B,) True where a row of (B, 12) actions passes :func:`safety.check_action` (finite, within the limit)."""
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != ACT_DIM:
        raise PolicyError(f"the policy returned actions of shape {a.shape}, expected (batch, {ACT_DIM})")
    return np.all(np.isfinite(a) & (np.abs(a) <= safety.ACTION_LIMIT), axis=1)


def act_batch(act: Callable[[np.ndarray], np.ndarray], obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Checked actions (B, 12) float32 for observations (B, obs_dim), and the (B,) mask of bad rows.

    A bad row (one the controller would trip on) is zeroed so the simulation stays finite; the
    caller ends that robot's episode, as the robot would be stopped.
    """
    actions = np.asarray(act(obs), dtype=np.float32)
    ok = valid_actions(actions)
    if not ok.all():
        actions = np.where(ok[:, None], actions, np.float32(0.0))
    return actions, ~ok


def pd_targets(actions: np.ndarray, previous_q_des: np.ndarray | None) -> tuple[np.ndarray, bool]:
    """Clamped joint targets for checked actions (..., 12), and whether the clamp changed any."""
    return safety.clamp_q_des(action_to_q_des(np.asarray(actions, dtype=np.float64)), previous_q_des)
