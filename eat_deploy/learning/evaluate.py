"""Batched evaluation of policies over an embodiment grid in :mod:`sim_twin.env` (the paper's Fig. 4).

Per (policy, trial): one :class:`~sim_twin.env.LeggedEnv` holding ``agents`` robots of every cell,
seeded with ``seed + trial`` so that every policy meets the same frictions, masses and initial
states.  Each robot's *first* episode counts (up to ``seconds``, 1000 steps at 50 Hz by default):
its return (the env's legged_gym reward summed over the episode), its forward distance and
whether it fell.  Conditions: ``clean`` is the training distribution of the datasets (legged_gym
domain randomisation and observation noise); ``noisy`` doubles the friction, added-mass and push
amplitudes (the paper's noisy setting).

Statistics: a cell's ``mean`` is over all its episodes (trials x agents), its ``std`` over the
per-trial means (over agents when there is one trial); a policy's ``mean`` is the average over
cells, its ``std`` the spread of that average over trials (over agents when there is one trial).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

RETURN_THRESHOLD = 10.0


def policy_label(spec: str, taken: set[str]) -> str:
    name = Path(spec).name if ("/" in spec or spec.endswith(".json")) else spec
    if name == "config.json":
        name = Path(spec).parent.name
    label, i = name, 2
    while label in taken:
        label, i = f"{name}-{i}", i + 1
    taken.add(label)
    return label


def trained_estimator(spec) -> str:
    """The training env's estimator that gives a policy the velocity source it was trained on."""
    from sim_twin.policy_io import ESTIMATOR_SOURCE

    return {v: k for k, v in ESTIMATOR_SOURCE.items()}.get(spec.velocity_source or "truth", "cheater")


def rollout(policy, shapes, agents: int, *, noisy: bool, seconds: float, seed: int, nthread: int,
            on_step=None, command=None, rand=None, env_overrides: dict | None = None) -> dict[str, np.ndarray]:
    """First-episode return, distance and fall flag of ``agents`` robots per shape: arrays (cells, agents).

    Each step is the controller's, batched (``eat_deploy.control.batched_step``): the observation the
    policy's config asks for, the action check (a robot with a bad action is stopped: it counts as
    fallen), the PD targets clamped into the joint limits.  ``command`` (vx, vy, yaw rate) is held for every
    robot (default: the forward command); a policy without the command block walks at its own fixed one.
    ``rand`` replaces the randomisation ``noisy`` picks and ``env_overrides`` replace :class:`EnvConfig` fields
    (``Randomization.off()``, no observation noise and the controller's tilt trip: the nominal twin that
    ``eat-deploy policy envelope`` measures).  The base velocity a policy observes is the source it was
    trained on (its ``velocity_source``: ground truth for the bundled v1 policies, the own estimate for v3
    ones) unless ``env_overrides["estimator"]`` says otherwise.
    """
    from eat_deploy.control.batched_step import ClampedEnv
    from eat_deploy.control.policy_step import ObsSpec, act_batch
    from sim_twin.env import EnvConfig, Randomization

    emb = [e for e in shapes for _ in range(agents)]
    if rand is None:
        rand = Randomization().noisy() if noisy else Randomization()
    spec = ObsSpec.of(policy)
    cfg = EnvConfig(**{"episode_s": seconds, "obs_noise": 1.0, "nthread": nthread,
                       "estimator": trained_estimator(spec), **(env_overrides or {})})
    env = ClampedEnv(emb, spec, cfg=cfg, rand=rand, seed=seed, command=command)
    n, steps = env.num_envs, env.max_episode_length
    obs = env.reset()
    policy.reset(emb)
    alive = np.ones(n, dtype=bool)
    fell = np.zeros(n, dtype=bool)
    ret = np.zeros(n)
    dist = np.zeros(n)
    x0 = env.qpos[:, 0].copy()
    length = np.zeros(n, dtype=np.int64)
    for k in range(steps):
        act, bad = act_batch(policy.act, obs)
        obs, rew, term, to, info = env.step(act)
        term = term | bad
        ret += rew * alive
        length += alive
        dist = np.where(alive, info["pos"][:, 0] - x0, dist)
        fell |= alive & term
        alive &= ~(term | to)
        if on_step is not None:
            on_step(k + 1, steps)
        if not alive.any():
            break
    shape = (len(shapes), agents)
    return {"return": ret.reshape(shape), "distance": dist.reshape(shape), "fell": fell.reshape(shape),
            "length": length.reshape(shape)}


