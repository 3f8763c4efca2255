"""``eat-deploy experts train|check``: one PPO expert per embodiment, gated on deterministic tests.

Why this shape: a from-scratch expert costs ~2-3 M steps, a warm start from a good neighbour
~0.1-0.5 M (the paper's appendix), so one root expert is trained from scratch and every
other shape is warm-started from the nearest finished expert that passed the gait gate.  The
stopping rule and the parent choice use the gate (distance, falls, per-foot duty, heading
drift on deterministic 20 s episodes), never training statistics, because three-legged and
drifting gaits look like walking in the training returns.

PPO is rsl-rl-lib's (``rsl_rl.algorithms.PPO`` built by ``PPO.construct_algorithm`` over a
:class:`rsl_rl.env.VecEnv` adapter); the loop is OnPolicyRunner's, inlined so the gate can run
between iterations without rsl-rl's log-dir machinery.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
import typer

from eat_deploy.errors import UserError
from eat_deploy.paths import EXPERTS_REGISTRY, EXPERTS_RUNS, check_writable

PACKAGE_DIR = Path(__file__).resolve().parent.parent
#: the bundled registry and stock expert: read-only defaults (training writes EXPERTS_REGISTRY, eat_deploy.paths)
EXPERTS_DIR = PACKAGE_DIR / "policies" / "experts"
SINGLE_DIR = PACKAGE_DIR / "policies" / "ppo-single"
RUNS_DIR = EXPERTS_RUNS


def _relative(path) -> str:
    """A path relative to the working directory when it lies below it (registries stay portable)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
MANIFEST_VERSION = 1

#: the gate (issue 3): fractions of the commanded 0.5 m/s x 20 s, etc.
GATE_DISTANCE_FRACTION = 0.8
GATE_MAX_FALL_RATE = 0.05
GATE_MIN_DUTY = 0.25
GATE_MAX_DRIFT_DEG = 15.0
GATE_EPISODES = 20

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


def shape_name(shape) -> str:
    t, f, h = (float(v) for v in shape)
    return f"t{t:.3f}_f{f:.3f}_h{h:.3f}".replace("0.", "0")


# --------------------------------------------------------------------------------------------
# rsl-rl adapter
# --------------------------------------------------------------------------------------------
def make_vec_env(env):
    """Wrap a :class:`sim_twin.env.LeggedEnv` as an rsl-rl ``VecEnv`` (TensorDict observations)."""
    import torch
    from rsl_rl.env import VecEnv
    from tensordict import TensorDict

    class LeggedVecEnv(VecEnv):
        def __init__(self, inner) -> None:
            self.inner = inner
            self.num_envs = inner.num_envs
            self.num_actions = 12
            self.max_episode_length = inner.max_episode_length
            self.device = "cpu"
            self.cfg = inner.cfg.to_dict()
            self._obs = inner.observe()

        @property
        def episode_length_buf(self):
            return torch.from_numpy(self.inner.episode_length)

        @episode_length_buf.setter
        def episode_length_buf(self, value) -> None:
            self.inner.episode_length[:] = np.asarray(value)

        def _td(self, obs: np.ndarray):
            return TensorDict({"policy": torch.from_numpy(obs)}, batch_size=[self.num_envs])

        def get_observations(self):
            return self._td(self._obs)

        def step(self, actions):
            obs, rew, term, to, info = self.inner.step(actions.numpy())
            self._obs = obs
            dones = torch.from_numpy(term | to)
            extras = {"time_outs": torch.from_numpy(to & ~term).float(), "info": info}
            return self._td(obs), torch.from_numpy(rew.astype(np.float32)), dones, extras

    return LeggedVecEnv(env)


def rsl_cfg(settings: dict = PPO_SETTINGS) -> dict:
    s = settings
    return {
        "num_steps_per_env": s["num_steps_per_env"],
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "multi_gpu": None,
        "check_for_nan": True,
        "algorithm": {
            "class_name": "PPO",
            **{k: s[k] for k in ("num_learning_epochs", "num_mini_batches", "clip_param", "gamma", "lam",
                                 "value_loss_coef", "entropy_coef", "learning_rate", "max_grad_norm",
                                 "schedule", "desired_kl")},
        },
        "actor": {"class_name": "MLPModel", "hidden_dims": s["hidden_dims"], "activation": s["activation"],
                  "obs_normalization": False,
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": s["init_std"]}},
        "critic": {"class_name": "MLPModel", "hidden_dims": s["hidden_dims"], "activation": s["activation"],
                   "obs_normalization": False},
    }


def actor_layers(alg) -> list[tuple[np.ndarray, np.ndarray]]:
    """(W, b) of the actor's Linear layers, in order: the deterministic mean network."""
    import torch

    return [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy())
            for m in alg.actor.mlp if isinstance(m, torch.nn.Linear)]


