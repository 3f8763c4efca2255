"""One expert (``train_one``): rsl-rl's ``OnPolicyRunner`` trains, the gait gate decides when to stop.

The runner owns the rollout/update loop: each ``OnPolicyRunner.learn(1)`` call is one PPO iteration
(24 steps of every env, then 5 epochs of updates).  Between iterations this module checks the
scheduler's stop file (the root race), writes ``train.log``, and every ``screen_every`` iterations
runs the screen and, when it passes, the full gate (:mod:`.gate`) on the deterministic actor; the
job stops when the gate passes or at ``max_steps``.  The runner is built without a log dir, so
rsl-rl's logger writes nothing (no TensorBoard files, git diffs or pickled ``model_N.pt``); the
checkpoint is this module's ``ckpt.pt`` (PPO's state dicts with the step count and wall-clock,
read back with ``torch.load(weights_only=True)``), written at every screen, so a job resumes where
it stopped.  Driving the runner one iteration at a time trains bit for bit as the same loop
written out by hand (same seed, same weights).  ``train.log`` has no PPO losses: ``learn`` hands
them only to rsl-rl's log writer, which is off.

A job is a plain dict (it crosses process and Ray boundaries): ``shape``, ``run_dir``, ``out_dir``
and optionally ``name``, ``suffix``, ``seed``, ``parent`` (a run folder to warm-start from), ``init_policy``
(an exported expert whose actor starts a job that has no parent),
``resume``, ``max_steps``, ``screen_every``, ``gate_episodes``, ``gate_seconds``, ``gate_margin``,
``stop_file``, ``no_export``, ``progress_file``, ``ppo`` and ``reward_scales`` (overrides), ``task`` (the
env task, ``"v1"`` or ``"v2"``: its env config, randomisation and gate) and ``max_wall_s`` (stop after this
many seconds of this call's wall-clock, checkpointed and exported as at the step cap).
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

import numpy as np
import torch
from rsl_rl.runners import OnPolicyRunner

from eat_deploy.learning.experts import gate as gates
from eat_deploy.learning.experts.registry import obs_record, relative, shape_name, training_record
from eat_deploy.learning.experts.settings import (
    JOB_MAX_STEPS,
    LOG_EVERY,
    ROOT_SCREEN_EVERY,
    env_config,
    ppo_settings,
    rsl_cfg,
)
from eat_deploy.learning.experts.vec_env import make_vec_env

#: a root started from an exported actor (``init_policy``): its action std, and how many PPO iterations the fresh
#: critic trains alone first (at std 1 beside an untrained critic, expert-v2-trial's stand drift rose from 0.01
#: to 0.3 m/s within 0.3 M steps)
INIT_POLICY_STD = 0.35
CRITIC_WARMUP_ITERS = 20


class TensorDictLike(dict):
    """Minimal mapping for MLPModel.get_latent in inference (avoids TensorDict overhead per call)."""

    def __init__(self, obs: np.ndarray) -> None:
        super().__init__(policy=torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)))


def actor_layers(alg) -> list[tuple[np.ndarray, np.ndarray]]:
    """(W, b) of the actor's Linear layers, in order: the deterministic mean network."""
    return [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy())
            for m in alg.actor.mlp if isinstance(m, torch.nn.Linear)]


def train_one(job: dict) -> dict:
    """Train one expert until the gate passes or ``max_steps``; checkpoint and resume as it goes.

    Everything the job prints (rsl-rl prints its models) goes to its ``train.log``, never to the
    caller's stdout.
    """
    torch.set_num_threads(1)
    name = job.get("name") or shape_name(job["shape"])
    run_dir = Path(job["run_dir"]) / (name + job.get("suffix", ""))
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "train.log", "a") as log, contextlib.redirect_stdout(log):
        return _Job(job, name, run_dir, log).run()