def evaluate(policies: list[str], grid: str = "paper80", *, trials: int = 3, agents: int = 4, noisy: bool = False,
             seconds: float = 20.0, seed: int = 0, nthread: int = 2, progress: bool = False, log=None,
             embodiment_input: str | None = None, command=None) -> dict:
    """Evaluate each policy (bundled name or checkpoint path) on every cell of ``grid``.

    ``embodiment_input``: ``clamp`` or ``raw`` for every e-conditioned policy instead of what its
    checkpoint says (the clamping ablation).
    """
    from eat_deploy.control.policy_step import ObsSpec
    from eat_deploy.errors import UserError
    from eat_deploy.policy.base import load_policy
    from sim_twin.embodiment import parse_grid

    if trials < 1 or agents < 1:
        raise UserError("--trials and --agents must be >= 1")
    if not policies:
        raise UserError("give at least one --policy")
    shapes = parse_grid(grid)
    taken: set[str] = set()
    loaded = [(policy_label(p, taken), load_policy(p, backend="torch")) for p in policies]  # fail fast; batched
    if command is not None:
        from eat_deploy.control.setup import check_command_fits

        for _, pol in loaded:
            check_command_fits(pol, command)
    if embodiment_input is not None:
        from eat_deploy.policy.sequence import EMBODIMENT_INPUTS

        if embodiment_input not in EMBODIMENT_INPUTS:
            raise UserError(f"--embodiment-input must be one of {EMBODIMENT_INPUTS}, got {embodiment_input!r}")
        for _, pol in loaded:
            if hasattr(pol, "embodiment_input"):
                pol.embodiment_input = embodiment_input
    res: dict = {"grid": grid, "shapes": [e.to_list() for e in shapes], "trials": trials, "agents": agents,
                 "noisy": noisy, "seconds": seconds, "seed": seed, "policies": {},
                 "command": list(command) if command is not None else None}
    prog = task = None
    if progress:
        from rich.progress import Progress

        prog = Progress(transient=True)
        task = prog.add_task("eval", total=len(loaded) * trials)
        prog.start()
    try:
        for label, pol in loaded:
            t0 = time.time()
            runs = []
            for tr in range(trials):
                if prog:
                    prog.update(task, description=f"{label} trial {tr + 1}/{trials}")
                runs.append(rollout(pol, shapes, agents, noisy=noisy, seconds=seconds, seed=seed + tr,
                                    nthread=nthread, command=command))
                if prog:
                    prog.advance(task)
            wall = time.time() - t0
            res["policies"][label] = summarize(runs, shapes, agents)
            res["policies"][label].update(spec=policies[[lb for lb, _ in loaded].index(label)],
                                          kind=pol.config.get("kind"), wall_s=round(wall, 1),
                                          embodiment_input=embodiment_input_of(pol),
                                          velocity=ObsSpec.of(pol).velocity_source)
            if log:
                p = res["policies"][label]
                log(f"{label}: {p['mean']:.2f} ± {p['std']:.2f}, {p['cells_above_10']}/{len(shapes)} cells > 10, "
                    f"fall rate {p['fall_rate']:.2f}, {wall:.0f} s")
    finally:
        if prog:
            prog.stop()
    mark_best(res)
    return res


def embodiment_input_of(pol, override: str | None = None) -> str | None:
    """How the policy sees e: ``clamp``/``raw`` (``override`` if given, else its own), or None when it has
    no trained range or ignores e."""
    if pol.embodiment_range() is None:
        return None
    return override or getattr(pol, "embodiment_input", None)


def summarize(runs: list[dict], shapes, agents: int) -> dict:
    ret = np.stack([r["return"] for r in runs])  # (trials, cells, agents)
    dist = np.stack([r["distance"] for r in runs])
    fell = np.stack([r["fell"] for r in runs])
    trials = ret.shape[0]
    cells = []
    for c, e in enumerate(shapes):
        per_trial = ret[:, c].mean(axis=1)
        std = per_trial.std() if trials > 1 else ret[0, c].std()
        cells.append({"shape": e.to_list(), "mean": round(float(ret[:, c].mean()), 3), "std": round(float(std), 3),
                      "distance_m": round(float(dist[:, c].mean()), 3),
                      "fall_rate": round(float(fell[:, c].mean()), 3)})
    grid_mean_per_trial = ret.mean(axis=(1, 2))
    spread = grid_mean_per_trial.std() if trials > 1 else ret[0].mean(axis=0).std()
    means = np.array([c["mean"] for c in cells])
    return {
        "mean": round(float(ret.mean()), 3), "std": round(float(spread), 3),
        "std_over": "trials" if trials > 1 else "agents",
        "cells_above_10": int((means > RETURN_THRESHOLD).sum()),
        "distance_m": round(float(dist.mean()), 3), "fall_rate": round(float(fell.mean()), 3),
        "per_trial_mean": [round(float(x), 3) for x in grid_mean_per_trial],
        "cells": cells,
    }