# --------------------------------------------------------------------------------------------
# the gate
# --------------------------------------------------------------------------------------------
def evaluate(act_fns, shapes, episodes: int = GATE_EPISODES, seconds: float = 20.0, seed: int = 1234,
             dt: float = 0.005, decimation: int = 4, nthread: int = 1, obs_spec=None) -> list[dict]:
    """Deterministic episodes of each (act_fn, shape) pair in ONE mixed-shape batch.

    ``act_fns[i]`` maps (B, obs_dim) observations to (B, 12) actions (``obs_spec``: the layout they
    take, default the experts' 45-D one).  Each step is the controller's, batched: action check (a
    robot with a bad action is stopped: a fall), PD targets clamped (``control.batched_step``).
    No observation noise, no domain randomisation; the seeded legged_gym reset distribution.
    Returns per-pair metrics.
    """
    from eat_deploy.control.batched_step import ClampedEnv
    from eat_deploy.control.policy_step import ObsSpec, act_batch
    from sim_twin.embodiment import Embodiment
    from sim_twin.env import EnvConfig, Randomization, yaw_of

    shapes = [s if isinstance(s, Embodiment) else Embodiment.from_sequence(s) for s in shapes]
    k = len(shapes)
    emb = [shapes[i] for i in range(k) for _ in range(episodes)]
    # standing start: joints randomised as in training, base at rest (a random yaw-rate kick at
    # reset would add heading change the policy cannot see or undo)
    cfg = EnvConfig(dt=dt, decimation=decimation, episode_s=seconds, obs_noise=0.0, nthread=nthread,
                    reset_base_vel=0.0)
    env = ClampedEnv(emb, obs_spec or ObsSpec(), cfg=cfg, rand=Randomization.off(), seed=seed)
    n, steps = env.num_envs, env.max_episode_length
    obs = env.reset()
    alive = np.ones(n, dtype=bool)
    fell = np.zeros(n, dtype=bool)
    dist = np.zeros(n)
    yaw = np.zeros(n)
    ret = np.zeros(n)
    stance = np.zeros((n, 4))
    alive_steps = np.zeros(n)
    yaw0 = yaw_of(env.qpos[:, 3:7])
    groups = [slice(i * episodes, (i + 1) * episodes) for i in range(k)]
    actions = np.zeros((n, 12), dtype=np.float32)
    bad = np.zeros(n, dtype=bool)
    for _ in range(steps):
        for g, fn in zip(groups, act_fns, strict=True):
            actions[g], bad[g] = act_batch(fn, obs[g])
        pos, quat = env.qpos[:, :3].copy(), env.qpos[:, 3:7].copy()
        obs, rew, term, to, info = env.step(actions)
        term = term | bad
        ret += rew * alive
        stance += env.contacts * alive[:, None]
        alive_steps += alive
        now_pos = info.get("pos", pos)
        now_quat = info.get("quat", quat)
        ended = alive & (term | to)
        dist = np.where(alive, now_pos[:, 0], dist)
        yaw = np.where(alive, yaw_of(now_quat), yaw)
        fell |= alive & term
        alive &= ~ended
        if not alive.any():
            break
    drift = np.degrees(np.abs((yaw - yaw0 + np.pi) % (2 * np.pi) - np.pi))
    duty = stance / np.maximum(alive_steps, 1)[:, None]
    target = FORWARD_SPEED() * seconds
    out = []
    for i, g in enumerate(groups):
        m = {
            "shape": shapes[i].to_list(),
            "distance_m": round(float(dist[g].mean()), 3),
            "fall_rate": round(float(fell[g].mean()), 3),
            "return": round(float(ret[g].mean()), 3),
            "duty": [round(float(v), 3) for v in duty[g].mean(axis=0)],
            "heading_drift_deg": round(float(drift[g].mean()), 2),
            "episodes": episodes,
            "seconds": seconds,
        }
        m["pass"] = bool(m["distance_m"] >= GATE_DISTANCE_FRACTION * target
                         and m["fall_rate"] <= GATE_MAX_FALL_RATE
                         and min(m["duty"]) >= GATE_MIN_DUTY
                         and m["heading_drift_deg"] <= GATE_MAX_DRIFT_DEG * seconds / 20.0)
        m["score"] = quality_score(m, target)
        out.append(m)
    return out


def FORWARD_SPEED() -> float:  # noqa: N802 - a constant, read lazily
    from sim_twin.policy_io import FORWARD_COMMAND

    return float(FORWARD_COMMAND[0])


def quality_score(m: dict, target: float) -> float:
    """Gait quality for choosing parents: distance share, minus falls, drift and foot imbalance."""
    return round(min(m["distance_m"] / target, 1.2) - 2 * m["fall_rate"] - m["heading_drift_deg"] / 60
                 - 2 * max(0.0, GATE_MIN_DUTY + 0.1 - min(m["duty"])), 4)


