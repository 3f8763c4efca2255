"""The gate's evaluation envs: a command task's env at fixed commands, with the deployed clamp.

The gate's walking episodes and ``experts gait`` run on them; they sit below both (:mod:`.gate`,
:mod:`.gait`), so neither imports the other's module for them.
"""

from __future__ import annotations

import numpy as np


def v2_clean_randomization(pushes: bool = True):
    """Clean: nominal friction, no added mass, no actuation or sensor errors; task v2's pushes if ``pushes``."""
    from sim_twin.env import Randomization
    from sim_twin.terrain import FLAT

    v2 = Randomization.v2()
    if not pushes:
        return Randomization.off()
    return Randomization(friction=(FLAT.friction, FLAT.friction), added_mass=(0.0, 0.0),
                         push_interval_s=v2.push_interval_s, push_vel=v2.push_vel)


def v2_env(spec, shapes, command, seconds: float, rand, seed: int, nthread: int = 1, obs_noise: float = 0.0,
           task_name: str = "v2"):
    """A command task's env (v2, v3: its estimator too) with the deployed clamp, at fixed commands (one, or one
    row per robot), standing start."""
    import dataclasses

    from eat_deploy.control.batched_step import ClampedEnv
    from sim_twin.env import task

    cfg, _ = task(task_name)
    cfg = dataclasses.replace(cfg, episode_s=seconds, obs_noise=obs_noise, reset_base_vel=0.0, nthread=nthread)
    return ClampedEnv(list(shapes), spec, cfg=cfg, rand=rand, seed=seed, command=np.asarray(command, dtype=float))


def clean_env(spec, shapes, command, seconds: float, seed: int = 0, pushes: bool = True, nthread: int = 1,
              task_name: str = "v2"):
    """The clean condition's env (``experts gait`` and the gate's walking episodes)."""
    return v2_env(spec, shapes, command, seconds, v2_clean_randomization(pushes), seed, nthread, task_name=task_name)


__all__ = ["clean_env", "v2_clean_randomization", "v2_env"]
