"""Expert datasets: each expert rolled out on its own shape, appended to an HDF5 file.

Why one mixed-shape batch: every expert acts on its own slice of one :class:`sim_twin.env.LeggedEnv`,
so the physics of all shapes runs on the same thread pool at full batch width.  Finished
trajectories are appended whole and flushed (:class:`eat_deploy.data.dataset.DatasetWriter`), so an
interrupted collection is resumed by running the same collection again.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from eat_deploy.errors import UserError
from eat_deploy.learning.experts.registry import load_manifest, shape_name

#: machine-sized defaults: 20 x 1000-step trajectories per shape (paper: 1000 x 1000)
DEFAULT_TRAJECTORIES = 20
DEFAULT_ENVS_PER_SHAPE = 10


def load_experts(experts_dir: Path, shapes) -> tuple[list, list[str], dict]:
    """(policies, expert names, manifest records by name) of the registry's expert for each shape."""
    from eat_deploy.policy.base import load_policy

    experts_dir = Path(experts_dir)
    if not (experts_dir / "manifest.json").is_file():
        raise UserError(f"{experts_dir}: no manifest.json (an expert registry written by `eat-deploy experts train`)")
    by_name = {r["name"]: r for r in load_manifest(experts_dir)["experts"]}
    pols, ids = [], []
    for e in shapes:
        name = shape_name(e.to_list())
        if name not in by_name:
            raise UserError(f"no expert for shape {e} ({name}) in {experts_dir}/manifest.json")
        pols.append(load_policy(experts_dir / by_name[name]["checkpoint"]))
        ids.append(name)
    return pols, ids, by_name


def dataset_attrs(shapes, ids: list[str], by_name: dict, cfg, rand, trajectories: int, seed: int) -> dict:
    """The file's metadata: observation layout, timing, command, shapes, experts, randomisation, env."""
    from sim_twin.embodiment import FIELDS
    from sim_twin.policy_io import FORWARD_COMMAND, layout_metadata

    return {
        "obs_layout": layout_metadata(),
        "obs_version": layout_metadata()["obs_version"],
        "dt": cfg.dt, "decimation": cfg.decimation, "policy_dt": cfg.policy_dt,
        "command": FORWARD_COMMAND.tolist(), "shapes": [e.to_list() for e in shapes],
        "embodiment_order": list(FIELDS), "expert_ids": ids,
        "expert_gates": [by_name[i].get("gate", {}) for i in ids],
        "randomization": {**rand.__dict__, "obs_noise": cfg.obs_noise},
        "env": cfg.to_dict(), "trajectory_steps": cfg.max_episode_length,
        "trajectories_per_shape": trajectories, "seed": seed,
        "reward_scales": cfg.reward_scales,
    }


def collect(experts_dir: Path, shapes_spec: str, trajectories: int, out: Path, *, envs_per_shape: int = 0,
            seconds: float = 20.0, seed: int = 0, clean: bool = False, overwrite: bool = False,
            nthread: int = 2, progress=None) -> dict:
    """Collect ``trajectories`` per shape into ``out`` (resumed if it exists); returns a summary.

    ``progress(done, total)`` is called after every appended batch of trajectories.
    """
    from eat_deploy.data.dataset import DatasetWriter
    from sim_twin.embodiment import parse_grid
    from sim_twin.env import EnvConfig, Randomization
    from sim_twin.policy_io import OBS_DIM

    if trajectories < 1:
        raise UserError("--trajectories must be >= 1")
    shapes = parse_grid(shapes_spec)
    pols, ids, by_name = load_experts(experts_dir, shapes)
    rand = Randomization.off() if clean else Randomization()
    cfg = EnvConfig(episode_s=seconds, obs_noise=0.0 if clean else 1.0, nthread=nthread)
    out = Path(out)
    if out.exists() and overwrite:
        out.unlink()
    writer = DatasetWriter(out, dataset_attrs(shapes, ids, by_name, cfg, rand, trajectories, seed), OBS_DIM,
                           resume=True)
    counts = writer.counts(len(shapes))
    need = np.maximum(trajectories - counts, 0)
    per = envs_per_shape or int(min(DEFAULT_ENVS_PER_SHAPE, max(need.max(), 1)))
    t0 = time.time()
    steps_done = 0
    total = trajectories * len(shapes)

    def on_batch(remaining: int) -> None:
        if progress is not None:
            progress(total - remaining, total)

    if need.sum() > 0:
        # resumed runs get a fresh seed so they do not repeat the first episodes
        steps_done = _roll_out(writer, pols, shapes, need, per, cfg, rand, seed + int(counts.sum()), on_batch)
    counts = writer.counts(len(shapes))
    stored = int(writer.h5["observations"].shape[0])
    falls = int(writer.h5["terminals"][...].sum())
    writer.close(complete=bool(np.all(counts >= trajectories)))
    wall = time.time() - t0
    return {"out": str(out), "shapes": len(shapes), "trajectories": counts.tolist(), "stored_steps": stored,
            "fallen_trajectories": falls, "env_steps_this_run": steps_done, "wall_s": round(wall, 1),
            "env_steps_per_s": round(steps_done / max(wall, 1e-9))}


def _roll_out(writer, pols, shapes, need: np.ndarray, per: int, cfg, rand, seed: int, on_batch) -> int:
    """Step every expert on ``per`` envs of its shape until each shape has its ``need`` more trajectories.

    A trajectory is stored whole when its episode ends (fall or time-out); ``on_batch(remaining)``
    after every append.  Returns the env steps taken.
    """
    from eat_deploy.data.dataset import Trajectory
    from sim_twin.env import LeggedEnv

    emb = [shapes[i] for i in range(len(shapes)) for _ in range(per)]
    env = LeggedEnv(emb, cfg=cfg, rand=rand, seed=seed)
    n = env.num_envs
    groups = [slice(i * per, (i + 1) * per) for i in range(len(shapes))]
    sid = np.repeat(np.arange(len(shapes)), per)
    bufs = {k: [[] for _ in range(n)] for k in ("obs", "act", "rew", "term", "to")}
    obs = env.reset()
    actions = np.zeros((n, 12), dtype=np.float32)
    remaining = need.copy()
    steps_done = 0
    while remaining.sum() > 0:
        for g, p in zip(groups, pols, strict=True):
            actions[g] = p.act(obs[g])
        prev = obs
        obs, rew, term, to, info = env.step(actions)
        steps_done += n
        for i in range(n):
            bufs["obs"][i].append(prev[i])
            bufs["act"][i].append(actions[i].copy())
            bufs["rew"][i].append(rew[i])
            bufs["term"][i].append(term[i])
            bufs["to"][i].append(to[i] and not term[i])
        batch = []
        for i in info["done_ids"]:
            s = sid[i]
            if remaining[s] > 0:
                batch.append(Trajectory(
                    np.asarray(bufs["obs"][i], np.float32), np.asarray(bufs["act"][i], np.float32),
                    np.asarray(bufs["rew"][i], np.float32), np.asarray(bufs["term"][i], bool),
                    np.asarray(bufs["to"][i], bool),
                    np.tile(shapes[s].as_array(), (len(bufs["rew"][i]), 1)), int(s)))
                remaining[s] -= 1
            for k in bufs:
                bufs[k][i] = []
        writer.append(batch)
        if batch:
            on_batch(int(remaining.sum()))
    return steps_done
