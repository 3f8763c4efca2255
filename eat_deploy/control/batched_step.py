"""The policy step over a batch of simulated robots: :class:`sim_twin.env.LeggedEnv` with the deployed clamp.

Batched evaluation (``eat-deploy eval``) and the expert gate keep the training env's vectorised
form (it builds the observations with the one builder and maps actions with the one action map),
and add what the controller does between the two: the action check
(:func:`eat_deploy.control.policy_step.act_batch`) and the clamp of the PD targets into the joint
limits and the per-step rate limit (:func:`eat_deploy.control.safety.clamp_q_des`).  The clamp
starts each episode from the default pose, the stand the controller hands over from.  ``command``
(vx, vy, yaw rate), one for all robots or one row each, is held fixed for every episode: an evaluation
condition; without it the env's own (the forward command, or sampled ones in training configs).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from eat_deploy.control import safety
from eat_deploy.control.policy_step import ObsSpec
from sim_twin import robot
from sim_twin.embodiment import Embodiment
from sim_twin.env import EnvConfig, LeggedEnv, Randomization


class ClampedEnv(LeggedEnv):
    """A :class:`LeggedEnv` whose PD targets go through the safety clamp, observing what ``spec`` says."""

    def __init__(self, embodiments: list[Embodiment], spec: ObsSpec, cfg: EnvConfig = EnvConfig(),
                 rand: Randomization = Randomization(), seed: int = 0, command: np.ndarray | None = None) -> None:
        cfg = dataclasses.replace(cfg, obs_layout=spec.layout)
        super().__init__(embodiments, cfg=cfg, rand=rand, seed=seed, command=command)
        self.q_des = np.tile(robot.DEFAULT_POSE, (self.num_envs, 1))
        #: policy steps per robot on which the clamp changed a target
        self.clamped_steps = np.zeros(self.num_envs, dtype=np.int64)

    def physics(self, q_des: np.ndarray) -> None:
        first = (self.episode_length == 0)[:, None]  # a fresh episode starts from the stand
        previous = np.where(first, robot.DEFAULT_POSE, self.q_des)
        clamped, _ = safety.clamp_q_des(q_des, previous)
        self.clamped_steps += np.any(clamped != q_des, axis=1)
        self.q_des = clamped
        super().physics(clamped)