# --------------------------------------------------------------------------------------------
# one expert (runs in a worker process, locally or on Ray)
# --------------------------------------------------------------------------------------------
def train_one(job: dict) -> dict:
    """Train one expert until the gate passes or ``max_steps``; checkpoint and resume as it goes."""
    import torch
    from rsl_rl.algorithms import PPO

    from eat_deploy.policy.expert import export_actor
    from sim_twin.embodiment import Embodiment
    from sim_twin.env import EnvConfig, LeggedEnv, Randomization

    torch.set_num_threads(1)
    t_start = time.time()
    e = Embodiment.from_sequence(job["shape"])
    name = job.get("name") or shape_name(job["shape"])
    run_dir = Path(job["run_dir"]) / (name + job.get("suffix", ""))
    run_dir.mkdir(parents=True, exist_ok=True)
    settings = {**PPO_SETTINGS, **job.get("ppo", {})}
    scales = {**EnvConfig().reward_scales, **job.get("reward_scales", {})}
    cfg = EnvConfig(dt=job.get("dt", 0.005), decimation=job.get("decimation", 4), nthread=1, reward_scales=scales)
    env = LeggedEnv(e, settings["num_envs"], cfg=cfg, rand=Randomization(), seed=job.get("seed", 0))
    rng = np.random.default_rng(job.get("seed", 0))
    env.episode_length[:] = rng.integers(0, env.max_episode_length, env.num_envs)
    venv = make_vec_env(env)
    torch.manual_seed(job.get("seed", 0))
    rcfg = rsl_cfg(settings)
    alg = PPO.construct_algorithm(venv.get_observations(), venv, rcfg, "cpu")
    steps, wall_prev, it = 0, 0.0, 0
    ckpt = run_dir / "ckpt.pt"
    log = open(run_dir / "train.log", "a")  # noqa: SIM115 - closed at the end
    parent = job.get("parent")
    if ckpt.is_file() and job.get("resume", True):
        state = torch.load(ckpt, weights_only=True)
        alg.load(state, None, strict=True)
        steps, wall_prev, it = state["steps"], state["wall_s"], state["iter"]
        print(f"resumed {name} at {steps} steps", file=log, flush=True)
    elif parent:
        state = torch.load(Path(parent) / "ckpt.pt", weights_only=True)
        alg.load(state, {"actor": True, "critic": True}, strict=True)
        print(f"warm start {name} from {parent}", file=log, flush=True)
    max_steps = int(job.get("max_steps", 8_000_000))
    screen_every = int(job.get("screen_every", 10))
    stop_file = job.get("stop_file")
    gate_eps, gate_s = int(job.get("gate_episodes", GATE_EPISODES)), float(job.get("gate_seconds", 20.0))
    best, passed, last_gate = None, False, None
    obs = venv.get_observations()
    alg.train_mode()
    t0 = time.time()

    def save() -> None:
        d = alg.save()
        d.update(steps=steps, wall_s=wall_prev + time.time() - t0, iter=it)
        torch.save(d, run_dir / "ckpt.tmp")
        (run_dir / "ckpt.tmp").replace(ckpt)

    def act_fn(o):
        with torch.inference_mode():
            return alg.actor(TensorDictLike(o)).numpy()

    while steps < max_steps:
        if stop_file and Path(stop_file).exists():
            print("stopped by the scheduler", file=log, flush=True)
            break
        ep_rew = []
        with torch.inference_mode():
            for _ in range(settings["num_steps_per_env"]):
                actions = alg.act(obs)
                obs, rewards, dones, extras = venv.step(actions)
                alg.process_env_step(obs, rewards, dones, {"time_outs": extras["time_outs"]})
                ep = extras["info"].get("episode_length")
                if ep is not None:
                    ep_rew.extend(ep.tolist())
            alg.compute_returns(obs)
        losses = alg.update()
        it += 1
        steps += settings["num_steps_per_env"] * env.num_envs
        if it % 5 == 0:
            rate = steps / max(wall_prev + time.time() - t0, 1e-9)
            print(f"it {it} steps {steps} lr {alg.learning_rate:.2e} ep_len "
                  f"{np.mean(ep_rew) if ep_rew else float('nan'):.0f} std "
                  f"{alg.actor.output_std.mean().item():.3f} v_loss {losses.get('value', losses)} "
                  f"{rate:.0f} steps/s", file=log, flush=True)
        if it % screen_every == 0:
            alg.eval_mode()
            screen = evaluate([act_fn], [e], episodes=8, seconds=6.0, seed=it, dt=cfg.dt,
                              decimation=cfg.decimation)[0]
            print(f"  screen {json.dumps(screen)}", file=log, flush=True)
            if screen_ok(screen):
                gate = evaluate([act_fn], [e], episodes=gate_eps, seconds=gate_s, seed=4321, dt=cfg.dt,
                                decimation=cfg.decimation)[0]
                last_gate = gate
                print(f"  gate {json.dumps(gate)}", file=log, flush=True)
                if best is None or gate["score"] > best[0]["score"]:
                    best = (gate, actor_layers(alg), steps)
                margin = float(job.get("gate_margin", 1.0))
                if gate["pass"] and gate["distance_m"] >= margin * GATE_DISTANCE_FRACTION * FORWARD_SPEED() * gate_s:
                    passed = True
            alg.train_mode()
            save()
            if passed:
                break
            if job.get("progress_file"):
                Path(job["progress_file"]).write_text(json.dumps({"name": name, "steps": steps, "it": it}))
    save()
    wall = wall_prev + time.time() - t0
    if best is None or (passed and best[0] is not last_gate and last_gate["pass"]):
        layers = actor_layers(alg)
        gate = last_gate or evaluate([act_fn], [e], episodes=gate_eps, seconds=gate_s, seed=4321,
                                     dt=cfg.dt, decimation=cfg.decimation)[0]
    else:
        gate, layers = best[0], best[1]
    extra = {
        "training": {"algorithm": "rsl-rl-lib PPO", "ppo": settings, "dt": cfg.dt,
                     "decimation": cfg.decimation,
                     "kp": cfg.kp, "kd": cfg.kd, "steps": steps, "wall_s": round(wall, 1),
                     "parent": parent, "seed": job.get("seed", 0), "env": cfg.to_dict(),
                     "randomization": Randomization().__dict__},
        "gate": gate,
    }
    out_dir = Path(job["out_dir"]) / name
    if not job.get("no_export"):
        export_actor(out_dir, layers, embodiment=e, extra=extra)
    log.close()
    return {"name": name, "shape": e.to_list(), "steps": steps, "wall_s": round(wall, 1), "parent": parent,
            "gate": gate, "pass": bool(gate["pass"]), "run_dir": _relative(run_dir), "stopped": not passed and
            steps < max_steps, "total_s": round(time.time() - t_start, 1)}


