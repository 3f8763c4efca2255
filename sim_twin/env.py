"""Batched training environment: the legged_gym flat task on the twin's model and actuation law.

Why in-process and batched: PPO needs ~10^6-10^7 steps per expert on 2 CPU cores.  All
sub-environments live in one :class:`mujoco.batch.Batch` (threads that release the GIL).
Each env has its own ``MjModel`` in :attr:`LeggedEnv.models` (shape, friction and added mass
differ per env; all come from :func:`sim_twin.model.build_model`, so they have identical
sizes), but the batch runs one shared model with the fields that differ *expanded* per
simulation: one model stays in cache, which measured ~6 % faster than one model per
simulation (``set_models``); only ``stat.meaninertia`` (a solver tolerance scale) cannot be
expanded and is the first env's.  The env's models carry no IMU sensors (it reads none).
The actuation law :func:`sim_twin.actuation.joint_torque` is evaluated batched in NumPy
before *every* physics substep, exactly as :class:`sim_twin.twin.Twin` does.

Contacts are read kinematically (flat ground at z = 0): a foot is in contact when its sphere
centre is within ``contact_margin`` of the ground, the trunk touches when the lowest corner
of its box does.  Feet and trunk come from qpos by the robot's leg kinematics, not from
MuJoCo's derived fields: the batch then binds only state rows and runs non-persistent (one
MjData per thread): 1.5x the policy steps per second at 256 envs on 2 idle threads, 2x on one
thread beside another job, bit-identical results (docs/performance.md).
This avoids walking MuJoCo's contact list in Python and is exact enough on the flat task
(the only terrain this environment supports).
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field, replace

import mujoco
import mujoco.batch
import numpy as np

from sim_twin import kinematics, robot
from sim_twin.actuation import joint_torque
from sim_twin.embodiment import PAPER_STOCK, Embodiment
from sim_twin.model import TRUNK_GEOM, build_model
from sim_twin.policy_io import (
    ACT_DIM,
    ACTION_CLIP,
    FORWARD_COMMAND,
    OBS_DIM,
    action_to_q_des,
    build_observation,
    projected_gravity,
)
from sim_twin.terrain import FLAT

#: rapid-locomotion Mini Cheetah reward scales (legged_gym, Rudin et al. 2021); multiplied by dt inside
REWARD_SCALES = {
    "tracking_lin_vel": 1.0,
    "tracking_ang_vel": 0.5,
    "lin_vel_z": -2.0,
    "ang_vel_xy": -0.05,
    "orientation": -5.0,
    "torques": -2e-4,
    "dof_acc": -2.5e-7,
    "feet_air_time": 1.0,
    "action_rate": -0.01,
    "dof_pos_limits": -10.0,
    "base_height": -30.0,
    # project addition (not legged_gym): squared heading error against the start heading, the
    # reward-side analogue of legged_gym's heading-command mode; the gate bounds heading drift
    "heading": -1.0,
    # optional, off by default (the committed experts were trained without it): squared
    # horizontal speed of feet in contact, against the shuffling gait (docs/experts.md)
    "feet_slip": 0.0,
}
#: legged_gym noise scales, per observation block (multiplied by the block's obs scale)
OBS_NOISE = np.concatenate([np.full(3, 0.1 * 2.0), np.full(3, 0.2 * 0.25), np.full(3, 0.05),
                            np.full(12, 0.01), np.full(12, 1.5 * 0.05), np.zeros(12)]).astype(np.float32)
#: stock base-height target of the appendix run [m]; other shapes shift it by their stand height
STOCK_BASE_HEIGHT = 0.29


def mean_stand_height(e: Embodiment) -> float:
    """Trunk height when the feet are on the ground in the default pose, averaged over the legs [m]."""
    feet = kinematics.foot_position(robot.DEFAULT_POSE, e.shanks)
    return float(np.mean(-feet[:, 2]) + robot.FOOT_RADIUS)


def base_height_target(e: Embodiment) -> float:
    """0.29 m for the stock shape, moved by the difference in stand height for others."""
    return STOCK_BASE_HEIGHT + mean_stand_height(e) - mean_stand_height(PAPER_STOCK)


def soft_joint_limits(soft: float) -> tuple[np.ndarray, np.ndarray]:
    """legged_gym's soft joint limits for ``dof_pos_limits``: the mechanical range (sim_twin.robot's
    joint-limit table, the MJCF joint range) shrunk to the fraction ``soft`` about its middle."""
    mid = (robot.Q_LOWER + robot.Q_UPPER) / 2
    half = (robot.Q_UPPER - robot.Q_LOWER) / 2 * soft
    return mid - half, mid + half


@dataclass(frozen=True)
class Randomization:
    """Domain randomisation amplitudes (project defaults after legged_gym; see docs/experts.md).

    Each range is (centre - a, centre + a); ``noisy()`` doubles every amplitude a, which is
    the EAT paper's "noisy" evaluation setting.
    """

    friction: tuple[float, float] = (0.5, 1.25)  # ground friction (the ground geom has priority)
    added_mass: tuple[float, float] = (-1.0, 1.0)  # kg on the trunk
    push_interval_s: float = 15.0
    push_vel: float = 1.0  # base xy velocity set to U(-v, v) [m/s]; 0 disables pushes
    enabled: bool = True

    def noisy(self) -> Randomization:
        def wide(r):
            c, a = (r[0] + r[1]) / 2, (r[1] - r[0]) / 2
            return (c - 2 * a, c + 2 * a)

        lo, hi = wide(self.friction)
        return replace(self, friction=(max(lo, 0.05), hi), added_mass=wide(self.added_mass),
                       push_vel=2 * self.push_vel)

    @classmethod
    def off(cls) -> Randomization:
        return cls(enabled=False, push_vel=0.0)


@dataclass(frozen=True)
class EnvConfig:
    """Task settings (legged_gym flat task, rapid-locomotion Mini Cheetah column)."""

    dt: float = 0.005
    decimation: int = 4
    episode_s: float = 20.0
    kp: float = robot.POLICY_KP
    kd: float = robot.POLICY_KD
    tracking_sigma: float = 0.1  # legged_gym 0.25; see docs/experts.md (speed plateau)
    soft_dof_pos_limit: float = 0.9
    tilt_limit_deg: float = 60.0
    only_positive_rewards: bool = True
    reward_scales: dict = field(default_factory=lambda: dict(REWARD_SCALES))
    reset_joint_scale: tuple[float, float] = (0.5, 1.5)
    reset_base_vel: float = 0.5
    obs_noise: float = 1.0  # legged_gym noise_level; 0 for deterministic evaluation
    observe_command: bool = False
    contact_margin: float = 0.004  # foot sphere within this of the ground counts as contact [m]
    nthread: int = 2

    @property
    def policy_dt(self) -> float:
        return self.dt * self.decimation

    @property
    def max_episode_length(self) -> int:
        return int(round(self.episode_s / self.policy_dt))

    def to_dict(self) -> dict:
        return asdict(self)


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(N, 4) w, x, y, z -> (N, 3, 3) rotation body -> world."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(-1, 3, 3)


def _check_torque_actuators(m: mujoco.MjModel) -> None:
    """The env writes joint torques into ctrl: the builder's actuators must pass ctrl through."""
    if not (np.all(m.actuator_gainprm[:, 0] == 1.0) and np.all(m.actuator_biasprm[:, :3] == 0.0)):
        raise RuntimeError("sim_twin.model actuators are no longer plain torque motors (gain 1, no bias); "
                           "LeggedEnv applies joint_torque through ctrl and would be wrong")


