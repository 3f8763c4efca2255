"""One simulated Mini Cheetah: MuJoCo physics, the robot's actuation, the robot's sensors.

:class:`Twin` knows nothing about LCM (that is :mod:`sim_twin.server`).  It evaluates the
actuation law at *every physics step* from the latest command (after an optional command
latency), and reports readings with the robot's semantics (see :class:`RobotState`).

``estimator`` chooses what the body-state fields of :meth:`Twin.state` (``state_estimator`` on LCM)
hold: ``"robot"``, the robot's own estimate (:mod:`sim_twin.estimator`, updated at every controller tick
from the twin's IMU sample and joint readings), or ``"cheater"``, ground truth (Cheetah-Software's
cheater mode).

Perturbations of the robot (the reality-gap evaluation, ``eat-deploy eval --perturb``), each a parameter
of the part that owns it: ``latency_s`` (here), the actuator's gain scales (:class:`ActuatorParams`),
the ground (:class:`Terrain`: friction, rough, sill), ``payload_kg`` at ``payload_offset`` from the trunk's
CoM (:func:`sim_twin.randomization.add_point_mass`, as the training env adds mass), ``imu_tilt`` (the IMU
mounted tilted: every orientation, rate and acceleration reading is in the tilted frame) and
``joint_offset`` (encoder zero errors added to every joint-angle reading, the estimator's included).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from sim_twin import estimator as robot_estimator
from sim_twin import kinematics, robot
from sim_twin.actuation import DEFAULT_PARAMS, ActuatorParams, NativePD
from sim_twin.embodiment import STOCK, Embodiment
from sim_twin.model import FOOT_GEOMS, TRUNK_GEOM, build_spec
from sim_twin.policy_io import projected_gravity
from sim_twin.randomization import add_point_mass
from sim_twin.terrain import FLAT, Terrain, add_relief

#: a tilt beyond this (angle between body z and world z) counts as a fall [rad]
FALL_TILT = 1.0
#: physics step of the twin [s]: 4 kHz, so MuJoCo evaluates the PD 8x per controller tick,
#: closer to the motor boards' own fast PD loop than one evaluation per tick
TWIN_DT = 0.00025
#: the robot's controller / SPI tick [s]: commands are taken and the torque window refreshed
CONTROL_TICK = 0.002
#: how long a shove (:meth:`Twin.push`) pushes [s]
PUSH_S = 0.05
#: what ``state_estimator`` carries unless told otherwise: what the robot publishes (docs/twin.md); ``run``
#: observes its own velocity estimate, not this one
DEFAULT_ESTIMATOR = "robot"


@dataclass
class JointCommand:
    """What the spine boards apply: tau = tau_ff + kp (q_des - q) + kd (qd_des - qd)."""

    q_des: np.ndarray = field(default_factory=lambda: np.zeros(robot.NUM_JOINTS))
    qd_des: np.ndarray = field(default_factory=lambda: np.zeros(robot.NUM_JOINTS))
    kp: np.ndarray = field(default_factory=lambda: np.zeros(robot.NUM_JOINTS))
    kd: np.ndarray = field(default_factory=lambda: np.zeros(robot.NUM_JOINTS))
    tau_ff: np.ndarray = field(default_factory=lambda: np.zeros(robot.NUM_JOINTS))
    enabled: bool = False

    @classmethod
    def spi_debug(cls, q_des, kp, kd) -> JointCommand:
        """A ``spi_debug_cmd`` as MiniCheetahSpi_Controller applies it: qd_des and tau_ff are 0."""
        f = lambda v: np.asarray(v, dtype=np.float64).reshape(robot.NUM_JOINTS).copy()  # noqa: E731
        z = np.zeros(robot.NUM_JOINTS)
        return cls(q_des=f(q_des), qd_des=z, kp=f(kp), kd=f(kd), tau_ff=z.copy(), enabled=True)


@dataclass(frozen=True)
class SensorNoise:
    """Seeded Gaussian sensor noise (standard deviations); Cheetah-Software sim defaults."""

    gyro: float = 0.005
    acc: float = 0.005
    quat: float = 0.003
    joint_q: float = 0.0
    joint_qd: float = 0.0


@dataclass
class RobotState:
    """Readings with the robot's semantics (what leg_control_data / state_estimator carry)."""

    q: np.ndarray
    qd: np.ndarray
    p: np.ndarray  # (12,) foot positions in the hip frames, leg formula
    v: np.ndarray  # (12,) foot velocities J(q) qd
    tau_est: np.ndarray  # command-derived torque estimate, unclamped (as on the Mini Cheetah)
    position: np.ndarray  # world position, start xy and yaw removed
    v_world: np.ndarray
    v_body: np.ndarray
    rpy: np.ndarray
    omega_body: np.ndarray
    omega_world: np.ndarray
    quat: np.ndarray  # (w, x, y, z), start yaw removed
    acc: np.ndarray  # IMU accelerometer [m/s^2], body frame