def screen_ok(m: dict) -> bool:
    """Relaxed gate for the short screen: only decides whether the full gate is worth running."""
    target = FORWARD_SPEED() * m["seconds"]
    return bool(m["distance_m"] >= 0.6 * target and m["fall_rate"] <= 0.125 and min(m["duty"]) >= GATE_MIN_DUTY
                and m["heading_drift_deg"] <= 2 * GATE_MAX_DRIFT_DEG * m["seconds"] / 20.0)


class TensorDictLike(dict):
    """Minimal mapping for MLPModel.get_latent in inference (avoids TensorDict overhead per call)."""

    def __init__(self, obs: np.ndarray) -> None:
        import torch

        super().__init__(policy=torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)))


# --------------------------------------------------------------------------------------------
# scheduling the grid
# --------------------------------------------------------------------------------------------
def _distance(a, b) -> float:
    """Shape distance in grid steps (torso step 0.1, tibia step 0.05)."""
    return abs(a[0] - b[0]) / 0.1 + abs(a[1] - b[1]) / 0.05 + abs(a[2] - b[2]) / 0.05


def choose_parent(shape, finished: list[dict], exclude: tuple = ()) -> dict | None:
    """Nearest finished expert that passed the gate; ties broken by gait quality."""
    finished = [r for r in finished if r.get("run_dir") not in exclude and r["shape"] != shape] or finished
    ok = [r for r in finished if r["pass"]] or finished
    if not ok:
        return None
    return min(ok, key=lambda r: (round(_distance(shape, r["shape"]), 6), -r["gate"]["score"]))


def load_manifest(out_dir: Path) -> dict:
    path = out_dir / "manifest.json"
    if path.is_file():
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise UserError(f"{path} is not valid JSON ({exc}); delete it to start over") from None
    return {"version": MANIFEST_VERSION, "experts": []}


def write_manifest(out_dir: Path, manifest: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp.replace(out_dir / "manifest.json")


class _LocalPool:
    def __init__(self, workers: int) -> None:
        import concurrent.futures as cf
        import multiprocessing as mp

        self.cf = cf
        self.ex = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))

    def submit(self, job):
        return self.ex.submit(train_one, job)

    def wait(self, futures):
        done, _ = self.cf.wait(futures, return_when=self.cf.FIRST_COMPLETED)
        return [(f, f.result()) for f in done]

    def close(self) -> None:
        self.ex.shutdown(wait=True)


