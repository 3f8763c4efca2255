"""Domain randomisation of the training env: one config of documented ranges, and the draws.

:class:`Randomization` holds every range; ``Randomization()`` is the legged_gym set the bundled
experts were trained with (friction, trunk mass, pushes), :meth:`Randomization.v2` adds what a
real Mini Cheetah differs by (actuation latency, motor strength, gains, the knee-gain question,
joint offsets, IMU errors, where the payload sits).  :meth:`Randomization.noisy` doubles every
amplitude (the EAT paper's "noisy" evaluation setting): a range (lo, hi) becomes
(c - 2a, c + 2a) about its centre c, floored where a quantity cannot go below a bound.

What is drawn when:

* per env, at construction (model fields): ground friction, added mass and its position;
* per episode, at each reset (:func:`draw_episode`): latency, motor strength, kp/kd scale, knee
  gain, joint offsets, IMU biases;
* per step: IMU noise, pushes (every ``push_interval_s``).

A degenerate range (lo == hi, or amplitude 0) draws nothing from the random stream, so the
default config reproduces the bundled experts' episodes bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import mujoco
import numpy as np

from sim_twin import robot

#: lower bounds that doubling must not cross (a physical quantity that cannot go below them)
FLOORS = {"friction": 0.05, "latency_s": 0.0, "motor_strength": 0.1, "kp_scale": 0.1, "kd_scale": 0.1,
          "knee_gain": 0.1}
#: fields that are (lo, hi) ranges; the other float fields are symmetric amplitudes U(-a, a)
RANGES = ("friction", "added_mass", "latency_s", "motor_strength", "kp_scale", "kd_scale", "knee_gain")
AMPLITUDES = ("push_vel", "joint_offset", "gyro_bias", "gravity_tilt", "gyro_noise", "gravity_noise")
#: knee joints in the robot order (abad, hip, knee per leg)
KNEE = np.array([j % 3 == 2 for j in range(robot.NUM_JOINTS)])


@dataclass(frozen=True)
class Randomization:
    """Domain randomisation ranges (docs/experts.md, "Randomisation", has the table with sources)."""

    #: ground friction (the ground geom has priority: the foot-ground value); legged_gym's range
    friction: tuple[float, float] = (0.5, 1.25)
    #: kg added to the trunk; legged_gym's range
    added_mass: tuple[float, float] = (-1.0, 1.0)
    #: where the added mass sits: half-ranges (x, y, z) of its offset from the trunk CoM [m]
    payload_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    push_interval_s: float = 15.0
    #: every push_interval_s the base xy velocity is set to U(-v, v) [m/s] (legged_gym push_robots)
    push_vel: float = 1.0
    #: actuation latency [s]: a new PD target takes effect this long after the policy tick
    latency_s: tuple[float, float] = (0.0, 0.0)
    #: factor on the whole actuation law's output, per joint (motor torque constant)
    motor_strength: tuple[float, float] = (1.0, 1.0)
    #: factor on the commanded kp, and on kd, per robot
    kp_scale: tuple[float, float] = (1.0, 1.0)
    kd_scale: tuple[float, float] = (1.0, 1.0)
    #: factor on the knee's kp and kd together, per robot (docs/robot.md, knee-gain question)
    knee_gain: tuple[float, float] = (1.0, 1.0)
    #: constant per episode and joint added to the observed q [rad]
    joint_offset: float = 0.0
    #: constant per episode added to the observed body rates [rad/s] (per axis)
    gyro_bias: float = 0.0
    #: constant per episode tilt of the observed gravity vector about body x and y [rad]
    gravity_tilt: float = 0.0
    #: per-step Gaussian noise (std) on the observed body rates [rad/s] and gravity vector
    gyro_noise: float = 0.0
    gravity_noise: float = 0.0
    enabled: bool = True

    @classmethod
    def v2(cls) -> Randomization:
        """The transfer ranges of task v2 (each with its source in docs/experts.md)."""
        return cls(
            payload_offset=(0.05, 0.02, 0.02),
            push_interval_s=8.0,
            push_vel=0.5,
            latency_s=(0.0, 0.02),
            motor_strength=(0.9, 1.1),
            kp_scale=(0.8, 1.2),
            kd_scale=(0.7, 1.3),
            knee_gain=(1.0, 2.4),
            joint_offset=0.03,
            gyro_bias=0.02,
            gravity_tilt=0.035,
            gyro_noise=0.05,
            gravity_noise=0.02,
        )

    def noisy(self) -> Randomization:
        """Every amplitude doubled (ranges about their centre, floored by :data:`FLOORS`)."""
        def wide(name: str, r: tuple[float, float]) -> tuple[float, float]:
            c, a = (r[0] + r[1]) / 2, (r[1] - r[0]) / 2
            lo = c - 2 * a
            return (max(lo, FLOORS[name]) if name in FLOORS else lo, c + 2 * a)

        changes = {n: wide(n, getattr(self, n)) for n in RANGES}
        changes.update({n: 2 * getattr(self, n) for n in AMPLITUDES})
        changes["payload_offset"] = tuple(2 * a for a in self.payload_offset)
        return replace(self, **changes)

    @classmethod
    def off(cls) -> Randomization:
        return cls(enabled=False, push_vel=0.0)

    @property
    def max_latency_s(self) -> float:
        return float(self.latency_s[1]) if self.enabled else 0.0


def uniform(rng: np.random.Generator, lo: float, hi: float, shape) -> np.ndarray:
    """U(lo, hi); a degenerate range is its value and draws nothing from ``rng``."""
    if lo == hi:
        return np.full(shape, float(lo))
    return rng.uniform(lo, hi, shape)


@dataclass
class EpisodeDraw:
    """What one reset draws for k robots."""

    latency_s: np.ndarray  # (k,)
    strength: np.ndarray  # (k, 12)
    kp_scale: np.ndarray  # (k, 12): kp_scale x knee gain
    kd_scale: np.ndarray  # (k, 12)
    joint_offset: np.ndarray  # (k, 12)
    gyro_bias: np.ndarray  # (k, 3)
    gravity_tilt: np.ndarray  # (k, 2): about body x, y


def draw_episode(r: Randomization, rng: np.random.Generator, k: int) -> EpisodeDraw:
    """The per-episode draws for k robots (identity when randomisation is off)."""
    if not r.enabled:
        r = Randomization()  # the per-episode ranges of the default config are all degenerate
    knee = uniform(rng, *r.knee_gain, (k, 1))
    knee12 = np.where(KNEE, knee, 1.0)
    return EpisodeDraw(
        latency_s=uniform(rng, *r.latency_s, k),
        strength=uniform(rng, *r.motor_strength, (k, robot.NUM_JOINTS)),
        kp_scale=uniform(rng, *r.kp_scale, (k, 1)) * knee12,
        kd_scale=uniform(rng, *r.kd_scale, (k, 1)) * knee12,
        joint_offset=uniform(rng, -r.joint_offset, r.joint_offset, (k, robot.NUM_JOINTS)),
        gyro_bias=uniform(rng, -r.gyro_bias, r.gyro_bias, (k, 3)),
        gravity_tilt=uniform(rng, -r.gravity_tilt, r.gravity_tilt, (k, 2)),
    )


def tilt(gravity: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """The gravity vectors (N, 3) rotated by the rotation vectors (ax, ay, 0) (N, 2 given) [rad] (Rodrigues)."""
    axis = np.concatenate([angles, np.zeros((len(angles), 1))], axis=1)
    theta = np.linalg.norm(axis, axis=1, keepdims=True)
    safe = np.where(theta > 0, theta, 1.0)
    u = axis / safe
    cos, sin = np.cos(theta), np.sin(theta)
    return gravity * cos + np.cross(u, gravity) * sin + u * np.sum(u * gravity, axis=1, keepdims=True) * (1 - cos)


def add_point_mass(m: mujoco.MjModel, body: int, mass: float, offset: np.ndarray) -> None:
    """Add ``mass`` kg at ``offset`` (body frame, from the body's CoM) to ``body``: mass, CoM and inertia.

    The inertia about the new CoM is the body's (parallel axis) plus the point mass's; a negative mass
    removes a point mass there.  With a zero offset only the mass changes (a point at the CoM adds no
    inertia about it), the legged_gym treatment.
    """
    offset = np.asarray(offset, dtype=np.float64)
    m0 = float(m.body_mass[body])
    if not np.any(offset):
        m.body_mass[body] = m0 + mass
        return
    m1 = m0 + mass
    c0 = m.body_ipos[body].copy()
    p = c0 + offset
    c1 = (m0 * c0 + mass * p) / m1
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.body_iquat[body])
    rot = rot.reshape(3, 3)
    inertia = rot @ np.diag(m.body_inertia[body]) @ rot.T  # about c0, body frame

    def shift(mass_: float, r: np.ndarray) -> np.ndarray:
        return mass_ * (np.dot(r, r) * np.eye(3) - np.outer(r, r))

    total = inertia + shift(m0, c0 - c1) + shift(mass, p - c1)
    values, vectors = np.linalg.eigh(total)
    if np.linalg.det(vectors) < 0:
        vectors[:, 0] = -vectors[:, 0]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, vectors.flatten())
    m.body_mass[body] = m1
    m.body_ipos[body] = c1
    m.body_inertia[body] = values
    m.body_iquat[body] = quat
