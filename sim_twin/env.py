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
before *every* physics substep (the reference, ``EnvConfig.native_pd`` False, the task the
bundled experts were trained on); with ``native_pd`` the same law is programmed into MuJoCo's
actuators (:class:`sim_twin.actuation.NativePD`, as the twin does) and a policy step is one
batched ``rollout`` call of ``decimation`` substeps, the torque window refreshed once per
policy tick; the actuation latency is modelled in both by the PD target each substep sees.

Tasks (:func:`task`): ``"v1"`` (``EnvConfig()``, ``Randomization()``): the legged_gym flat task at
the fixed forward command, what the bundled experts were trained on.  ``"v2"``
(:meth:`EnvConfig.v2`, :meth:`Randomization.v2`): native PD, sampled velocity commands in the
observation (layout v2: the command, no linear velocity), transfer randomisation
(``sim_twin.randomization``) and gait terms (swing clearance scaled to the tibia, foot slip, a
trot-like contact pattern, stand still on zero).  ``"v3"`` (:meth:`EnvConfig.v3`): task v2 on layout
v1+command, the base velocity from the own contact-aided estimate (``estimator="own"``, computed over the
recorded substeps of each rollout), a privileged critic and rebalanced gait and stand rewards.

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
from dataclasses import asdict, dataclass, field

import mujoco
import mujoco.batch
import numpy as np