class _RayPool:
    def __init__(self, address: str) -> None:
        import ray

        self.ray = ray
        if not ray.is_initialized():
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        self.remote = ray.remote(num_cpus=1)(train_one)

    def submit(self, job):
        return self.remote.remote(job)

    def wait(self, futures):
        done, _ = self.ray.wait(list(futures), num_returns=1)
        return [(f, self.ray.get(f)) for f in done]

    def close(self) -> None:
        pass


def train_grid(shapes, out_dir: Path = EXPERTS_REGISTRY, run_dir: Path = RUNS_DIR, workers: int = 2,
               resume: bool = False, ray_address: str | None = None, job_overrides: dict | None = None,
               grid_name: str = "custom", status_file: Path | None = None, progress=None,
               single_dir: Path | None = None, retry_failed: bool = False,
               refine: list | None = None, refine_steps: int = 300_000, refine_margin: float = 1.05,
               retry_shapes: list | None = None) -> dict:
    """Train every shape: root from scratch (raced over ``workers`` seeds), the rest warm-started."""
    from sim_twin.embodiment import PAPER_STOCK

    out_dir, run_dir = Path(out_dir), Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    status_file = Path(status_file or run_dir / "status.json")
    manifest = load_manifest(out_dir) if resume else {"version": MANIFEST_VERSION, "experts": []}
    if not resume and any(run_dir.glob("*/ckpt.pt")):
        for p in run_dir.iterdir():
            if p.is_dir():
                shutil.rmtree(p)
    if not (resume and grid_name == "custom" and manifest.get("grid")):  # --shape keeps the registry's grid
        manifest["grid"] = grid_name
    manifest["obs_layout"] = "sim_twin.policy_io v1"
    finished = {r["name"]: r for r in manifest["experts"]}
    retry: dict = {}
    if retry_failed:  # failed experts get one fresh try from another parent
        for r in list(finished.values()):
            if not r["pass"] and r["shape"] in [s.to_list() for s in shapes]:
                retry[r["name"]] = finished.pop(r["name"])
    for e in retry_shapes or []:  # a fresh try from another parent, even for an expert that passed
        name = shape_name(e.to_list())
        if name in finished:
            retry[name] = finished.pop(name)
    refining: dict = {}
    for e in refine or []:  # continue an expert from its own checkpoint until it passes with a margin
        name = shape_name(e.to_list())
        if name not in finished:
            raise UserError(f"--refine {e}: no finished expert {name} in {out_dir}")
        refining[name] = retry[name] = finished.pop(name)
    todo = [s.to_list() for s in shapes if shape_name(s.to_list()) not in finished]
    todo += [r["shape"] for r in refining.values() if r["shape"] not in todo]
    overrides = dict(job_overrides or {})
    base = {"run_dir": str(run_dir), "out_dir": str(out_dir), **overrides}
    pool = _RayPool(ray_address) if ray_address else _LocalPool(workers)
    running: dict = {}  # future -> job
    t0 = time.time() - manifest.get("total_wall_s", 0.0)
    root = PAPER_STOCK.to_list() if PAPER_STOCK.to_list() in todo else (todo[0] if todo else None)

    def status(note: str = "") -> None:
        st = {"updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "finished": len(finished),
              "passed": sum(r["pass"] for r in finished.values()), "total": len(shapes),
              "running": [j["name"] + j.get("suffix", "") for j in running.values()],
              "wall_s": round(time.time() - t0, 1), "note": note,
              "experts": [{k: r[k] for k in ("name", "pass", "steps", "wall_s", "parent")} for r in
                          finished.values()]}
        tmp = status_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(st, indent=2))
        tmp.replace(status_file)
        if progress is not None:
            progress(st)

    def record(res: dict) -> None:
        finished[res["name"]] = res
        manifest["experts"] = sorted(finished.values(), key=lambda r: r["shape"])
        for r in manifest["experts"]:
            r["checkpoint"] = r["name"] + "/"
        manifest["total_wall_s"] = round(time.time() - t0, 1)
        manifest["total_steps"] = int(sum(r.get("steps_both_tries", r["steps"]) for r in finished.values()))
        write_manifest(out_dir, manifest)
        is_stock = res["shape"] == PAPER_STOCK.to_list()
        if single_dir is not None and is_stock and (out_dir / res["name"]).is_dir():
            if single_dir.exists():
                shutil.rmtree(single_dir)
            shutil.copytree(out_dir / res["name"], single_dir)

    try:
        if root is not None and not finished:
            # race: the root from scratch with one seed per worker; first to pass wins
            stop = run_dir / "stop_root"
            stop.unlink(missing_ok=True)
            nseed = max(1, workers if not ray_address else 2)
            for s in range(nseed):
                job = {**base, "shape": root, "name": shape_name(root), "suffix": f"_seed{s}", "seed": s,
                       "stop_file": str(stop), "resume": resume, "max_steps": overrides.get("root_max_steps",
                                                                                           10_000_000)}
                job["no_export"] = True
                running[pool.submit(job)] = job
            status("root race")
            results = []
            while running:
                for f, res in pool.wait(list(running)):
                    job = running.pop(f)
                    results.append((job, res))
                    if res["pass"]:
                        stop.touch()
                    status("root race")
            stop.unlink(missing_ok=True)
            job, res = max(results, key=lambda jr: (jr[1]["pass"], jr[1]["gate"]["score"]))
            # export the winner under the shape's name
            _export_from_run(Path(res["run_dir"]), out_dir / res["name"], res,
                             overrides.get("gate_episodes", GATE_EPISODES), overrides.get("gate_seconds", 20.0))
            res["wall_s"] = round(max(r["wall_s"] for _, r in results), 1)
            res["steps"] = int(sum(r["steps"] for _, r in results))
            res["note"] = f"root: best of {len(results)} seeds raced in parallel; steps summed over seeds"
            record(res)
            todo = [s for s in todo if s != root]
        status("children")
        while todo or running:
            while todo and len(running) < (workers if not ray_address else max(workers, 1)):
                done_list = list(finished.values())
                todo.sort(key=lambda s: min((_distance(s, r["shape"]) for r in done_list), default=0))
                shape = todo.pop(0)
                old = retry.get(shape_name(shape))
                par = choose_parent(shape, done_list, exclude=(old.get("parent"),) if old else ())
                job = {**base, "shape": shape, "name": shape_name(shape), "seed": 0,
                       "resume": resume and not old, "suffix": "_retry" if old else "",
                       "parent": par["run_dir"] if par else None,
                       "max_steps": overrides.get("child_max_steps", 1_500_000),
                       "screen_every": overrides.get("child_screen_every", 5)}
                if shape_name(shape) in refining:
                    r0 = refining[shape_name(shape)]
                    job.update(resume=True, suffix=Path(r0["run_dir"]).name[len(r0["name"]):],
                               parent=r0.get("parent"), gate_margin=refine_margin,
                               max_steps=_ckpt_steps(Path(r0["run_dir"])) + refine_steps)
                if old:  # a retry exports beside the registry; it replaces the first try only if better
                    job["out_dir"] = str(run_dir / "retry_exports")
                running[pool.submit(job)] = job
                status("children")
            for f, res in pool.wait(list(running)):
                running.pop(f)
                old = retry.get(res["name"])
                if old is not None:
                    res["previous_try"] = {k: old[k] for k in ("steps", "wall_s", "parent", "gate")}
                    new_dir = run_dir / "retry_exports" / res["name"]
                    if res["name"] in refining:  # the refined run continued the same run: count new steps
                        res["steps"] = max(res["steps"] - _ckpt_steps_at(old), 0) + old["steps"]
                        res["refined"] = True
                    if not res["pass"] and old["gate"]["score"] >= res["gate"]["score"]:
                        res = {**old, "retried": {k: res[k] for k in ("steps", "wall_s", "parent", "gate")}}
                        shutil.rmtree(new_dir, ignore_errors=True)
                    else:
                        shutil.rmtree(out_dir / res["name"], ignore_errors=True)
                        shutil.move(str(new_dir), str(out_dir / res["name"]))
                    res["steps_both_tries"] = (res["steps"] if res["name"] in refining
                                               else old["steps"] + (res.get("retried") or res)["steps"])
                record(res)
                status("children")
        status("done")
    finally:
        pool.close()
    return manifest