def yaw_of(q: np.ndarray) -> np.ndarray:
    """Yaw angle of (N, 4) w, x, y, z quaternions [rad]."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class LeggedEnv:
    """N Mini Cheetahs, any embodiment each, stepped together at the policy rate.

    ``step`` takes raw actions (N, 12) and returns ``(obs, reward, terminated, time_out, info)``
    as NumPy arrays; finished envs are reset in place (legged_gym style), so ``obs`` is already
    the first observation of the next episode there.  ``info["terminal_obs"]`` holds the last
    observation of the finished episodes for anyone who needs it.
    """

    def __init__(
        self,
        embodiments: Embodiment | list[Embodiment],
        num_envs: int | None = None,
        cfg: EnvConfig = EnvConfig(),
        rand: Randomization = Randomization(),
        seed: int = 0,
        command: np.ndarray | None = None,
    ) -> None:
        if isinstance(embodiments, Embodiment):
            embodiments = [embodiments] * (num_envs or 1)
        elif num_envs is not None and len(embodiments) != num_envs:
            # repeat the list of shapes over the envs
            embodiments = [embodiments[i % len(embodiments)] for i in range(num_envs)]
        self.embodiments = list(embodiments)
        self.num_envs = n = len(self.embodiments)
        self.cfg = cfg
        self.rand = rand
        self.rng = np.random.default_rng(seed)
        self.command = np.broadcast_to(
            np.asarray(FORWARD_COMMAND if command is None else command, dtype=np.float64), (n, 3)
        ).copy()
        self.obs_dim = OBS_DIM + (3 if cfg.observe_command else 0)
        self.max_episode_length = cfg.max_episode_length
        self._build_models()
        # not persistent: one MjData per thread, not per env, keeps the step in cache (see the
        # module docstring); nothing derived is bound, the env reads only state rows
        self.batch = mujoco.batch.Batch(self.models[0], nsim=n, nthread=cfg.nthread, persistent=False)
        self._expand_per_env_fields()
        self.qpos = self.batch.bind("qpos")
        self.qvel = self.batch.bind("qvel")
        self.ctrl = self.batch.bind("ctrl")
        trunk = self.models[0].geom(TRUNK_GEOM).id
        self._trunk_half = np.array([m.geom_size[trunk] for m in self.models])  # (N, 3)
        self._hips = np.array([e.hip_positions() for e in self.embodiments])  # (N, 4, 3) trunk frame
        self._shanks = np.array([e.shanks for e in self.embodiments])  # (N, 4)
        self._z0 = np.array([m.key("default").qpos[2] for m in self.models])
        self.height_target = np.array([base_height_target(e) for e in self.embodiments])
        self.kp = np.full(ACT_DIM, cfg.kp)
        self.kd = np.full(ACT_DIM, cfg.kd)
        self._zeros12 = np.zeros((n, ACT_DIM))
        self.scales = {k: v * cfg.policy_dt for k, v in cfg.reward_scales.items() if v != 0.0}
        self.push_every = (int(round(rand.push_interval_s / cfg.policy_dt))
                           if rand.enabled and rand.push_vel > 0 else 0)
        # per-env buffers
        self.actions = np.zeros((n, ACT_DIM))
        self.last_actions = np.zeros((n, ACT_DIM))
        self.last_qd = np.zeros((n, ACT_DIM))
        self.feet_air_time = np.zeros((n, 4))
        self.last_feet_xy = np.full((n, 4, 2), np.nan)
        self.last_contacts = np.zeros((n, 4), dtype=bool)
        self.contacts = np.zeros((n, 4), dtype=bool)
        self.episode_length = np.zeros(n, dtype=np.int64)
        self.episode_sums = {k: np.zeros(n) for k in self.scales}
        self.torques = np.zeros((n, ACT_DIM))
        self.total_steps = 0
        #: set to a list to record the torque of every substep (benchmarks, replay)
        self.ctrl_log: list | None = None
        self.reset()

    # --- models -------------------------------------------------------------------------
    def _build_models(self) -> None:
        """One model per env: shape from the builder, friction and trunk mass randomised."""
        cache: dict[Embodiment, mujoco.MjModel] = {}
        self.models: list[mujoco.MjModel] = []
        n = self.num_envs
        r = self.rand
        fric = self.rng.uniform(*r.friction, n) if r.enabled else np.full(n, FLAT.friction)
        mass = self.rng.uniform(*r.added_mass, n) if r.enabled else np.zeros(n)
        self.friction, self.added_mass = fric, mass
        for i, e in enumerate(self.embodiments):
            if e not in cache:
                cache[e] = build_model(e, FLAT, self.cfg.dt, imu=False)
                _check_torque_actuators(cache[e])
            m = copy.copy(cache[e])
            floor = m.geom("floor").id
            m.geom_friction[floor, 0] = fric[i]
            m.body_mass[m.body("trunk").id] += mass[i]
            self.models.append(m)

    def _expand_per_env_fields(self) -> None:
        """Write each env's values of every model field that differs between the envs."""
        shapes = list({e: m for e, m in zip(self.embodiments, self.models, strict=True)}.values())
        names = {"geom_friction", "body_mass"}  # randomised per env
        for name in mujoco.batch.MODEL_FIELDS:
            if "." in name:
                continue  # opt.*: the builder sets them identically for every shape
            first = getattr(shapes[0], name)
            if any(not np.array_equal(first, getattr(m, name)) for m in shapes[1:]):
                names.add(name)
        for name in sorted(names):
            self.batch.expand(name)[:] = np.stack([getattr(m, name) for m in self.models])

    # --- reset --------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        self._reset_ids(np.arange(self.num_envs))
        return self.observe()

    def _reset_ids(self, ids: np.ndarray) -> None:
        if len(ids) == 0:
            return
        cfg, k = self.cfg, len(ids)
        self.batch.reset(ids, keyframe=0, stage=mujoco.mjtStage.mjSTAGE_NONE)
        qpos = np.zeros((k, 19))
        qpos[:, 2] = self._z0[ids]
        qpos[:, 3] = 1.0
        qpos[:, 7:] = robot.DEFAULT_POSE * self.rng.uniform(*cfg.reset_joint_scale, (k, ACT_DIM))
        qvel = np.zeros((k, 18))
        qvel[:, :6] = self.rng.uniform(-cfg.reset_base_vel, cfg.reset_base_vel, (k, 6))
        self.qpos[ids] = qpos
        self.qvel[ids] = qvel
        self.ctrl[ids] = 0.0
        self.actions[ids] = 0.0
        self.last_actions[ids] = 0.0
        self.last_qd[ids] = 0.0
        self.feet_air_time[ids] = 0.0
        self.last_feet_xy[ids] = np.nan
        self.last_contacts[ids] = False
        self.episode_length[ids] = 0
        for v in self.episode_sums.values():
            v[ids] = 0.0

    # --- observation ------------------------------------------------------------------------
    def base_state(self) -> dict[str, np.ndarray]:
        """Body-frame velocities, gravity, joints and world foot centres from the state rows.

        Everything comes from qpos / qvel at the current instant (no MuJoCo derived fields): the
        feet by the robot's own leg kinematics (``sim_twin.kinematics``) from the model's hips.
        """
        quat = self.qpos[:, 3:7]
        rot = _quat_to_mat(quat)
        pos = self.qpos[:, :3].copy()
        q = self.qpos[:, 7:].copy()
        feet_body = self._hips + kinematics.foot_position(q, self._shanks)  # (N, 4, 3)
        return {
            "v_body": np.einsum("nji,nj->ni", rot, self.qvel[:, :3]),
            "omega_body": self.qvel[:, 3:6].copy(),
            "gravity": projected_gravity(quat),
            "q": q,
            "qd": self.qvel[:, 6:].copy(),
            "quat": quat.copy(),
            "pos": pos,
            "rot": rot,
            "feet": pos[:, None, :] + np.einsum("nij,nkj->nki", rot, feet_body),
        }

    def observe(self, s: dict | None = None) -> np.ndarray:
        s = s or self.base_state()
        obs = build_observation(s["v_body"], s["omega_body"], s["gravity"], s["q"], s["qd"], self.actions,
                                self.command if self.cfg.observe_command else None)
        if self.cfg.obs_noise > 0:
            noise = OBS_NOISE if not self.cfg.observe_command else np.concatenate([OBS_NOISE, np.zeros(3)])
            obs = obs + (self.cfg.obs_noise * noise * self.rng.uniform(-1, 1, obs.shape)).astype(np.float32)
        return obs

    # --- physics ------------------------------------------------------------------------------
    def physics(self, q_des: np.ndarray) -> None:
        """``decimation`` substeps, the actuation law before each."""
        for _ in range(self.cfg.decimation):
            tau = joint_torque(self.qpos[:, 7:], self.qvel[:, 6:], q_des, self._zeros12, self.kp, self.kd,
                               self._zeros12)
            self.ctrl[:] = tau
            if self.ctrl_log is not None:
                self.ctrl_log.append(tau)
            self.batch.step()
        self.torques = tau

    def foot_contacts(self, s: dict) -> np.ndarray:
        return s["feet"][:, :, 2] < robot.FOOT_RADIUS + self.cfg.contact_margin

    def trunk_contact(self, s: dict) -> np.ndarray:
        """Lowest corner of the trunk box (centred on the trunk frame) at (or below) the ground."""
        low = s["pos"][:, 2] - np.sum(np.abs(s["rot"][:, 2, :]) * self._trunk_half, axis=1)
        return low < 0.002

    # --- step ---------------------------------------------------------------------------------
    def step(self, actions: np.ndarray):
        n, cfg = self.num_envs, self.cfg
        a = np.asarray(actions, dtype=np.float64).reshape(n, ACT_DIM)
        self.actions = np.clip(a, -ACTION_CLIP, ACTION_CLIP)
        self.physics(action_to_q_des(self.actions))
        self.episode_length += 1
        self.total_steps += n
        s = self.base_state()
        self.contacts = self.foot_contacts(s)
        up = -s["gravity"][:, 2]
        terminated = self.trunk_contact(s) | (up < math.cos(math.radians(cfg.tilt_limit_deg)))
        time_out = self.episode_length >= self.max_episode_length
        rew, terms = self.compute_reward(s)
        self.last_actions = self.actions.copy()
        self.last_qd = s["qd"]
        done = terminated | time_out
        info = {"terms": terms, "pos": s["pos"], "quat": s["quat"]}
        # pushes (legged_gym: every push_interval, base xy velocity set to U(-v, v))
        if self.push_every and self.episode_length.max() > 0:
            push = (self.episode_length % self.push_every == 0) & ~done
            if push.any():
                ids = np.nonzero(push)[0]
                self.qvel[ids, :2] = self.rng.uniform(-self.rand.push_vel, self.rand.push_vel, (len(ids), 2))
        obs = self.observe(s)
        ids = np.nonzero(done)[0]
        if len(ids):
            info["terminal_obs"] = obs[ids].copy()
            info["episode"] = {k: v[ids].copy() for k, v in self.episode_sums.items()}
            info["episode_length"] = self.episode_length[ids].copy()
            self._reset_ids(ids)
            obs[ids] = self.observe()[ids]
        info["done_ids"] = ids
        return obs, rew, terminated, time_out, info

    # --- rewards ------------------------------------------------------------------------------
    def reward_terms(self, s: dict) -> dict[str, np.ndarray]:
        """Unscaled legged_gym terms (legged_gym, Rudin et al. 2021), each (N,)."""
        cfg = self.cfg
        v, w, g = s["v_body"], s["omega_body"], s["gravity"]
        cmd = self.command
        terms = {
            "tracking_lin_vel": np.exp(-np.sum((cmd[:, :2] - v[:, :2]) ** 2, axis=1) / cfg.tracking_sigma),
            "tracking_ang_vel": np.exp(-((cmd[:, 2] - w[:, 2]) ** 2) / cfg.tracking_sigma),
            "lin_vel_z": v[:, 2] ** 2,
            "ang_vel_xy": np.sum(w[:, :2] ** 2, axis=1),
            "orientation": np.sum(g[:, :2] ** 2, axis=1),
            "torques": np.sum(self.torques**2, axis=1),
            "dof_acc": np.sum(((self.last_qd - s["qd"]) / cfg.policy_dt) ** 2, axis=1),
            "action_rate": np.sum((self.last_actions - self.actions) ** 2, axis=1),
            "base_height": (s["pos"][:, 2] - self.height_target) ** 2,
            "heading": yaw_of(s["quat"]) ** 2,  # resets start at yaw 0
        }
        feet_xy = s["feet"][:, :, :2]
        slip = np.sum((feet_xy - self.last_feet_xy) ** 2, axis=2) / cfg.policy_dt**2
        terms["feet_slip"] = np.sum(np.nan_to_num(slip) * self.contacts, axis=1)
        self.last_feet_xy = feet_xy.copy()
        lo, hi = soft_joint_limits(cfg.soft_dof_pos_limit)
        q = s["q"]
        terms["dof_pos_limits"] = np.sum(np.clip(q - hi, 0, None) + np.clip(lo - q, 0, None), axis=1)
        # feet air time: reward (t_air - 0.5) at first contact, only with a moving command
        contact = self.contacts
        filt = contact | self.last_contacts
        self.last_contacts = contact.copy()
        first = (self.feet_air_time > 0) & filt
        self.feet_air_time += cfg.policy_dt
        air = np.sum((self.feet_air_time - 0.5) * first, axis=1)
        terms["feet_air_time"] = air * (np.linalg.norm(cmd[:, :2], axis=1) > 0.1)
        self.feet_air_time *= ~filt
        return terms

    def compute_reward(self, s: dict) -> tuple[np.ndarray, dict]:
        terms = self.reward_terms(s)
        rew = np.zeros(self.num_envs)
        for k, scale in self.scales.items():
            r = terms[k] * scale
            rew += r
            self.episode_sums[k] += r
        if self.cfg.only_positive_rewards:
            rew = np.clip(rew, 0.0, None)
        return rew, terms

    # --- helpers -------------------------------------------------------------------------------
    def random_actions(self, scale: float = 1.0) -> np.ndarray:
        return self.rng.normal(0.0, scale, (self.num_envs, ACT_DIM))


__all__ = ["EnvConfig", "LeggedEnv", "Randomization", "REWARD_SCALES", "base_height_target"]