class _Job:
    """The state of one training job: the runner, the step count, the best gate so far."""

    def __init__(self, job: dict, name: str, run_dir: Path, log) -> None:
        from sim_twin.embodiment import Embodiment
        from sim_twin.env import LeggedEnv

        self.t_start = time.time()
        self.job, self.name, self.run_dir, self.log = job, name, run_dir, log
        self.ckpt = run_dir / "ckpt.pt"
        self.e = Embodiment.from_sequence(job["shape"])
        self.seed = job.get("seed", 0)
        self.settings = ppo_settings(job.get("ppo"))
        self.task = job.get("task", "v1")
        self.cfg, self.rand = env_config(self.task, job.get("dt", 0.005), job.get("decimation", 4),
                                         job.get("reward_scales"))
        env = LeggedEnv(self.e, self.settings["num_envs"], cfg=self.cfg, rand=self.rand, seed=self.seed)
        rng = np.random.default_rng(self.seed)
        env.episode_length[:] = rng.integers(0, env.max_episode_length, env.num_envs)
        self.venv = make_vec_env(env)
        torch.manual_seed(self.seed)
        self.runner = OnPolicyRunner(self.venv, rsl_cfg(self.settings, self.venv.privileged), log_dir=None,
                                     device="cpu")
        self.alg = self.runner.alg
        self.steps, self.wall_prev, self.it = 0, 0.0, 0
        self.critic_warmup = 0  # PPO iterations that train the critic alone (a warm start from an exported actor)
        self.gate_episodes = int(job.get("gate_episodes", gates.GATE_EPISODES))
        self.gate_seconds = float(job.get("gate_seconds", gates.GATE_SECONDS))

    def say(self, line: str) -> None:
        print(line, file=self.log, flush=True)

    def start(self) -> None:
        """Resume from this run's checkpoint, or warm-start actor and critic from the parent's."""
        parent = self.job.get("parent")
        if self.ckpt.is_file() and self.job.get("resume", True):
            state = torch.load(self.ckpt, weights_only=True)
            self.alg.load(state, None, strict=True)
            self.steps, self.wall_prev, self.it = state["steps"], state["wall_s"], state["iter"]
            self.say(f"resumed {self.name} at {self.steps} steps")
        elif parent:
            state = torch.load(Path(parent) / "ckpt.pt", weights_only=True)
            self.alg.load(state, {"actor": True, "critic": True}, strict=True)
            self.say(f"warm start {self.name} from {parent}")
        elif self.job.get("init_policy"):
            self.load_actor(self.job["init_policy"])
        self.t0 = time.time()

    def load_actor(self, policy: str) -> None:
        """Warm-start the actor alone from an exported expert (a bundled name or folder) of the same layout; the
        critic starts fresh (its privileged inputs may differ)."""
        from eat_deploy.policy.base import load_policy

        pol = load_policy(policy)
        mine = [m for m in self.alg.actor.mlp if isinstance(m, torch.nn.Linear)]
        theirs = pol.weights
        if [w.shape for w, _ in theirs] != [tuple(m.weight.shape) for m in mine]:
            raise ValueError(f"{policy}: actor layers {[w.shape for w, _ in theirs]} do not fit this task's "
                             f"{[tuple(m.weight.shape) for m in mine]}")
        with torch.no_grad():
            for m, (w, b) in zip(mine, theirs, strict=True):
                m.weight.copy_(torch.from_numpy(np.asarray(w, dtype=np.float32)))
                m.bias.copy_(torch.from_numpy(np.asarray(b, dtype=np.float32)))
            self.alg.actor.distribution.std_param.fill_(float(self.job.get("init_std", INIT_POLICY_STD)))
        self.critic_warmup = int(self.job.get("critic_warmup_iters", CRITIC_WARMUP_ITERS))
        self.say(f"warm start {self.name}'s actor from {policy} (action std {INIT_POLICY_STD}, the critic alone "
                 f"for {self.critic_warmup} iterations)")

    def wall(self) -> float:
        return self.wall_prev + time.time() - self.t0

    def save(self) -> None:
        d = self.alg.save()
        d.update(steps=self.steps, wall_s=self.wall(), iter=self.it)
        torch.save(d, self.run_dir / "ckpt.tmp")
        (self.run_dir / "ckpt.tmp").replace(self.ckpt)

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.alg.actor(TensorDictLike(obs)).numpy()

    def gate(self, screen: bool = False) -> dict:
        """The task's gate (or its screen, seeded by the iteration) on the deterministic actor."""
        return gates.run_gate(self.task, [self.act], [self.e], self.gate_episodes, self.gate_seconds,
                              self.it if screen else gates.GATE_SEED, screen=screen, dt=self.cfg.dt,
                              decimation=self.cfg.decimation)[0]

    def iterate(self) -> None:
        """One PPO iteration by the runner, and its statistics line every LOG_EVERY iterations; during a critic
        warm-up (a fresh critic beside a trained actor) the actor is held, so random advantages cannot undo it."""
        self.venv.episode_lengths.clear()
        held = self.it < self.critic_warmup
        for p in self.alg.actor.parameters():
            p.requires_grad_(not held)
        self.runner.learn(1)
        self.it += 1
        self.steps += self.settings["num_steps_per_env"] * self.venv.num_envs
        if self.it % LOG_EVERY == 0:
            ep = self.venv.episode_lengths
            self.say(f"it {self.it} steps {self.steps} lr {self.alg.learning_rate:.2e} ep_len "
                     f"{np.mean(ep) if ep else float('nan'):.0f} std {self.alg.actor.output_std.mean().item():.3f} "
                     f"{self.steps / max(self.wall(), 1e-9):.0f} steps/s")

    def run(self) -> dict:
        self.start()
        max_steps = int(self.job.get("max_steps", JOB_MAX_STEPS))
        screen_every = int(self.job.get("screen_every", ROOT_SCREEN_EVERY))
        stop_file = self.job.get("stop_file")
        margin = float(self.job.get("gate_margin", 1.0))
        max_wall = float(self.job.get("max_wall_s") or float("inf"))
        best, passed, last_gate = None, False, None
        self.alg.train_mode()
        while self.steps < max_steps:
            if stop_file and Path(stop_file).exists():
                self.say("stopped by the scheduler")
                break
            if time.time() - self.t_start >= max_wall:
                self.say(f"stopped at the wall-clock cap ({max_wall:.0f} s)")
                break
            self.iterate()
            if self.it % screen_every != 0:
                continue
            self.alg.eval_mode()
            screen = self.gate(screen=True)
            self.say(f"  screen {json.dumps(screen)}")
            if gates.screen_passes(screen):
                last_gate = self.gate()
                self.say(f"  gate {json.dumps(last_gate)}")
                if best is None or last_gate["score"] > best[0]["score"]:
                    best = (last_gate, actor_layers(self.alg), self.steps)
                passed = gates.gate_passes(last_gate, margin)
            self.alg.train_mode()
            self.save()
            if passed:
                break
            if self.job.get("progress_file"):
                Path(self.job["progress_file"]).write_text(json.dumps({"name": self.name, "steps": self.steps,
                                                                      "it": self.it}))
        self.save()
        return self.finish(best, passed, last_gate, max_steps)

    def finish(self, best, passed: bool, last_gate: dict | None, max_steps: int) -> dict:
        """Export the kept actor (the best gate so far, or the passing last one) and the job's record."""
        from eat_deploy.policy.expert import export_actor

        wall = self.wall()
        if best is None or (passed and best[0] is not last_gate and last_gate["pass"]):
            layers = actor_layers(self.alg)
            gate = last_gate or self.gate()
        else:
            gate, layers = best[0], best[1]
        parent = self.job.get("parent")
        extra = {"training": training_record(self.settings, self.cfg, self.rand, steps=self.steps,
                                             wall_s=round(wall, 1), parent=parent, seed=self.seed,
                                             task=self.task),
                 "gate": gate, "obs": obs_record(self.cfg)}
        if not self.job.get("no_export"):
            export_actor(Path(self.job["out_dir"]) / self.name, layers, embodiment=self.e, extra=extra)
        return {"name": self.name, "task": self.task, "shape": self.e.to_list(), "steps": self.steps,
                "wall_s": round(wall, 1), "parent": parent, "gate": gate, "pass": bool(gate["pass"]),
                "run_dir": relative(self.run_dir),
                "stopped": not passed and self.steps < max_steps, "total_s": round(time.time() - self.t_start, 1)}
