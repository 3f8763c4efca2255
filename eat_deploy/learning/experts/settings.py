"""The experts' PPO settings and step caps, and the rsl-rl train config built from them.

The PPO values are legged_gym's (``LeggedRobotCfgPPO``: 24 steps per env, 5 epochs x 4 mini-batches,
adaptive learning rate at KL 0.01) with a smaller network (128-64-32) for 256 CPU envs.  Reward scales
are the task's (:data:`sim_twin.env.REWARD_SCALES`, task v2 :data:`sim_twin.env.REWARD_SCALES_V2`); a job may
override some of them.  The same PPO settings serve both tasks; the step caps are per task.
"""

from __future__ import annotations

PPO_SETTINGS = {
    "num_envs": 256,
    "num_steps_per_env": 24,
    "num_learning_epochs": 5,
    "num_mini_batches": 4,
    "clip_param": 0.2,
    "gamma": 0.99,
    "lam": 0.95,
    "value_loss_coef": 1.0,
    "entropy_coef": 0.01,
    "learning_rate": 1e-3,
    "max_grad_norm": 1.0,
    "schedule": "adaptive",
    "desired_kl": 0.01,
    "hidden_dims": [128, 64, 32],
    "activation": "elu",
    "init_std": 1.0,
}

#: step cap of the from-scratch root (``experts train --root-max-steps``)
ROOT_MAX_STEPS = 10_000_000
#: step cap of a warm-started child (``experts train --max-steps``)
CHILD_MAX_STEPS = 1_500_000
#: step cap of a job that names none
JOB_MAX_STEPS = 8_000_000
#: the training task of ``experts train`` unless told: v1 (the bundled experts') until the v2 experts exist
DEFAULT_TASK = "v1"
#: step caps per task, (from-scratch root per race seed, warm-started child); v2's from the env's cost estimate
#: (a command-conditioned root from scratch <= 30 M steps, a child <= 2 M)
TASK_MAX_STEPS = {"v1": (ROOT_MAX_STEPS, CHILD_MAX_STEPS), "v2": (30_000_000, 2_000_000),
                  "v3": (30_000_000, 2_000_000)}
#: PPO iterations between screens: the root learns slowly at first, a warm-started child is near the gate
ROOT_SCREEN_EVERY = 10
CHILD_SCREEN_EVERY = 5
#: PPO iterations between two statistics lines of ``train.log``
LOG_EVERY = 5

_ALGORITHM_KEYS = ("num_learning_epochs", "num_mini_batches", "clip_param", "gamma", "lam", "value_loss_coef",
                   "entropy_coef", "learning_rate", "max_grad_norm", "schedule", "desired_kl")


def ppo_settings(overrides: dict | None = None) -> dict:
    """:data:`PPO_SETTINGS` with a job's overrides."""
    return {**PPO_SETTINGS, **(overrides or {})}


def reward_scales(overrides: dict | None = None, task: str = "v1") -> dict:
    """The task's reward scales with a job's overrides."""
    from sim_twin.env import task as env_task

    return {**env_task(task)[0].reward_scales, **(overrides or {})}


def max_steps(task: str) -> tuple[int, int]:
    """(root, child) step caps of ``task``; a task without its own caps gets v1's."""
    return TASK_MAX_STEPS.get(task, TASK_MAX_STEPS["v1"])


def env_config(task: str = "v1", dt: float = 0.005, decimation: int = 4, reward_overrides: dict | None = None):
    """The training env's (EnvConfig, Randomization) of a job: the task's, single-threaded, with its overrides."""
    import dataclasses

    from sim_twin.env import task as env_task

    cfg, rand = env_task(task)
    cfg = dataclasses.replace(cfg, dt=dt, decimation=decimation, nthread=1,
                              reward_scales=reward_scales(reward_overrides, task))
    return cfg, rand


def rsl_cfg(settings: dict = PPO_SETTINGS, privileged: bool = False) -> dict:
    """The train config ``OnPolicyRunner`` / ``PPO.construct_algorithm`` take: PPO, an MLP actor and critic;
    with ``privileged`` the critic also reads the env's ``"privileged"`` group (asymmetric actor-critic)."""
    s = settings
    return {
        "num_steps_per_env": s["num_steps_per_env"],
        "obs_groups": {"actor": ["policy"], "critic": ["policy", "privileged"] if privileged else ["policy"]},
        "multi_gpu": None,
        "check_for_nan": True,
        "algorithm": {"class_name": "PPO", **{k: s[k] for k in _ALGORITHM_KEYS}},
        "actor": {"class_name": "MLPModel", "hidden_dims": s["hidden_dims"], "activation": s["activation"],
                  "obs_normalization": False,
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": s["init_std"]}},
        "critic": {"class_name": "MLPModel", "hidden_dims": s["hidden_dims"], "activation": s["activation"],
                   "obs_normalization": False},
    }