def quat_to_rpy(q: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (roll, pitch, yaw) of a (w, x, y, z) quaternion, as ``ori::quatToRPY``."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(min(1.0, max(-1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class Twin:
    """A Mini Cheetah in MuJoCo that behaves like the robot at the joint and sensor level."""

    def __init__(
        self,
        embodiment: Embodiment = STOCK,
        terrain: Terrain = FLAT,
        dt: float = TWIN_DT,
        latency_s: float = 0.0,
        noise: SensorNoise | None = None,
        seed: int = 0,
        actuator: ActuatorParams = DEFAULT_PARAMS,
        joint_damping: float | np.ndarray | None = None,
        joint_friction: float | np.ndarray | None = None,
        fixed_base: bool = False,
        estimator: str = DEFAULT_ESTIMATOR,
        payload_kg: float = 0.0,
        payload_offset: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
        imu_tilt: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
        joint_offset: float | np.ndarray = 0.0,
    ) -> None:
        """``fixed_base``: the trunk held on a stand, feet clear (sim_twin.model.build_spec).
        ``estimator``: ``"robot"`` or ``"cheater"`` (module docstring).
        ``payload_kg`` / ``payload_offset``: a point mass on the trunk, offset (x, y, z) from its CoM [m].
        ``imu_tilt``: rotation vector (roll, pitch, yaw axes) [rad] of the IMU's mounting error.
        ``joint_offset``: added to every joint-angle reading [rad] (a number, or 12)."""
        self.estimator = robot_estimator.check_kind(estimator)
        self.payload_kg = float(payload_kg)
        self.payload_offset = np.asarray(payload_offset, dtype=np.float64).reshape(3).copy()
        if self.payload_kg < 0:
            raise ValueError(f"payload must be >= 0 kg, got {self.payload_kg}")
        self.imu_tilt = np.asarray(imu_tilt, dtype=np.float64).reshape(3).copy()
        self.joint_offset = np.broadcast_to(np.asarray(joint_offset, dtype=np.float64), (robot.NUM_JOINTS,)).copy()
        self._imu_frame = _tilt_quat(self.imu_tilt)  # body -> IMU rotation (identity when untilted)
        self._imu_rot = _rotation(self._imu_frame)
        self._tilted = bool(np.any(self.imu_tilt))
        self.fixed_base = fixed_base
        self.joint_damping = joint_damping
        self.joint_friction = joint_friction
        self.dt = dt
        self.latency_s = latency_s
        self.noise = noise
        self.actuator = actuator
        self.rng = np.random.default_rng(seed)
        self.embodiment = embodiment
        self.terrain = terrain
        self._pending: collections.deque[tuple[float, JointCommand]] = collections.deque()
        self._build()
        self.reset()

    # --- model -------------------------------------------------------------------------
    def _build(self) -> None:
        spec = build_spec(self.embodiment, self.terrain.ground(), self.dt, fixed_base=self.fixed_base)
        relief = add_relief(spec, self.terrain)
        self.model = spec.compile()
        if self.payload_kg:
            add_point_mass(self.model, self.model.body("trunk").id, self.payload_kg, self.payload_offset)
        if self.joint_damping is not None:  # identified values (calibration/), else MiniCheetah.h
            self.model.dof_damping[6:] = self.joint_damping
        if self.joint_friction is not None:
            self.model.dof_frictionloss[6:] = self.joint_friction
        self.data = mujoco.MjData(self.model)
        self._shanks = self.embodiment.shanks
        self._trunk_geom = self.model.geom(TRUNK_GEOM).id
        self._ground = {self.model.geom(n).id for n in ("floor", "platform", *relief) if _has_geom(self.model, n)}
        self._foot_geoms = [self.model.geom(n).id for n in FOOT_GEOMS]
        self._acc_adr = self.model.sensor("imu_acc").adr[0]
        self._imu_adr = self.model.sensor("imu_quat").adr[0]
        self._imu_late_adr = self.model.sensor("imu_quat_late").adr[0]
        self._control_every = max(1, round(CONTROL_TICK / self.dt))
        self._trunk_body = self.model.body("trunk").id
        self._mass = float(mujoco.mj_getTotalmass(self.model))
        self._pd = NativePD(self.model, self.actuator)

    def set_embodiment(self, e: Embodiment) -> None:
        """Rebuild the robot with another shape and reset it."""
        self.embodiment = e
        self._build()
        self.reset()

    def set_terrain(self, terrain: Terrain) -> None:
        self.terrain = terrain
        self._build()
        self.reset()

    def reset(self, keyframe: str = "default", qpos: np.ndarray | None = None) -> None:
        """Back to a keyframe (``default`` pose standing, or ``stand``); legs disabled."""
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.model.key(keyframe).id)
        if qpos is not None:
            self.data.qpos[:] = qpos
        mujoco.mj_forward(self.model, self.data)
        self.command = JointCommand()
        self._apply(self.command)
        self._pending.clear()
        self._push_force: np.ndarray | None = None
        self._push_left = 0.0
        self.physics_steps = 0
        # the hardware's orientation estimator zeroes the first yaw reading; the position
        # estimate starts at the start point
        self._yaw0 = quat_to_rpy(self.data.qpos[3:7])[2]
        self._unyaw = _yaw_quat(-self._yaw0)
        self._unyaw_rot = _rotation(self._unyaw)
        x0, y0 = self.data.qpos[:2]
        self._pos0 = self._unyaw_rot @ np.array([x0, y0, 0.0])  # the start point, estimator frame
        self._imu_samples: dict[bool, tuple[int, np.ndarray]] = {}  # late -> (physics step, sample)
        self._start_estimator()

    # --- the robot's state estimator ---------------------------------------------------------
    def set_estimator(self, kind: str) -> None:
        """Switch what :meth:`state` reports (``"robot"`` or ``"cheater"``); a robot estimator starts afresh."""
        self.estimator = robot_estimator.check_kind(kind)
        self._start_estimator()

    def _start_estimator(self) -> None:
        """A fresh estimator, as at the robot's start-up, updated once from the current readings."""
        self._estimate = None
        if self.estimator != "robot":
            self._robot_estimator = None
            return
        self._robot_estimator = robot_estimator.StateEstimator(
            self.embodiment.hip_positions(), self.embodiment.shanks, dt=self._control_every * self.dt)
        self._estimator_tick()

    def _estimator_tick(self) -> None:
        """One controller tick of the robot's estimator: this instant's IMU sample and joint readings."""
        imu = self.imu()
        d, noise = self.data, self.noise
        q, qd = d.qpos[7:] + self.joint_offset, d.qvel[6:].copy()
        if noise is not None:
            q += self.rng.normal(0.0, noise.joint_q, 12)
            qd += self.rng.normal(0.0, noise.joint_qd, 12)
        p, v = kinematics.foot_state(q, qd, self._shanks)
        est = self._robot_estimator.update_legs(imu[:4], imu[7:10], imu[10:], p, v)
        self._estimate = {k: val[0].copy() for k, val in vars(est).items()}

    # --- commands ------------------------------------------------------------------------
    def set_command(self, command: JointCommand) -> None:
        """Apply ``command`` from the next controller tick (after the configured latency)."""
        self._pending.append((self.data.time + self.latency_s, command))

    def _apply(self, c: JointCommand) -> None:
        self.command = c
        self._tau_bias = c.tau_ff + c.kp * c.q_des + c.kd * c.qd_des
        self._pd.set_command(c.q_des, c.qd_des, c.kp, c.kd, c.tau_ff, enabled=c.enabled)

    def push(self, dv_world: np.ndarray) -> None:
        """A shove, world frame [m/s]: for :data:`PUSH_S` the force on the trunk that adds ``dv_world`` to the velocity
        of the whole robot (its total mass), as a hand does.  A velocity set directly would be invisible to the IMU,
        whose accelerometer feels a real shove."""
        self._push_force = self._mass * np.asarray(dv_world, dtype=np.float64) / PUSH_S
        self._push_left = PUSH_S

    # --- physics ---------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps.

        MuJoCo evaluates the PD law at every physics step (:class:`NativePD`); at each
        controller tick (2 ms, as the robot) the latest due command is taken and the
        speed-dependent torque window and soft stops are refreshed.
        """
        d, every = self.data, self._control_every
        while n > 0:
            if self.physics_steps % every == 0:
                due = None
                while self._pending and self._pending[0][0] <= d.time + 1e-9:
                    due = self._pending.popleft()[1]
                if due is not None:
                    self._apply(due)
                self._pd.update(d)
            k = min(n, every - self.physics_steps % every)
            if self._push_left > 0.0:
                d.xfrc_applied[self._trunk_body, :3] = self._push_force
                self._push_left -= k * self.dt
            elif self._push_force is not None:
                d.xfrc_applied[self._trunk_body, :3] = 0.0
                self._push_force = None
            mujoco.mj_step(self.model, d, nstep=k)
            self.physics_steps += k
            n -= k
            if self._robot_estimator is not None and self.physics_steps % every == 0:
                self._estimator_tick()

    @property
    def time(self) -> float:
        return float(self.data.time)

    # --- readings ----------------------------------------------------------------------------
    def state(self) -> RobotState:
        """Everything the robot would publish now, with its frames and conventions."""
        d, noise = self.data, self.noise
        q, qd = d.qpos[7:] + self.joint_offset, d.qvel[6:].copy()
        omega_body = d.qvel[3:6].copy()
        acc = d.sensordata[self._acc_adr:self._acc_adr + 3].copy()
        quat = np.empty(4)
        mujoco.mju_mulQuat(quat, self._unyaw, d.qpos[3:7])
        if self._tilted:  # what a tilted IMU reports: its own frame's orientation, rates and acceleration
            quat = _quat_mul(quat, self._imu_frame)
            omega_body = self._imu_rot.T @ omega_body
            acc = self._imu_rot.T @ acc
        if noise is not None:
            q += self.rng.normal(0.0, noise.joint_q, 12)
            qd += self.rng.normal(0.0, noise.joint_qd, 12)
            quat += self.rng.normal(0.0, noise.quat, 4)
            quat /= np.linalg.norm(quat)
            omega_body += self.rng.normal(0.0, noise.gyro, 3)
            acc += self.rng.normal(0.0, noise.acc, 3)
        rot = _rotation(quat)
        v_world = self._unyaw_rot @ d.qvel[:3]
        c = self.command
        # tau_ff + kp (q_des - q) + kd (qd_des - qd), the constant part cached per command
        tau_est = self._tau_bias - c.kp * q - c.kd * qd if c.enabled else np.zeros(12)
        p, v = kinematics.foot_state(q, qd, self._shanks)
        est = self._estimate
        if est is not None:  # the robot's estimate at the last controller tick
            return RobotState(q=q, qd=qd, p=np.array(p), v=np.array(v), tau_est=tau_est, acc=acc,
                              position=est["position"], v_world=est["v_world"], v_body=est["v_body"],
                              rpy=est["rpy"], omega_body=est["omega_body"], omega_world=est["omega_world"],
                              quat=est["quat"])
        return RobotState(
            q=q,
            qd=qd,
            p=np.array(p),
            v=np.array(v),
            tau_est=tau_est,
            position=self.true_position(),
            v_world=v_world,
            v_body=rot.T @ v_world,
            rpy=quat_to_rpy(quat),
            omega_body=omega_body,
            omega_world=rot @ omega_body,
            quat=quat,
            acc=acc,
        )

    def imu(self, late: bool = False) -> np.ndarray:
        """One MicroStrain sample in its message's order (13,): quat (w, x, y, z), rpy, body rates
        [rad/s], accelerometer [m/s^2].

        MuJoCo's IMU sensors are read at one instant, the state before the last physics step
        (as after any ``mj_step``); one slice of ``sensordata`` holds quat, rates and acc.
        ``late``: the sample of one IMU period (``robot.IMU_PERIOD``) ago, from the delayed copies.
        One instant has one sample: a second read at the same physics step returns the same noisy
        values (the estimator and the ``microstrain`` channel see the same sample).
        """
        cached = self._imu_samples.get(late)
        if cached is not None and cached[0] == self.physics_steps:
            return cached[1].copy()
        adr = self._imu_late_adr if late else self._imu_adr
        s = self.data.sensordata[adr:adr + 10]
        out = np.empty(13)
        out[:4] = s[:4]
        out[7:] = s[4:]
        if self._tilted:
            out[:4] = _quat_mul(out[:4], self._imu_frame)
            out[7:10] = self._imu_rot.T @ out[7:10]
            out[10:] = self._imu_rot.T @ out[10:]
        if self.noise is not None:
            out[:4] += self.rng.normal(0.0, self.noise.quat, 4)
            out[:4] /= np.linalg.norm(out[:4])
            out[7:10] += self.rng.normal(0.0, self.noise.gyro, 3)
            out[10:] += self.rng.normal(0.0, self.noise.acc, 3)
        out[4:7] = quat_to_rpy(out[:4])
        self._imu_samples[late] = (self.physics_steps, out)
        return out.copy()

    # --- ground truth --------------------------------------------------------------------------
    @property
    def base_position(self) -> np.ndarray:
        """World position of the trunk (ground truth, not yaw-zeroed)."""
        return self.data.qpos[:3].copy()

    def true_position(self) -> np.ndarray:
        """Ground truth in the estimator's frame: the trunk's position from the start point, start yaw zeroed [m]."""
        return self._unyaw_rot @ self.data.qpos[:3] - self._pos0

    def trunk_contact(self) -> bool:
        d = self.data
        for i in range(d.ncon):
            g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
            if self._trunk_geom in (g1, g2) and (g1 in self._ground or g2 in self._ground):
                return True
        return False

    def fallen(self) -> bool:
        """Trunk on the ground, or tilted beyond ``FALL_TILT``."""
        up = -projected_gravity(self.data.qpos[3:7])[2]
        return self.trunk_contact() or up < np.cos(FALL_TILT)

    def with_params(self, **kw) -> Twin:
        """A fresh twin with the same shape and terrain and some parameters replaced."""
        args = dict(embodiment=self.embodiment, terrain=self.terrain, dt=self.dt, latency_s=self.latency_s,
                    noise=self.noise, actuator=self.actuator, joint_damping=self.joint_damping,
                    joint_friction=self.joint_friction, estimator=self.estimator, payload_kg=self.payload_kg,
                    payload_offset=self.payload_offset, imu_tilt=self.imu_tilt, joint_offset=self.joint_offset)
        args.update(kw)
        return Twin(**args)


def _has_geom(model: mujoco.MjModel, name: str) -> bool:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def _tilt_quat(rotvec: np.ndarray) -> np.ndarray:
    """The unit quaternion (w, x, y, z) of a rotation vector [rad]."""
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    angle = float(np.linalg.norm(rotvec))
    if angle > 0:
        mujoco.mju_axisAngle2Quat(quat, np.asarray(rotvec, dtype=np.float64) / angle, angle)
    return quat


def _rotation(quat: np.ndarray) -> np.ndarray:
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


__all__ = ["DEFAULT_ESTIMATOR", "JointCommand", "RobotState", "SensorNoise", "Twin", "quat_to_rpy", "replace"]
