"""``eat-deploy collect``: roll out each expert on its own shape into an HDF5 dataset.

Why one mixed-shape batch: every expert acts on its own slice of one :class:`LeggedEnv`, so
the physics of all shapes runs on the same thread pool at full batch width.  Finished
trajectories are appended whole and flushed, so an interrupted collection is resumed by
running the same command again.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import typer

from eat_deploy.errors import UserError

#: machine-sized defaults: 20 x 1000-step trajectories per shape (paper: 1000 x 1000)
DEFAULT_TRAJECTORIES = 20
DEFAULT_ENVS_PER_SHAPE = 10


def collect(experts_dir: Path, shapes_spec: str, trajectories: int, out: Path, *, envs_per_shape: int = 0,
            seconds: float = 20.0, seed: int = 0, clean: bool = False, overwrite: bool = False,
            nthread: int = 2, progress=None) -> dict:
    """Collect ``trajectories`` per shape; returns a summary."""
    from eat_deploy.commands.experts import load_manifest, shape_name
    from eat_deploy.data.dataset import DatasetWriter, Trajectory
    from eat_deploy.policy.base import load_policy
    from sim_twin.embodiment import FIELDS, parse_grid
    from sim_twin.env import EnvConfig, LeggedEnv, Randomization
    from sim_twin.policy_io import FORWARD_COMMAND, OBS_DIM, layout_metadata

    if trajectories < 1:
        raise UserError("--trajectories must be >= 1")
    shapes = parse_grid(shapes_spec)
    experts_dir = Path(experts_dir)
    if not (experts_dir / "manifest.json").is_file():
        raise UserError(f"{experts_dir}: no manifest.json (an expert registry written by `eat-deploy experts train`)")
    manifest = load_manifest(experts_dir)
    by_name = {r["name"]: r for r in manifest["experts"]}
    pols, ids = [], []
    for e in shapes:
        name = shape_name(e.to_list())
        if name not in by_name:
            raise UserError(f"no expert for shape {e} ({name}) in {experts_dir}/manifest.json")
        pols.append(load_policy(experts_dir / by_name[name]["checkpoint"]))
        ids.append(name)
    rand = Randomization.off() if clean else Randomization()
    cfg = EnvConfig(episode_s=seconds, obs_noise=0.0 if clean else 1.0, nthread=nthread)
    attrs = {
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
    if out.exists() and overwrite:
        out.unlink()
    writer = DatasetWriter(out, attrs, OBS_DIM, resume=True)
    counts = writer.counts(len(shapes))
    need = np.maximum(trajectories - counts, 0)
    per = envs_per_shape or int(min(DEFAULT_ENVS_PER_SHAPE, max(need.max(), 1)))
    t0 = time.time()
    steps_done = 0
    if need.sum() > 0:
        emb = [shapes[i] for i in range(len(shapes)) for _ in range(per)]
        # resumed runs get a fresh seed so they do not repeat the first episodes
        env = LeggedEnv(emb, cfg=cfg, rand=rand, seed=seed + int(counts.sum()))
        n = env.num_envs
        groups = [slice(i * per, (i + 1) * per) for i in range(len(shapes))]
        sid = np.repeat(np.arange(len(shapes)), per)
        bufs = {k: [[] for _ in range(n)] for k in ("obs", "act", "rew", "term", "to")}
        obs = env.reset()
        actions = np.zeros((n, 12), dtype=np.float32)
        remaining = need.copy()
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
            done = info["done_ids"]
            batch = []
            for i in done:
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
            if batch and progress is not None:
                progress(int(trajectories * len(shapes) - remaining.sum()), trajectories * len(shapes))
    counts = writer.counts(len(shapes))
    stored = int(writer.h5["observations"].shape[0])
    falls = int(writer.h5["terminals"][...].sum())
    writer.close(complete=bool(np.all(counts >= trajectories)))
    wall = time.time() - t0
    return {"out": str(out), "shapes": len(shapes), "trajectories": counts.tolist(), "stored_steps": stored,
            "fallen_trajectories": falls, "env_steps_this_run": steps_done, "wall_s": round(wall, 1),
            "env_steps_per_s": round(steps_done / max(wall, 1e-9))}


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    @app.command("collect")
    def collect_cmd(
        experts: Path = typer.Option(..., "--experts", help="expert registry folder (manifest.json)"),
        shapes: str = typer.Option("paper27", help="paper27, ld8 or 'T,F,H;T,F,H'"),
        trajectories: int = typer.Option(DEFAULT_TRAJECTORIES, help="trajectories per shape (paper: 1000)"),
        out: Path = typer.Option(..., "--out", help="output .h5 (resumed if it exists)"),
        seconds: float = typer.Option(20.0, help="trajectory length [s] (1000 steps at 50 Hz)"),
        envs_per_shape: int = typer.Option(0, help="parallel envs per shape (0: auto)"),
        clean: bool = typer.Option(False, help="no domain randomisation and no observation noise"),
        overwrite: bool = typer.Option(False, help="start the file over instead of resuming"),
        seed: int = typer.Option(0),
    ) -> None:
        """Roll out each expert on its shape and write observations/actions/... to HDF5."""
        from rich.progress import Progress

        with Progress() as prog:
            task = prog.add_task("collecting", total=None)

            def cb(done: int, total: int) -> None:
                prog.update(task, completed=done, total=total)

            res = collect(experts, shapes, trajectories, out, envs_per_shape=envs_per_shape, seconds=seconds,
                          seed=seed, clean=clean, overwrite=overwrite, progress=cb)
        print(json.dumps(res))
