"""rsl-rl's ``VecEnv`` over :class:`sim_twin.env.LeggedEnv`: TensorDict observations, CPU tensors.

Observations are the group ``{"policy": obs}`` (the env's layout of :mod:`sim_twin.policy_io`), read by
actor and critic, and, where the task has a privileged critic (``EnvConfig.privileged``: tasks v2 and v3),
the group ``"privileged"`` (the true body-frame velocity; v3 also the contacts, friction and payload), read by
the critic only: the robot cannot sense it, a value function may.
Time-outs are flagged apart from falls (``extras["time_outs"]``) so PPO
bootstraps them.  The env's per-step info stays in ``extras["info"]``; the lengths of the episodes
that ended are also kept in :attr:`LeggedVecEnv.episode_lengths` for the training log, because
``OnPolicyRunner.learn`` does not hand the extras back.
"""

from __future__ import annotations

import numpy as np
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict


class LeggedVecEnv(VecEnv):
    """A :class:`sim_twin.env.LeggedEnv` as rsl-rl sees it (12 actions, CPU)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.num_envs = inner.num_envs
        self.num_actions = 12
        self.max_episode_length = inner.max_episode_length
        self.device = "cpu"
        self.cfg = inner.cfg.to_dict()
        self.episode_lengths: list[float] = []  #: lengths of the episodes that ended, until cleared
        self.privileged = bool(inner.cfg.privileged)
        self._obs = inner.observe()

    @property
    def episode_length_buf(self):
        return torch.from_numpy(self.inner.episode_length)

    @episode_length_buf.setter
    def episode_length_buf(self, value) -> None:
        self.inner.episode_length[:] = np.asarray(value)

    def _td(self, obs: np.ndarray):
        groups = {"policy": torch.from_numpy(obs)}
        if self.privileged:
            groups["privileged"] = torch.from_numpy(self.inner.privileged())
        return TensorDict(groups, batch_size=[self.num_envs])

    def get_observations(self):
        return self._td(self._obs)

    def step(self, actions):
        obs, rew, term, to, info = self.inner.step(actions.numpy())
        self._obs = obs
        ended = info.get("episode_length")
        if ended is not None:
            self.episode_lengths.extend(ended.tolist())
        dones = torch.from_numpy(term | to)
        extras = {"time_outs": torch.from_numpy(to & ~term).float(), "info": info}
        return self._td(obs), torch.from_numpy(rew.astype(np.float32)), dones, extras


def make_vec_env(env) -> LeggedVecEnv:
    """Wrap a :class:`sim_twin.env.LeggedEnv` as an rsl-rl ``VecEnv``."""
    return LeggedVecEnv(env)