from sim_twin import estimator as robot_estimator
from sim_twin import kinematics, robot
from sim_twin import randomization as rnd
from sim_twin.actuation import NativePD, joint_torque
from sim_twin.embodiment import PAPER_STOCK, Embodiment
from sim_twin.model import TRUNK_GEOM, build_model
from sim_twin.own_estimator import OwnEstimator
from sim_twin.policy_io import (
    ACT_DIM,
    ACTION_CLIP,
    COMMAND_RANGES,
    FORWARD_COMMAND,
    action_to_q_des,
    build_observation,
    layout_dim,
    noise_scales,
    privileged_observation,
    projected_gravity,
    senses_lin_vel,
    takes_command,
)
from sim_twin.randomization import Randomization
from sim_twin.terrain import FLAT
from sim_twin.twin import SensorNoise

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
#: task v2's reward scales (multiplied by dt inside); docs/experts.md, "Training environment", gives the reasons
REWARD_SCALES_V2 = {
    **{k: v for k, v in REWARD_SCALES.items() if k not in ("heading", "feet_slip")},
    "feet_air_time": 1.0,  # legged_gym's term, target EnvConfig.air_time_target (0.25 s in v2)
    # off: the yaw-rate command sets the heading, tracking_ang_vel holds it
    "heading": 0.0,
    # squared horizontal speed of the feet in contact [(m/s)^2]
    "feet_slip": -0.4,
    # per touchdown, exp(-((apex / target - 1) / sigma)^2) with target = clearance_ratio x tibia
    "feet_clearance": 4.0,
    # diagonal pairs in phase, the pairs in antiphase (1 for a trot), while the command moves
    "trot": 0.5,
    # under the zero command: squared joint speeds [(rad/s)^2], and the base's horizontal speed [m/s]
    "stand_still": -0.01,
    "stand_drift": -8.0,
    # under the zero command: the share of the four feet on the ground (task v3: stand on four feet)
    "stand_feet": 0.0,
}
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
    #: the policy's observation layout (sim_twin.policy_io.LAYOUTS): v1, v1+command or v2 (no linear velocity)
    obs_layout: str = "v1"
    contact_margin: float = 0.004  # foot sphere within this of the ground counts as contact [m]
    nthread: int = 2
    #: the policy's base linear velocity: "cheater" (ground truth), "robot" (the robot's estimator,
    #: sim_twin.estimator) or "own" (the contact-aided estimate eat-deploy run computes, sim_twin.own_estimator),
    #: the last two updated every physics step from the IMU and joints (docs/twin.md)
    estimator: str = "cheater"
    # --- task v2 (EnvConfig.v2()); these defaults are task v1, the bundled experts' ---
    #: PD in MuJoCo's actuators (NativePD), one batched rollout call per policy step
    native_pd: bool = False
    #: sample (vx, vy, yaw rate) per episode, resampled every command_resample_s (else the fixed command)
    sample_commands: bool = False
    command_ranges: tuple = COMMAND_RANGES  # [m/s], [m/s], [rad/s]
    command_resample_s: float = 10.0  # legged_gym resampling_time
    zero_command_share: float = 0.2  # share of command draws that are exactly zero (stand still)
    #: a command below these (|v_xy| [m/s], |yaw rate| [rad/s]) counts as zero: stand-still terms on, gait terms off
    standing_below: tuple = (0.1, 0.1)
    air_time_target: float = 0.5  # legged_gym's feet_air_time offset [s]
    clearance_ratio: float = 0.25  # swing-apex target above the ground = ratio x the leg's tibia
    clearance_sigma: float = 0.5  # relative width of the apex reward
    #: what the critic reads beyond the policy's observation (:data:`PRIVILEGED`; empty: the observation only)
    privileged: tuple = ()

    @classmethod
    def v2(cls, **overrides) -> EnvConfig:
        """Task v2: native PD, sampled velocity commands observed (layout v2, 45-D), legged_gym's tracking sigma and the
        gait terms of :data:`REWARD_SCALES_V2`; ``overrides`` replace any field (e.g. ``episode_s``)."""
        v2 = dict(native_pd=True, sample_commands=True, obs_layout="v2", tracking_sigma=0.25,
                  clearance_ratio=0.35, air_time_target=0.25, reward_scales=dict(REWARD_SCALES_V2),
                  privileged=("base_lin_vel",))
        return cls(**{**v2, **overrides})

    @classmethod
    def v3(cls, **overrides) -> EnvConfig:
        """Task v3: task v2 observing what ``run`` gives a policy on the robot (layout v1+command, the base velocity
        from the own estimate, computed every physics step), a critic that also reads the true velocity, the
        contacts, the friction and the payload; ``overrides`` replace any field.  Its rewards differ from v2's:

        * the swing apex's target is higher (0.45 x tibia) at a lower weight (3: at 6 the touchdown reward was
          twice the tracking reward, and the policy outran every command by 0.2-0.3 m/s), tracking sigma 0.15;
        * v2's stand terms at the strengths expert-v2-trial stood still with (drift -2, joint speed -0.005: at -8
          the positive-only clip flattens the reward of a robot creeping at 0.2 m/s to zero);
        * a reward for the share of feet on the ground under the zero command (stand on four feet: trotting in
          place cost more in joint speed than it lost in tracking).
        """
        v3 = dict(obs_layout="v1+command", estimator="own", clearance_ratio=0.45, tracking_sigma=0.15,
                  privileged=PRIVILEGED,
                  reward_scales={**REWARD_SCALES_V2, "feet_clearance": 3.0, "stand_drift": -2.0, "stand_still": -0.005,
                                 "stand_feet": 1.0})
        return cls.v2(**{**v3, **overrides})

    @property
    def policy_dt(self) -> float:
        return self.dt * self.decimation

    @property
    def max_episode_length(self) -> int:
        return int(round(self.episode_s / self.policy_dt))

    def to_dict(self) -> dict:
        return asdict(self)


TASKS = ("v1", "v2", "v3")
#: what the policy observes as its base linear velocity (EnvConfig.estimator)
ESTIMATORS = ("cheater", "robot", "own")
#: the privileged critic's terms (EnvConfig.privileged), in the order LeggedEnv.privileged concatenates them
PRIVILEGED = ("base_lin_vel", "contacts", "friction", "payload")


def task(name: str = "v1") -> tuple[EnvConfig, Randomization]:
    """The env config and randomisation of a named task: ``"v1"``, the bundled experts' (legged_gym flat
    task at the fixed forward command), ``"v2"`` (transfer randomisation, velocity commands, gait terms) or
    ``"v3"`` (v2 on the own velocity estimate, privileged critic: :meth:`EnvConfig.v3`)."""
    if name == "v1":
        return EnvConfig(), Randomization()
    if name == "v2":
        return EnvConfig.v2(), Randomization.v2()
    if name == "v3":
        return EnvConfig.v3(), Randomization.v2()
    raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}")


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