def mark_best(res: dict) -> None:
    names = list(res["policies"])
    if not names:
        return
    means = np.array([[c["mean"] for c in res["policies"][n]["cells"]] for n in names])  # (P, cells)
    best = means.argmax(axis=0)
    res["best"] = [{"shape": s, "policy": names[b]} for s, b in zip(res["shapes"], best, strict=True)]
    for i, n in enumerate(names):
        res["policies"][n]["best_cells"] = int((best == i).sum()) if len(names) > 1 else len(res["shapes"])


# --------------------------------------------------------------------------------------------
# heatmap laid out like the paper's figure: rows torso, columns (front, hind) tibia
# --------------------------------------------------------------------------------------------
def grid_layout(shapes: list[list[float]]):
    torsos = sorted({s[0] for s in shapes}, reverse=True)
    cols = sorted({(s[1], s[2]) for s in shapes})
    return torsos, cols


def heatmap(res: dict, out: Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    names = list(res["policies"])
    torsos, cols = grid_layout(res["shapes"])
    best = {tuple(b["shape"]): b["policy"] for b in res.get("best", [])}
    fig_w = max(6.0, 0.55 * len(cols) + 2.0)
    fig, axes = plt.subplots(len(names), 1, figsize=(fig_w, 0.5 * len(torsos) * len(names) + 1.2 * len(names)),
                             squeeze=False)
    vmax = max(max(c["mean"] for c in res["policies"][n]["cells"]) for n in names)
    vmax = max(vmax, RETURN_THRESHOLD)
    for ax, name in zip(axes[:, 0], names, strict=True):
        m = np.full((len(torsos), len(cols)), np.nan)
        for c in res["policies"][name]["cells"]:
            t, f, h = c["shape"]
            m[torsos.index(t), cols.index((f, h))] = c["mean"]
        im = ax.imshow(m, cmap="viridis", vmin=0, vmax=vmax, aspect="auto")
        for i in range(len(torsos)):
            for j in range(len(cols)):
                if np.isfinite(m[i, j]):
                    ax.text(j, i, f"{m[i, j]:.1f}", ha="center", va="center", fontsize=6,
                            color="white" if m[i, j] < 0.6 * vmax else "black")
                    if len(names) > 1 and best.get((torsos[i], *cols[j])) == name:
                        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="yellow", lw=2))
        p = res["policies"][name]
        ax.set_title(f"{name}: {p['mean']:.2f} ± {p['std']:.2f}, {p['cells_above_10']}/{len(res['shapes'])} > 10"
                     + (f", best in {p.get('best_cells', 0)}" if len(names) > 1 else ""), fontsize=9)
        ax.set_yticks(range(len(torsos)), [f"{t:g}" for t in torsos], fontsize=7)
        ax.set_xticks(range(len(cols)), [f"{f:g}\n{h:g}" for f, h in cols], fontsize=6)
        ax.set_ylabel("torso [m]", fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.02, pad=0.01)
    axes[-1, 0].set_xlabel("front tibia / hind tibia [m]", fontsize=8)
    cond = "noisy" if res.get("noisy") else "clean"
    fig.suptitle(title or f"return per embodiment ({res['grid']}, {cond}, {res['trials']} trial(s) x "
                          f"{res['agents']} agents; yellow: best)", fontsize=9)
    return save_figure(fig, out)


def save_figure(fig, out: Path) -> Path:
    """Lay out, write (creating the folder) and close a matplotlib figure: every evaluation plot's last step."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def write_result(res: dict, out_dir: Path, name: str, plot) -> dict:
    """``name``.json and the ``plot(res, path)`` PNG under ``out_dir``; where they went."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{name}.json").write_text(json.dumps(res, indent=1) + "\n")
    return {"json": str(out_dir / f"{name}.json"), "png": str(plot(res))}


def write_outputs(res: dict, out_dir: Path) -> dict:
    return write_result(res, out_dir, "eval", lambda r: heatmap(r, Path(out_dir) / "heatmap.png"))