def _ckpt_steps(run: Path) -> int:
    import torch

    return int(torch.load(run / "ckpt.pt", weights_only=True)["steps"]) if (run / "ckpt.pt").is_file() else 0


def _ckpt_steps_at(r: dict) -> int:
    """Steps of a run when its expert was recorded (its checkpoint is saved at the stop)."""
    return int(r.get("run_steps", r["steps"]))


def _export_from_run(run: Path, out: Path, res: dict, episodes: int = GATE_EPISODES,
                     seconds: float = 20.0) -> None:
    """Export a run's checkpoint actor (the root race trains without exporting)."""
    import torch

    from eat_deploy.policy.expert import export_actor
    from sim_twin.embodiment import Embodiment

    state = torch.load(run / "ckpt.pt", weights_only=True)
    sd = state["actor_state_dict"]
    idx = sorted({int(k.split(".")[1]) for k in sd if k.startswith("mlp.") and k.endswith(".weight")})
    layers = [(sd[f"mlp.{i}.weight"].numpy(), sd[f"mlp.{i}.bias"].numpy()) for i in idx]
    e = Embodiment.from_sequence(res["shape"])
    from sim_twin.env import EnvConfig, Randomization

    cfg = EnvConfig()
    extra = {"training": {"algorithm": "rsl-rl-lib PPO", "ppo": PPO_SETTINGS, "steps": res["steps"],
                          "wall_s": res["wall_s"], "parent": res.get("parent"), "dt": cfg.dt,
                          "decimation": cfg.decimation,
                          "kp": cfg.kp, "kd": cfg.kd, "env": cfg.to_dict(),
                          "randomization": Randomization().__dict__},
             "gate": res["gate"]}
    if res.get("gate") and not res["gate"].get("pass"):
        extra["note"] = "did not pass the gate within max_steps"
    export_actor(out, layers, embodiment=e, extra=extra)
    # the checkpoint gate may be from an earlier best; re-check this exported actor
    from eat_deploy.policy.expert import load_expert

    pol = load_expert(out, json.loads((out / "config.json").read_text()))
    res["gate"] = evaluate([pol.act], [e], episodes=episodes, seconds=seconds)[0]
    res["pass"] = res["gate"]["pass"]
    cfg = json.loads((out / "config.json").read_text())
    cfg["gate"] = res["gate"]
    (out / "config.json").write_text(json.dumps(cfg, indent=2) + "\n")