def latency_weights(latency_s: np.ndarray, dt: float, decimation: int, depth: int) -> np.ndarray:
    """(N, decimation, depth): the share of each substep during which the target of each past tick is in force.

    Tick j (0 the current one, issued at the start of this policy step; ``depth - 1`` the oldest kept)
    took effect ``latency_s`` after it was issued and holds until the next tick's target takes effect.
    A substep straddling a switch gets the time-weighted mix of the two targets: the PD law is affine
    in the target, so that is the substep's mean PD torque, and latencies are not rounded to dt.
    """
    lat = np.asarray(latency_s, dtype=np.float64).reshape(-1, 1)
    tick = dt * decimation
    start = np.arange(decimation) * dt - lat  # substep start, in the time frame of the issued targets
    end = start + dt
    j = np.arange(depth)
    lo = np.where(j == depth - 1, -np.inf, -j * tick)  # tick j's target is in force on [lo_j, hi_j)
    hi = np.where(j == 0, np.inf, -(j - 1) * tick)
    overlap = np.minimum(end[..., None], hi) - np.maximum(start[..., None], lo)
    return np.clip(overlap, 0.0, None) / dt


def yaw_of(q: np.ndarray) -> np.ndarray:
    """Yaw angle of (N, 4) w, x, y, z quaternions [rad]."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def clearance_reward(apex: np.ndarray, target: np.ndarray, sigma: float) -> np.ndarray:
    """exp(-((apex / target - 1) / sigma)^2): 1 at the swing-apex target, relative so that it scales with the tibia."""
    return np.exp(-(((apex / target) - 1.0) / sigma) ** 2)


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
        self.obs_dim = layout_dim(cfg.obs_layout)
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
        # per-episode actuation and sensor errors (sim_twin.randomization), drawn at each reset
        self.latency_s = np.zeros(n)
        self.strength = np.ones((n, ACT_DIM))
        self.kp_env = np.tile(self.kp, (n, 1))  # the gains each robot's joints apply
        self.kd_env = np.tile(self.kd, (n, 1))
        self.joint_offset = np.zeros((n, ACT_DIM))
        self.gyro_bias = np.zeros((n, 3))
        self.gravity_tilt = np.zeros((n, 2))
        #: PD targets of the last ``latency_depth`` policy ticks, newest first (the latency pipeline)
        self.latency_depth = int(math.ceil(rand.max_latency_s / cfg.policy_dt - 1e-9)) + 1
        self.q_des_history = np.tile(robot.DEFAULT_POSE, (self.latency_depth, n, 1))
        self._latency_w = latency_weights(self.latency_s, cfg.dt, cfg.decimation, self.latency_depth)
        self.pd = NativePD.batched(self.batch) if cfg.native_pd else None
        self._force = self.batch.bind("actuator_force") if cfg.native_pd else None
        # velocity commands: fixed (the ``command`` argument, or the forward command), or sampled
        self.fixed_command = command is not None or not cfg.sample_commands
        self.command_every = max(1, int(round(cfg.command_resample_s / cfg.policy_dt)))
        # gait: swing apex per foot since lift-off, and its target (clearance_ratio x the leg's tibia)
        self.swing_apex = np.zeros((n, 4))
        self.clearance_target = cfg.clearance_ratio * self._shanks
        self.scales = {k: v * cfg.policy_dt for k, v in cfg.reward_scales.items() if v != 0.0}
        self.push_every = (int(round(rand.push_interval_s / cfg.policy_dt))
                           if rand.enabled and rand.push_vel > 0 else 0)
        # per-env buffers
        self.actions = np.zeros((n, ACT_DIM))
        self.last_actions = np.zeros((n, ACT_DIM))
        self.last_qd = np.zeros((n, ACT_DIM))
        self.feet_air_time = np.zeros((n, 4))
        self.last_contacts = np.zeros((n, 4), dtype=bool)
        self.contacts = np.zeros((n, 4), dtype=bool)
        self.episode_length = np.zeros(n, dtype=np.int64)
        self.episode_sums = {k: np.zeros(n) for k in self.scales}
        self.torques = np.zeros((n, ACT_DIM))
        self.total_steps = 0
        #: set to a list to record the ctrl of every substep (benchmarks, replay): the joint torques in the
        #: reference path, NativePD's affine ctrl (kp q_des term, gains in the actuators) with native_pd
        self.ctrl_log: list | None = None
        self._init_estimator()
        self._v_end = np.zeros((n, 3))  # the base velocity at the end of the last physics step (the IMU's reference)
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
        half = np.asarray(r.payload_offset, dtype=np.float64) if r.enabled else np.zeros(3)
        self.payload_offset = np.stack([rnd.uniform(self.rng, -a, a, n) for a in half], axis=1)  # (N, 3)
        for i, e in enumerate(self.embodiments):
            if e not in cache:
                cache[e] = build_model(e, FLAT, self.cfg.dt, imu=False)
                _check_torque_actuators(cache[e])
            m = copy.copy(cache[e])
            floor = m.geom("floor").id
            m.geom_friction[floor, 0] = fric[i]
            rnd.add_point_mass(m, m.body("trunk").id, mass[i], self.payload_offset[i])
            self.models.append(m)

    def _expand_per_env_fields(self) -> None:
        """Write each env's values of every model field that differs between the envs."""
        shapes = list({e: m for e, m in zip(self.embodiments, self.models, strict=True)}.values())
        names = {"geom_friction", "body_mass"}  # randomised per env
        if np.any(self.payload_offset):
            names |= {"body_ipos", "body_inertia", "body_iquat"}  # the payload moves the trunk's CoM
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
        self.last_contacts[ids] = False
        self.swing_apex[ids] = 0.0
        self.episode_length[ids] = 0
        self._draw_episode(ids)
        if not self.fixed_command:
            self.command[ids] = self.sample_commands(k)
        for v in self.episode_sums.values():
            v[ids] = 0.0
        self._reset_estimator(ids)
        self._v_end[ids] = qvel[:, :3]

    def _draw_episode(self, ids: np.ndarray) -> None:
        """This episode's latency, motor strength, gains and sensor biases (sim_twin.randomization)."""
        d = rnd.draw_episode(self.rand, self.rng, len(ids))
        self.latency_s[ids] = d.latency_s
        self.strength[ids] = d.strength
        self.kp_env[ids] = self.kp * d.kp_scale
        self.kd_env[ids] = self.kd * d.kd_scale
        self.joint_offset[ids] = d.joint_offset
        self.gyro_bias[ids] = d.gyro_bias
        self.gravity_tilt[ids] = d.gravity_tilt
        self.q_des_history[:, ids] = robot.DEFAULT_POSE  # the stand hands over at the default pose
        if self.latency_depth > 1:
            self._latency_w[ids] = latency_weights(d.latency_s, self.cfg.dt, self.cfg.decimation,
                                                   self.latency_depth)
        self._unit_strength = bool(np.all(self.strength == 1.0))

    def sample_commands(self, k: int) -> np.ndarray:
        """k velocity commands (vx, vy, yaw rate), uniform in ``command_ranges``; a share exactly zero."""
        cfg = self.cfg
        cmd = np.stack([self.rng.uniform(lo, hi, k) for lo, hi in cfg.command_ranges], axis=1)
        zero = self.rng.random(k) < cfg.zero_command_share
        cmd[zero] = 0.0
        return cmd

    def standing(self) -> np.ndarray:
        """(N,) True where the command counts as zero (``standing_below``)."""
        v, w = self.cfg.standing_below
        return (np.linalg.norm(self.command[:, :2], axis=1) < v) & (np.abs(self.command[:, 2]) < w)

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
            "feet_body": feet_body,
        }

    def sensed(self, s: dict) -> dict:
        """``s`` as the robot's sensors report it: joint offsets on q, gyro bias and noise, a tilted and
        noisy gravity vector (sim_twin.randomization); ``s`` itself when there are none."""
        r = self.rand
        if not r.enabled or not (r.joint_offset or r.gyro_bias or r.gravity_tilt or r.gyro_noise or r.gravity_noise):
            return s
        out = dict(s)
        out["q"] = s["q"] + self.joint_offset
        omega = s["omega_body"] + self.gyro_bias
        g = rnd.tilt(s["gravity"], self.gravity_tilt) if r.gravity_tilt else s["gravity"]
        if r.gyro_noise:
            omega = omega + self.rng.normal(0.0, r.gyro_noise, omega.shape)
        if r.gravity_noise:
            g = g + self.rng.normal(0.0, r.gravity_noise, g.shape)
        out["omega_body"], out["gravity"] = omega, g
        return out

    def observe(self, s: dict | None = None) -> np.ndarray:
        layout = self.cfg.obs_layout
        s = self.sensed(s or self.base_state())
        obs = build_observation(self._estimated_base_lin_vel(s) if senses_lin_vel(layout) else None, s["omega_body"],
                                s["gravity"], s["q"], s["qd"], self.actions,
                                self.command if takes_command(layout) else None)
        if self.cfg.obs_noise > 0:
            noise = noise_scales(layout)
            obs = obs + (self.cfg.obs_noise * noise * self.rng.uniform(-1, 1, obs.shape)).astype(np.float32)
        return obs

    def privileged(self) -> np.ndarray:
        """What the critic reads beyond the actor's observation (``cfg.privileged``, in :data:`PRIVILEGED`'s
        order): the true body-frame linear velocity (3, v1-scaled), the feet's contacts (4), the ground's
        friction (1) and the added mass [kg] with its offset [m] (4)."""
        parts = []
        for name in self.cfg.privileged:
            if name == "base_lin_vel":
                parts.append(privileged_observation(self.base_state()["v_body"]))
            elif name == "contacts":
                parts.append(self.contacts.astype(np.float32))
            elif name == "friction":
                parts.append(self.friction[:, None].astype(np.float32))
            elif name == "payload":
                parts.append(np.concatenate([self.added_mass[:, None], self.payload_offset], axis=1).astype(np.float32))
            else:
                raise ValueError(f"unknown privileged term {name!r}; known: {', '.join(PRIVILEGED)}")
        return np.concatenate(parts, axis=1)

    # --- the robot's state estimator (sim_twin.estimator) ---------------------------------------
    def _init_estimator(self) -> None:
        kind = self.cfg.estimator
        if kind not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {kind!r}")
        self.estimator = (None if kind == "cheater" else
                          OwnEstimator(self._hips, self._shanks, dt=self.cfg.dt) if kind == "own" else
                          robot_estimator.StateEstimator(self._hips, self._shanks, dt=self.cfg.dt,
                                                         legs_one_tick_late=False))
        self._own = kind == "own"
        self.imu_noise = SensorNoise()

    def _reset_estimator(self, ids: np.ndarray) -> None:
        """A reset env's estimator starts afresh, as the robot's at start-up (zero velocity until its next update);
        the own estimate starts at the velocity the reset throws the robot in with (the robot starts at rest,
        where its estimate is right)."""
        if self._own:
            self.estimator.reset(ids, self.qvel[ids, :3])
        elif self.estimator is not None:
            self.estimator.reset(ids)

    def _imu_reading(self, v_before: np.ndarray, qpos: np.ndarray | None = None,
                     qvel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The IMU sample after a physics step (quat w, x, y, z; gyro; accelerometer, body frame), from the
        state rows (or the given ``qpos``, ``qvel`` of a recorded substep).

        The accelerometer reads the step's acceleration minus gravity, (v - v_before) / dt, exact for
        MuJoCo's integration; noise is the twin's ``SensorNoise`` times ``obs_noise``.
        """
        qpos = self.qpos if qpos is None else qpos
        qvel = self.qvel if qvel is None else qvel
        quat = qpos[:, 3:7].copy()
        rot = _quat_to_mat(quat)
        a_world = (qvel[:, :3] - v_before) / self.cfg.dt
        a_world[:, 2] += robot_estimator.GRAVITY
        acc = (a_world[:, None, :] @ rot)[:, 0]  # R^T a
        gyro = qvel[:, 3:6].copy()
        level, noise = self.cfg.obs_noise, self.imu_noise
        if level > 0:
            n = len(quat)
            quat += self.rng.normal(0.0, level * noise.quat, (n, 4))
            quat /= np.linalg.norm(quat, axis=1, keepdims=True)
            gyro += self.rng.normal(0.0, level * noise.gyro, (n, 3))
            acc += self.rng.normal(0.0, level * noise.acc, (n, 3))
        return quat, gyro, acc

    def _estimator_substep(self, v_before: np.ndarray | None, target: np.ndarray | None = None,
                           qpos: np.ndarray | None = None, qvel: np.ndarray | None = None) -> None:
        """One estimator update from the IMU and joints after a physics step (nothing in cheater mode).

        The own estimate also reads ``tau_est`` as the robot computes it: the nominal gains' PD on the
        substep's PD ``target`` and the encoder readings (joint offsets included), whatever the joints apply."""
        if self.estimator is None:
            return
        qpos = self.qpos if qpos is None else qpos
        qvel = self.qvel if qvel is None else qvel
        quat, gyro, acc = self._imu_reading(v_before, qpos, qvel)
        q, qd = qpos[:, 7:], qvel[:, 6:]
        if not self._own:
            self.estimator.update(quat, gyro, acc, q, qd)
            return
        q = q + self.joint_offset
        tau = self.kp * (target - q) - self.kd * qd
        self.estimator.update_joints(quat[None], gyro[None], acc[None], q[None], qd[None], tau[None])

    def _own_substeps(self, v_before: np.ndarray, targets: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """The own estimate over T recorded substeps ((T, N, ...), time-major) in one :meth:`OwnEstimator.update_joints`
        call: each substep's IMU sample, its joints (offsets included) and the robot's ``tau_est`` on its target."""
        t, n = qpos.shape[:2]
        v_prev = np.concatenate([v_before[None], qvel[:-1, :, :3]])
        quat, gyro, acc = self._imu_reading(v_prev.reshape(t * n, 3), qpos.reshape(t * n, -1),
                                            qvel.reshape(t * n, -1))
        q = qpos[:, :, 7:] + self.joint_offset
        qd = qvel[:, :, 6:]
        tau = self.kp * (targets - q) - self.kd * qd
        self.estimator.update_joints(quat.reshape(t, n, 4), gyro.reshape(t, n, 3), acc.reshape(t, n, 3), q, qd, tau)

    def _estimated_base_lin_vel(self, s: dict) -> np.ndarray:
        """What the policy observes as body-frame linear velocity: the estimate, or ground truth."""
        if self.estimator is None:
            return s["v_body"]
        return self.estimator.v_body

    # --- physics ------------------------------------------------------------------------------
    def physics(self, q_des: np.ndarray) -> None:
        """``decimation`` substeps toward the PD targets ``q_des`` (N, 12), each after its actuation latency."""
        if self.latency_depth > 1:
            self.q_des_history[1:] = self.q_des_history[:-1]
        self.q_des_history[0] = q_des
        if self.pd is not None:
            self._physics_native(q_des)
        else:
            self._physics_reference(q_des)

    def _substep_targets(self, k: int) -> np.ndarray:
        """The PD target (N, 12) substep k sees through the latency pipeline."""
        return np.einsum("nj,jnc->nc", self._latency_w[:, k], self.q_des_history)

    def _physics_reference(self, q_des: np.ndarray) -> None:
        """:func:`joint_torque` in NumPy before every substep (explicit kd): the reference."""
        for k in range(self.cfg.decimation):
            target = q_des if self.latency_depth == 1 else self._substep_targets(k)
            tau = joint_torque(self.qpos[:, 7:], self.qvel[:, 6:], target, self._zeros12, self.kp_env, self.kd_env,
                               self._zeros12)
            if not self._unit_strength:
                tau = tau * self.strength
            self.ctrl[:] = tau
            if self.ctrl_log is not None:
                self.ctrl_log.append(tau)
            v_before = self.qvel[:, :3].copy() if self.estimator is not None else None
            self.batch.step()
            self._estimator_substep(v_before, target)
        self.torques = tau
        self._v_end = self.qvel[:, :3].copy()

    def _physics_native(self, q_des: np.ndarray) -> None:
        """The law in MuJoCo's actuators (:class:`NativePD`, kd implicit), one rollout of ``decimation`` substeps.

        Gains, soft stops and the speed-dependent torque window are set at the tick; ctrl per substep carries
        the target through the latency pipeline (ctrl is affine in the target).  With the robot's estimator on,
        the substeps run one call each, since the estimator reads every substep.
        """
        pd, cfg = self.pd, self.cfg
        pd.set_command(q_des, self._zeros12, self.kp_env, self.kd_env, self._zeros12, strength=self.strength)
        ctrl_now = pd.refresh(self.qpos[:, 7:], self.qvel[:, 6:])
        if self.latency_depth == 1:
            seq = np.broadcast_to(ctrl_now[:, None, :], (self.num_envs, cfg.decimation, ACT_DIM))
        else:
            ctrls = np.stack([ctrl_now] + [pd.ctrl_for(h) for h in self.q_des_history[1:]])
            seq = np.einsum("nkj,jnc->nkc", self._latency_w, ctrls)
        if self.ctrl_log is not None:
            self.ctrl_log.extend(np.array(seq[:, k]) for k in range(cfg.decimation))
        if self.estimator is None:
            self.batch.rollout(cfg.decimation, control=seq, record=())
        elif self._own:  # an observer only: one rollout, then the estimator over the recorded substeps
            v_before = self._v_end  # before this step's push: the IMU feels a shove as the acceleration it is
            rec = self.batch.rollout(cfg.decimation, control=seq, record=("qpos", "qvel"))
            targets = [q_des if self.latency_depth == 1 else self._substep_targets(k) for k in range(cfg.decimation)]
            self._own_substeps(v_before, np.stack(targets), rec["qpos"].swapaxes(0, 1), rec["qvel"].swapaxes(0, 1))
        else:
            for k in range(cfg.decimation):
                self.ctrl[:] = seq[:, k]
                v_before = self.qvel[:, :3].copy()
                self.batch.step()
                self._estimator_substep(v_before)
        self.torques = self._force.copy()
        self._v_end = self.qvel[:, :3].copy()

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
        if not self.fixed_command:
            again = (self.episode_length % self.command_every == 0) & ~done
            if again.any():
                ids = np.nonzero(again)[0]
                self.command[ids] = self.sample_commands(len(ids))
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
        contact = self.contacts
        foot_v = self.foot_velocities(s)
        terms["feet_slip"] = np.sum(np.sum(foot_v[:, :, :2] ** 2, axis=2) * contact, axis=1)
        lo, hi = soft_joint_limits(cfg.soft_dof_pos_limit)
        q = s["q"]
        terms["dof_pos_limits"] = np.sum(np.clip(q - hi, 0, None) + np.clip(lo - q, 0, None), axis=1)
        # feet air time: reward (t_air - target) at first contact, only with a moving command
        moving = ~self.standing()
        filt = contact | self.last_contacts
        self.last_contacts = contact.copy()
        first = (self.feet_air_time > 0) & filt
        self.feet_air_time += cfg.policy_dt
        air = np.sum((self.feet_air_time - cfg.air_time_target) * first, axis=1)
        terms["feet_air_time"] = air * moving
        self.feet_air_time *= ~filt
        # swing clearance: the highest point of each swing, rewarded at its touchdown
        height = s["feet"][:, :, 2] - robot.FOOT_RADIUS
        self.swing_apex = np.where(contact, self.swing_apex, np.maximum(self.swing_apex, height))
        apex = clearance_reward(self.swing_apex, self.clearance_target, cfg.clearance_sigma)
        terms["feet_clearance"] = np.sum(apex * first, axis=1) * moving
        self.swing_apex *= ~filt
        # trot: diagonal pairs (FR-HL, FL-HR) in phase, the two pairs in antiphase
        c = contact
        terms["trot"] = ((c[:, 0] == c[:, 3]).astype(float) + (c[:, 1] == c[:, 2]) + (c[:, 0] != c[:, 1])) / 3 * moving
        still = ~moving
        terms["stand_still"] = np.sum(s["qd"] ** 2, axis=1) * still
        terms["stand_drift"] = np.linalg.norm(v[:, :2], axis=1) * still
        terms["stand_feet"] = contact.mean(axis=1) * still  # the share of feet on the ground
        return terms

    def foot_velocities(self, s: dict) -> np.ndarray:
        """World velocities (N, 4, 3) of the foot centres: the base's, its rotation, and the legs' J(q) qd."""
        rel = np.cross(s["omega_body"][:, None, :], s["feet_body"]) + kinematics.foot_velocity(
            s["q"], s["qd"], self._shanks)
        v_world = np.einsum("nij,nj->ni", s["rot"], s["v_body"])
        return v_world[:, None, :] + np.einsum("nij,nkj->nki", s["rot"], rel)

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


__all__ = ["EnvConfig", "LeggedEnv", "Randomization", "REWARD_SCALES", "REWARD_SCALES_V2", "TASKS",
           "base_height_target", "clearance_reward", "latency_weights", "task"]
