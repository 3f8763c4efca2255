"""Small datasets for tests and dry runs: a scripted trot rolled out in :mod:`sim_twin.env`.

The "expert" is an open-loop sinusoidal trot whose phase rate and amplitude depend on the
embodiment plus a linear feedback on the observation, so that both the history and e carry
information about the action.  Never a substitute for the PPO experts' data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def scripted_actions(obs: np.ndarray, emb: np.ndarray, t: int) -> np.ndarray:
    phase = 2 * np.pi * (1.5 + 2.0 * emb[:, 0:1]) * t * 0.02
    legs = np.array([0, np.pi, np.pi, 0])[None, :]
    amp = 0.5 + emb[:, 1:2]
    a = np.zeros((len(obs), 12), dtype=np.float32)
    a[:, 1::3] = amp * np.sin(phase + legs)
    a[:, 2::3] = -amp * np.cos(phase + legs)
    a -= 0.3 * obs[:, 9:21]
    return a.astype(np.float32)


def make_dataset(path: Path, shapes: str = "0.3,0.2,0.2;0.2,0.3,0.25", trajectories: int = 2, steps: int = 100,
                 seed: int = 0, nthread: int = 1) -> Path:
    """Write a valid expert-dataset file (eat_deploy.data.dataset schema) of scripted rollouts."""
    from eat_deploy.data.dataset import DatasetWriter, Trajectory
    from sim_twin.embodiment import FIELDS, parse_grid
    from sim_twin.env import EnvConfig, LeggedEnv, Randomization
    from sim_twin.policy_io import FORWARD_COMMAND, OBS_DIM, layout_metadata

    grid = parse_grid(shapes)
    cfg = EnvConfig(episode_s=steps * 0.02, obs_noise=0.0, nthread=nthread)
    rand = Randomization.off()
    attrs = {
        "obs_layout": layout_metadata(), "obs_version": layout_metadata()["obs_version"], "dt": cfg.dt,
        "decimation": cfg.decimation, "policy_dt": cfg.policy_dt, "command": FORWARD_COMMAND.tolist(),
        "shapes": [e.to_list() for e in grid], "embodiment_order": list(FIELDS),
        "expert_ids": [f"scripted-{i}" for i in range(len(grid))], "expert_gates": [{} for _ in grid],
        "randomization": {**rand.__dict__, "obs_noise": 0.0}, "env": cfg.to_dict(),
        "trajectory_steps": steps, "trajectories_per_shape": trajectories, "seed": seed, "synthetic": True,
    }
    path = Path(path)
    if path.exists():
        path.unlink()
    writer = DatasetWriter(path, attrs, OBS_DIM, resume=False)
    emb = [grid[i] for i in range(len(grid)) for _ in range(trajectories)]
    env = LeggedEnv(emb, cfg=cfg, rand=rand, seed=seed)
    e = np.stack([x.as_array() for x in emb])
    obs = env.reset()
    n = env.num_envs
    rec = {k: [] for k in ("obs", "act", "rew", "term")}
    alive = np.ones(n, dtype=bool)
    length = np.full(n, steps)
    for t in range(steps):
        a = scripted_actions(obs, e, t)
        rec["obs"].append(obs.copy())
        rec["act"].append(a)
        obs, rew, term, to, _ = env.step(a)
        rec["rew"].append(rew.astype(np.float32))
        rec["term"].append(term & alive)
        ended = alive & term
        length[ended] = t + 1
        alive &= ~term
    arr = {k: np.stack(v, axis=1) for k, v in rec.items()}
    trajs = []
    for i in range(n):
        m = int(length[i])
        to = np.zeros(m, dtype=bool)
        if not arr["term"][i, :m].any():
            to[-1] = True
        trajs.append(Trajectory(arr["obs"][i, :m], arr["act"][i, :m], arr["rew"][i, :m], arr["term"][i, :m], to,
                                np.tile(e[i], (m, 1)), i // trajectories))
    writer.append(trajs)
    writer.close(complete=True)
    return path