# --------------------------------------------------------------------------------------------
# check
# --------------------------------------------------------------------------------------------
#: seed of the check's episodes: not the training gate's (4321), so the check is an independent test
CHECK_SEED = 2027


def check_experts(experts_dir: Path = EXPERTS_DIR, episodes: int = GATE_EPISODES, nthread: int = 2,
                  seed: int = CHECK_SEED) -> dict:
    from eat_deploy.policy.base import load_policy

    manifest = load_manifest(Path(experts_dir))
    if not manifest["experts"]:
        raise UserError(f"no experts in {experts_dir} (run `eat-deploy experts train` first)")
    pols, shapes = [], []
    for r in manifest["experts"]:
        pols.append(load_policy(Path(experts_dir) / r["checkpoint"]))
        shapes.append(r["shape"])
    res = evaluate([p.act for p in pols], shapes, episodes=episodes, nthread=nthread, seed=seed)
    for m in res:
        m.pop("score", None)
    return {"experts": res, "passed": sum(m["pass"] for m in res), "total": 27 if manifest.get("grid") ==
            "paper27" else len(res)}


def markdown_table(res: dict, manifest: dict) -> str:
    """The per-expert table of docs/experts.md: gate metrics plus training cost."""
    by_shape = {tuple(r["shape"]): r for r in manifest["experts"]}
    rows = ["| shape (T, F, H) | distance m | fall rate | duty FR FL HR HL | heading drift deg | pass | steps | "
            "wall-clock s | parent |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m in res["experts"]:
        r = by_shape.get(tuple(m["shape"]), {})
        parent = Path(r["parent"]).name if r.get("parent") else "scratch"
        rows.append(f"| {tuple(m['shape'])} | {m['distance_m']:.2f} | {m['fall_rate']:.2f} | "
                    f"{' '.join(f'{d:.2f}' for d in m['duty'])} | {m['heading_drift_deg']:.1f} | "
                    f"{'yes' if m['pass'] else 'no'} | {r.get('steps', 0):,} | {r.get('wall_s', 0):.0f} | {parent} |")
    rows.append("")
    rows.append(f"{res['passed']}/{res['total']} pass; total {manifest.get('total_steps', 0):,} steps, "
                f"{manifest.get('total_wall_s', 0) / 60:.1f} min wall-clock for the registry.")
    return "\n".join(rows)


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    experts_app = typer.Typer(help="Per-embodiment PPO experts.", no_args_is_help=True)
    app.add_typer(experts_app, name="experts")

    @experts_app.command("train")
    def train(
        grid: str = typer.Option("paper27", help="paper27, paper80, ld8 or 'T,F,H;T,F,H'"),
        shape: list[str] = typer.Option(None, "--shape", help="train only these shapes T,F,H (repeatable)"),
        workers: int = typer.Option(2, help="parallel single-threaded trainings"),
        resume: bool = typer.Option(False, help="continue from manifest.json and run checkpoints"),
        ray: str = typer.Option(None, "--ray", help="Ray cluster address: run the jobs there"),
        out: Path = typer.Option(EXPERTS_REGISTRY, help="expert registry folder to write (manifest.json and one "
                                 "folder per expert)"),
        runs: Path = typer.Option(RUNS_DIR, help="checkpoints and logs"),
        single_out: Path = typer.Option(None, "--single-out", help="also copy the stock shape's expert here (as "
                                        "the bundled ppo-single policy)"),
        max_steps: int = typer.Option(1_500_000, help="step cap per warm-started expert"),
        root_max_steps: int = typer.Option(10_000_000, help="step cap for the from-scratch root"),
        overwrite: bool = typer.Option(False, help="start over although OUT already holds experts"),
        retry_failed: bool = typer.Option(False, help="with --resume: one more try for experts that failed "
                                          "the gate, from another parent"),
        refine: list[str] = typer.Option(None, "--refine", help="with --resume: continue this finished expert "
                                         "(T,F,H) until it passes with a 5% distance margin (repeatable)"),
        retry: list[str] = typer.Option(None, "--retry", help="with --resume: train this shape (T,F,H) again "
                                        "from another parent; the better of the two is kept (repeatable)"),
    ) -> None:
        """Train one expert per shape (root from scratch, the rest warm-started), gated."""
        from rich.console import Console

        from sim_twin.embodiment import Embodiment, parse_grid

        for path, what in ((out, "expert registry"), (runs, "checkpoints folder"), (single_out, "stock expert")):
            if path is not None:
                check_writable(path, what, folder=True)
        if not resume and not overwrite and load_manifest(out)["experts"]:
            raise UserError(f"{out} already holds {len(load_manifest(out)['experts'])} experts: "
                            "--resume continues, --overwrite starts over")

        shapes = [Embodiment.parse(s) for s in shape] if shape else parse_grid(grid)
        if workers < 1:
            raise UserError("--workers must be >= 1")
        console = Console()

        def progress(st: dict) -> None:
            console.print(f"[{st['updated']}] {st['finished']}/{st['total']} finished, "
                          f"{st['passed']} passed, running {', '.join(st['running']) or '-'} "
                          f"({st['wall_s']:.0f} s) {st['note']}")

        man = train_grid(shapes, out, runs, workers, resume, ray,
                         {"child_max_steps": max_steps, "root_max_steps": root_max_steps},
                         grid_name=grid if not shape else "custom", progress=progress, single_dir=single_out,
                         retry_failed=retry_failed, refine=[Embodiment.parse(r) for r in refine or []],
                         retry_shapes=[Embodiment.parse(r) for r in retry or []])
        npass = sum(r["pass"] for r in man["experts"])
        console.print(f"[bold]{npass}/{len(man['experts'])} experts pass the "
                      f"gate; {man.get('total_wall_s', 0):.0f} s wall-clock[/]")

    @experts_app.command("check")
    def check(
        experts: Path = typer.Option(EXPERTS_DIR, help="expert registry folder"),
        episodes: int = typer.Option(GATE_EPISODES),
        seed: int = typer.Option(CHECK_SEED, help="episode seed (training's stopping gate uses 4321)"),
        as_json: bool = typer.Option(False, "--json"),
        markdown: bool = typer.Option(False, "--markdown", help="print the docs/experts.md table"),
    ) -> None:
        """Quality gate: every expert on its own shape, 20 s deterministic episodes."""
        res = check_experts(experts, episodes, seed=seed)
        if as_json:
            print(json.dumps(res))
            return
        if markdown:
            print(markdown_table(res, load_manifest(Path(experts))))
            return
        from rich.console import Console
        from rich.table import Table

        t = Table(title=f"experts: {res['passed']}/{res['total']} pass")
        for c in ("shape", "distance m", "falls", "duty", "drift deg", "pass"):
            t.add_column(c)
        for m in res["experts"]:
            t.add_row(str(m["shape"]), f"{m['distance_m']:.2f}", f"{m['fall_rate']:.2f}",
                      " ".join(f"{d:.2f}" for d in m["duty"]), f"{m['heading_drift_deg']:.1f}",
                      "yes" if m["pass"] else "[red]no[/]")
        Console().print(t)

    @bench_app.command("env")
    def bench_env(
        num_envs: int = typer.Option(256),
        steps: int = typer.Option(200),
        nthread: int = typer.Option(2),
        as_json: bool = typer.Option(False, "--json"),
    ) -> None:
        """Policy steps/s of the training env (random actions) against raw mj_step on the same physics."""
        res = bench_env_numbers(num_envs, steps, nthread)
        print(json.dumps(res) if as_json else json.dumps(res, indent=2))


def bench_env_numbers(num_envs: int = 256, steps: int = 200, nthread: int = 2, dt: float = 0.005,
                      decimation: int = 4, rounds: int = 3) -> dict:
    """Time the env loop, then replay its recorded torques open-loop with ``mujoco.rollout``.

    The replay is "the same physics with plain mj_step and no Python in the loop": the same
    models, initial states and per-substep controls, stepped by C threads only.  The steps are
    split into ``rounds`` pairs (env, then its replay) and each figure is the median over the
    pairs, so one burst of load from elsewhere on a shared VM spoils a pair, not the result.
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


__all__ = ["check_experts", "evaluate", "train_grid", "train_one", "math"]
