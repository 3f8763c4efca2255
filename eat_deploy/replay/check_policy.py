"""Re-run the logged policy on the logged observations and diff against the logged commands.

The controller (``eat-deploy run``) writes, per policy step, the command (on ``eat_run_cmd`` to the
guard, or with ``--no-guard`` on ``spi_debug_cmd``) and then one ``eat_telemetry_t`` carrying the
observation it built with the one shared builder (``sim_twin.policy_io.build_observation``), the raw
action and the q_des it sent, the embodiment and the policy name.  This module pairs each policy-mode
telemetry message with the command sent just before it, feeds the observations *in order* to a fresh
copy of the policy (``policy.reset([embodiment])`` at the start of every policy episode, so sequence
models get their history) through the controller's own step (``eat_deploy.control.policy_step.step``:
action check, ``action_to_q_des``, then ``safety.clamp_q_des`` against the previous command) and
compares with the logged command's q_des, joint by joint.  The telemetry carries the 45-D
observation; a policy whose config asks for the command block gets it appended, as the controller
gave it.

Differences come from float32 on the wire (~1e-7 rad) unless the policy, the action map or the
clamp changed, or the policy is not deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eat_deploy.replay.reader import Event
from lcm_types import eat_run_cmd_t, eat_telemetry_t
from lcm_types.channels import COMMAND, RUN_COMMAND, TELEMETRY, RunMode
from lcm_types.fast import decode_leg_control_command

DEFAULT_TOLERANCE = 1e-4


class NothingToCompare(Exception):
    """The log has no policy-mode telemetry paired with a command."""


@dataclass
class PolicyStep:
    observation: np.ndarray  # (45,) float32
    action: np.ndarray  # (12,) logged raw action
    command_q_des: np.ndarray  # (12,) q_des of run's logged command
    previous_q_des: np.ndarray | None  # q_des of the command before it (the clamp's reference)
    embodiment: list[float]
    policy: str
    sequence: int
    new_episode: bool
    timestamp: int


def command_channel_of(events: list[Event]) -> str:
    """``eat_run_cmd`` when ``run`` talked to a guard (its spi_debug_cmd then holds the guard's copies)."""
    return RUN_COMMAND if any(e.channel == RUN_COMMAND for e in events) else COMMAND


def _command_q_des(channel: str, data: bytes) -> np.ndarray:
    if channel == RUN_COMMAND:
        try:
            return np.asarray(eat_run_cmd_t.decode(data).q_des, dtype=np.float64)
        except Exception as exc:  # noqa: BLE001 - any decoder failure is a damaged message
            raise ValueError(str(exc)) from None
    return decode_leg_control_command(data)["q_des"].astype(np.float64)


def extract_steps(events: list[Event], command_channel: str | None = None,
                  telemetry_channel: str = TELEMETRY) -> tuple[list[PolicyStep], dict]:
    """Policy steps in log order, and counts of what could not be used."""
    command_channel = command_channel or command_channel_of(events)
    steps: list[PolicyStep] = []
    stats = {"telemetry": 0, "commands": 0, "undecodable": 0, "unpaired_telemetry": 0, "sequence_gaps": 0}
    last_cmd = prev_cmd = None
    fresh_cmd = False
    prev_mode = None
    prev_seq = None
    for e in events:
        if e.channel == command_channel:
            try:
                q_des = _command_q_des(command_channel, e.data)
            except ValueError:
                stats["undecodable"] += 1
                continue
            stats["commands"] += 1
            prev_cmd, last_cmd, fresh_cmd = last_cmd, q_des, True
        elif e.channel == telemetry_channel:
            try:
                m = eat_telemetry_t.decode(e.data)
            except Exception:  # noqa: BLE001 - any decoder failure is a damaged message
                stats["undecodable"] += 1
                continue
            stats["telemetry"] += 1
            if m.mode == RunMode.POLICY:
                new_episode = prev_mode != RunMode.POLICY
                if not new_episode and prev_seq is not None and m.sequence != prev_seq + 1:
                    stats["sequence_gaps"] += 1
                if fresh_cmd and last_cmd is not None:
                    steps.append(PolicyStep(
                        observation=np.asarray(m.observation, dtype=np.float32),
                        action=np.asarray(m.action, dtype=np.float64),
                        command_q_des=last_cmd,
                        previous_q_des=prev_cmd,
                        embodiment=[float(v) for v in m.embodiment],
                        policy=m.policy,
                        sequence=int(m.sequence),
                        new_episode=new_episode or not steps,
                        timestamp=e.timestamp,
                    ))
                else:
                    stats["unpaired_telemetry"] += 1
            prev_mode, prev_seq = m.mode, int(m.sequence)
            fresh_cmd = False
    return steps, stats


def check_policy(events: list[Event], policy=None, tolerance: float = DEFAULT_TOLERANCE) -> dict:
    """Re-run and diff; ``policy`` overrides the name in the telemetry (an object or a name/path)."""
    from eat_deploy.control.policy_step import ObsSpec, step
    from eat_deploy.policy.base import PolicyError, load_policy
    from sim_twin.embodiment import Embodiment

    steps, stats = extract_steps(events)
    if not steps:
        raise NothingToCompare(
            f"no policy steps to compare: {stats['telemetry']} telemetry messages on {TELEMETRY!r} "
            f"(none in policy mode paired with a command), {stats['commands']} commands on "
            f"{command_channel_of(events)!r}")
    names = sorted({s.policy for s in steps})
    if policy is None:
        if len(names) > 1:
            raise NothingToCompare(f"the log holds several policies ({', '.join(names)}); pass --policy")
        policy = names[0]
    pol = load_policy(policy) if isinstance(policy, str) else policy
    try:
        obs_spec = ObsSpec.of(pol)
    except PolicyError as exc:
        raise NothingToCompare(f"policy {getattr(pol, 'name', policy)!r}: {exc}") from None
    diffs = np.zeros((len(steps), 12))
    action_diffs = np.zeros((len(steps), 12))
    episodes = bad_actions = 0
    for i, s in enumerate(steps):
        if s.new_episode:
            pol.reset([Embodiment.from_sequence(s.embodiment)])
            episodes += 1
        r = step(pol, obs_spec.complete(s.observation), s.previous_q_des)
        if not r.ok:  # the controller would have tripped instead of sending this command
            bad_actions += 1
            diffs[i] = action_diffs[i] = np.inf
            continue
        diffs[i] = np.abs(r.q_des - s.command_q_des)
        action_diffs[i] = np.abs(r.action.astype(np.float64) - s.action)
    max_diff = float(np.nanmax(diffs)) if np.all(np.isfinite(diffs)) else float("inf")
    worst = int(np.argmax(diffs.max(axis=1)))
    return {
        "policy": getattr(pol, "name", str(policy)),
        "logged_policy": names[0] if len(names) == 1 else names,
        "commands_compared": len(steps),
        "episodes": episodes,
        "max_abs_diff": max_diff,
        "mean_abs_diff": float(diffs.mean()),
        "per_joint_max": diffs.max(axis=0).tolist(),
        "per_joint_mean": diffs.mean(axis=0).tolist(),
        "action_max_abs_diff": float(action_diffs.max()),
        "worst_step_sequence": steps[worst].sequence,
        "bad_actions": bad_actions,
        "tolerance": tolerance,
        "passed": bool(max_diff <= tolerance),
        **{k: v for k, v in stats.items() if k != "telemetry"},
    }
