"""``eat-deploy bench env``: policy steps/s of the PPO training env against raw ``mj_step``.

The env loop is timed first, then its recorded torques are replayed open-loop with
``mujoco.rollout``: "the same physics with plain mj_step and no Python in the loop" (the same
models, initial states and per-substep controls, stepped by C threads only).  ``ratio`` is the
share of raw physics speed the env keeps.
"""

from __future__ import annotations

import time

import numpy as np


def bench_env_numbers(num_envs: int = 256, steps: int = 200, nthread: int = 2, dt: float = 0.005,
                      decimation: int = 4, rounds: int = 3) -> dict:
    """Time the env loop, then replay its recorded torques open-loop with ``mujoco.rollout``.

    The steps are split into ``rounds`` pairs (env, then its replay) and each figure is the median
    over the pairs, so one burst of load from elsewhere on a shared VM spoils a pair, not the result.
    """
    import copy
    import statistics

    import mujoco
    from mujoco import rollout

    from sim_twin.embodiment import PAPER_STOCK
    from sim_twin.env import EnvConfig, LeggedEnv

    cfg = EnvConfig(dt=dt, decimation=decimation, nthread=nthread)
    env = LeggedEnv(PAPER_STOCK, num_envs, cfg=cfg, seed=0)
    for _ in range(10):  # warm-up
        env.step(env.random_actions(0.5))
    env.reset()
    env.push_every = 0
    m = env.models[0]
    kind = mujoco.mjtState.mjSTATE_FULLPHYSICS
    models = [copy.copy(x) for x in env.models]
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    per = max(1, steps // rounds)
    sps, raws = [], []
    d = mujoco.MjData(m)  # to read each env's start state in rollout's format
    with rollout.Rollout(nthread=nthread) as r:
        for _ in range(rounds):
            acts = [env.random_actions(0.5) for _ in range(per)]
            init = np.zeros((num_envs, mujoco.mj_stateSize(m, kind)))
            for i in range(num_envs):
                d.qpos[:], d.qvel[:] = env.qpos[i], env.qvel[i]
                mujoco.mj_getState(m, d, init[i], kind)
            env.ctrl_log = []
            t = time.perf_counter()
            for a in acts:
                env.step(a)
            wall_env = time.perf_counter() - t
            ctrls = np.stack(env.ctrl_log, axis=1)
            env.ctrl_log = None
            r.rollout(models, datas, init, ctrls[:, :8])  # warm the pool and caches
            t = time.perf_counter()
            r.rollout(models, datas, init, ctrls)
            wall_raw = time.perf_counter() - t
            sps.append(num_envs * per / wall_env)
            raws.append(num_envs * per / wall_raw)
    ratios = [a / b for a, b in zip(sps, raws, strict=True)]
    raw = statistics.median(raws)
    return {"steps_per_s": round(statistics.median(sps)), "raw_steps_per_s": round(raw),
            "ratio": round(statistics.median(ratios), 3), "ratio_min": round(min(ratios), 3), "rounds": rounds,
            "num_envs": num_envs, "nthread": nthread, "dt": dt, "decimation": decimation,
            "physics_steps_per_s_raw": round(raw * decimation)}
