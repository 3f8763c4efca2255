"""``eat-deploy bench env``: policy steps/s of the PPO training env against raw ``mj_step``.

Task v1 (the bundled experts', the reference actuation path): the env loop is timed first, then its
recorded torques are replayed open-loop with ``mujoco.rollout``: "the same physics with plain mj_step
and no Python in the loop" (the same models, initial states and per-substep controls, stepped by C
threads only).  ``ratio`` is the share of raw physics speed the env keeps.

Tasks v2 and v3 (PD in MuJoCo's actuators, :class:`sim_twin.actuation.NativePD`; v3, the campaign's,
with the own velocity estimate every physics step and the transfer randomisation): the env loop is timed,
then the same batch replays the recorded controls from the same start states with one
``Batch.rollout`` call per round (the gains and torque window left as the last tick set them): the
physics alone.  With ``compare_estimator`` the same task with ground truth for the velocity
(``estimator="cheater"``) is timed in the same run: ``estimator_ratio`` is the share of its speed the
own estimate keeps.
"""

from __future__ import annotations

import time

import numpy as np


def bench_env_numbers(num_envs: int = 256, steps: int = 200, nthread: int = 2, dt: float = 0.005,
                      decimation: int = 4, rounds: int = 3, task: str = "v3") -> dict:
    """The bench of ``task`` (module docstring); v1 by the reference path, v2/v3 by :func:`bench_native`."""
    if task != "v1":
        return bench_native(task, num_envs, steps, nthread, rounds)
    return bench_reference(num_envs, steps, nthread, dt, decimation, rounds)


def _time_native(task: str, num_envs: int, steps: int, nthread: int, rounds: int, estimator: str | None = None):
    """(env steps/s per round, raw steps/s per round, cfg) of one native-PD task's env and its replay."""
    import dataclasses

    from sim_twin.embodiment import PAPER_STOCK
    from sim_twin.env import LeggedEnv
    from sim_twin.env import task as env_task

    cfg, rand = env_task(task)
    cfg = dataclasses.replace(cfg, nthread=nthread, **({"estimator": estimator} if estimator else {}))
    env = LeggedEnv(PAPER_STOCK, num_envs, cfg=cfg, rand=rand, seed=0)
    for _ in range(10):  # warm-up
        env.step(env.random_actions(0.5))
    env.push_every = 0
    per = max(1, steps // rounds)
    sps, raws = [], []
    for _ in range(rounds):
        acts = [env.random_actions(0.5) for _ in range(per)]
        qpos, qvel, act = env.qpos.copy(), env.qvel.copy(), env.batch.bind("act").copy()
        env.ctrl_log = []
        t = time.perf_counter()
        for a in acts:
            env.step(a)
        wall_env = time.perf_counter() - t
        ctrls = np.stack(env.ctrl_log, axis=1)  # (N, steps x decimation, 12)
        env.ctrl_log = None
        env.qpos[:], env.qvel[:], env.batch.bind("act")[:] = qpos, qvel, act
        t = time.perf_counter()
        env.batch.rollout(ctrls.shape[1], control=ctrls, record=())
        wall_raw = time.perf_counter() - t
        sps.append(num_envs * per / wall_env)
        raws.append(num_envs * per / wall_raw)
    return sps, raws, cfg


def bench_native(task: str = "v3", num_envs: int = 256, steps: int = 200, nthread: int = 2, rounds: int = 3,
                 compare_estimator: bool = True) -> dict:
    """A native-PD task's env against its own physics replayed alone, and (``compare_estimator``) against the same
    task on ground truth, in one run (module docstring)."""
    import statistics

    sps, raws, cfg = _time_native(task, num_envs, steps, nthread, rounds)
    ratios = [a / b for a, b in zip(sps, raws, strict=True)]
    raw = statistics.median(raws)
    out = {"task": task, "estimator": cfg.estimator, "steps_per_s": round(statistics.median(sps)),
           "raw_steps_per_s": round(raw), "ratio": round(statistics.median(ratios), 3),
           "ratio_min": round(min(ratios), 3), "rounds": rounds, "num_envs": num_envs, "nthread": nthread,
           "dt": cfg.dt, "decimation": cfg.decimation, "physics_steps_per_s_raw": round(raw * cfg.decimation)}
    if compare_estimator and cfg.estimator != "cheater":
        truth, _, _ = _time_native(task, num_envs, steps, nthread, rounds, estimator="cheater")
        out["truth_steps_per_s"] = round(statistics.median(truth))
        out["estimator_ratio"] = round(statistics.median(sps) / statistics.median(truth), 3)
    return out


def bench_reference(num_envs: int = 256, steps: int = 200, nthread: int = 2, dt: float = 0.005,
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
    return {"task": "v1", "steps_per_s": round(statistics.median(sps)), "raw_steps_per_s": round(raw),
            "ratio": round(statistics.median(ratios), 3), "ratio_min": round(min(ratios), 3), "rounds": rounds,
            "num_envs": num_envs, "nthread": nthread, "dt": dt, "decimation": decimation,
            "physics_steps_per_s_raw": round(raw * decimation)}
