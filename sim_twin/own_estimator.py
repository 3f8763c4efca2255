"""The project's own body-velocity estimate: the robot's filter, trusting only the feet that hold the ground.

Why: the Mini Cheetah's ``state_estimator`` trusts every foot as a stance foot under the SPI controller
(:mod:`sim_twin.estimator`), so its velocity averages to about zero while walking.  This estimate is what
``eat-deploy run`` computes from ``leg_control_data`` and ``microstrain`` itself, what the training
environment computes in every env at every physics step (``EnvConfig(estimator="own")``), and what
``eat-deploy replay estimate`` recomputes from a log: one class, batched over robots.

Per update (``dt``: the robot's 2 ms leg-data period in ``run``, the physics step in training):

1. **Orientation** from the IMU as the robot's ``VectorNavOrientationEstimator`` (first yaw removed).
2. **Contact** per foot (:mod:`sim_twin.contact`): the normal force from ``tau_est`` and the foot's
   height relative to the others, with hysteresis and a trust ramp.
3. **Leg odometry** per foot: the body velocity that foot implies if its contact point is at rest,
   ``v_i = R (rho (w_shank x u) - w x r_i - dr_i)``: the robot's ``-R (w x r_i + dr_i)`` (r_i = hip + p,
   dr_i = J(q) qd) plus the rolling of the foot sphere (radius rho) about its contact point, where
   ``w_shank`` is the shank's angular velocity (body rate plus the abad, hip and knee rates) and ``u`` the
   world's up axis in the body frame.  Without the rolling term a walking foot reads the body slower by
   the sphere's rolling speed (about 0.04 m/s at 1 m/s in the twin).
4. **A linear Kalman filter on the world velocity**, per axis: predicted with the accelerometer
   (``v += dt (aWorld - g)``, process noise ``dt 9.8/20 imu_process_noise_velocity``), corrected with the
   trusted feet's odometry (noise ``foot_sensor_noise_velocity`` per foot, divided by its trust): the
   velocity rows of the robot's filter (``KFParams``, Cheetah-Software's values) with data-dependent
   trust, so the variance is per robot.  A foot whose odometry is more than ``gate`` (plus three standard
   deviations) from the prediction is slipping and is not used this tick.  While every foot is gated out the
   accelerometer carries the estimate and the variance grows by the process noise, so the gate widens by
   itself.  A shove is a force, which the accelerometer sees: the twin's ``push`` and the training env's
   pushes are applied so that their IMU sees them too.  Held feet all gated out for longer than ``escape_s``
   means the estimate is off, not that they slip: the variance then grows by ``inflate`` per update until
   one fits.
5. **Position**: x, y integrate the velocity; z is the trunk's height above the trusted feet's centres
   (the robot's convention).

The robot's filter also has the four foot positions in its state; their rows carry the same leg
kinematics as the velocity rows, and keeping them would make each update a (3, 6, 6) covariance
recursion per robot: the robot's filter with one covariance shared by every robot already costs 175 µs an
update for one robot in NumPy, more than this whole update (docs/twin.md, "The own estimate", has the
costs).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim_twin import kinematics, robot
from sim_twin.contact import ContactDetector, ContactParams, normal_force
from sim_twin.estimator import CONTROLLER_DT, GRAVITY, Estimate, KFParams, _skew, quat_to_rot, quat_to_rpy
from sim_twin.kinematics import leg_trig

_P0 = 1.0  # initial velocity variance [(m/s)^2]: the first trusted feet set the estimate
_P_KNOWN = 0.01  # the variance of a start at a given velocity


@dataclass(frozen=True)
class OwnParams:
    """Everything the own estimate's behaviour depends on (defaults: docs/twin.md, "The own estimate")."""

    kf: KFParams = KFParams()
    contact: ContactParams = ContactParams()
    gate: float = 0.1  # a foot's odometry this far (plus 3 sigma) from the prediction is slipping [m/s]
    #: every held foot gated out for longer than this is a locked-out estimate, not a slip [s] ...
    escape_s: float = 0.2
    #: ... and then the variance grows by this factor per update until a foot fits the gate
    inflate: float = 1.2
    foot_radius: float = robot.FOOT_RADIUS


@dataclass
class OwnEstimate(Estimate):
    """The robot estimator's fields (``state_estimator_lcmt``, each (B, n)) and each foot's contact trust."""

    trust: np.ndarray = field(default_factory=lambda: np.zeros((1, 4)))


@dataclass
class Measurement:
    """What the sensors give one update, before the filter (each (N, ...), N = B or T x B rows)."""

    rot: np.ndarray  # body -> world (N, 3, 3)
    omega: np.ndarray  # body rates (N, 3)
    a_world: np.ndarray  # the body's acceleration, world (N, 3)
    force: np.ndarray  # each foot's normal force (N, 4)
    height: np.ndarray  # each foot along world up, from the trunk (N, 4)
    odo: np.ndarray  # each foot's odometry, world (N, 4, 3)

    def rows(self, sel: slice) -> Measurement:
        return Measurement(*(getattr(self, f)[sel] for f in ("rot", "omega", "a_world", "force", "height", "odo")))


class OwnEstimator:
    """The contact-aided velocity estimate for B robots (module docstring).

    ``hips`` (B, 4, 3) or (4, 3): abad pivots in the body frame; ``shanks`` (B, 4) or (4,).  The update is
    written for NumPy's per-call cost (``run`` calls it at 500 Hz for one robot): buffers are reused and
    every step is a handful of whole-array operations.
    """

    def __init__(self, hips: np.ndarray, shanks: np.ndarray, batch: int | None = None, dt: float = CONTROLLER_DT,
                 params: OwnParams = OwnParams(), controller_dt: float = CONTROLLER_DT) -> None:
        if dt <= 0:
            raise ValueError(f"estimator dt must be positive, got {dt}")
        hips, shanks = np.asarray(hips, dtype=np.float64), np.asarray(shanks, dtype=np.float64)
        batch = batch or (hips.shape[0] if hips.ndim == 3 else shanks.shape[0] if shanks.ndim == 2 else 1)
        self.batch, self.dt, self.params = batch, dt, params
        self.hips = np.broadcast_to(hips, (batch, 4, 3)).copy()
        self.shanks = np.broadcast_to(shanks, (batch, 4)).copy()
        self.contact = ContactDetector(batch, dt, params.contact)
        kf = params.kf
        self._q = dt * 9.8 / 20.0 * kf.imu_process_noise_velocity
        self._r = kf.foot_sensor_noise_velocity * controller_dt / dt  # sampled white noise: the robot's bandwidth
        self._w_shank = np.empty((batch, 4, 3))
        self._unyaw = np.tile(np.eye(3), (batch, 1, 1))  # rotation removing each robot's first yaw reading
        self._fresh = np.ones(batch, dtype=bool)
        self._any_fresh = True
        self.v_world = np.zeros((batch, 3))
        self.variance = np.full((batch, 1), _P0)
        self.position = np.zeros((batch, 3))
        self.rot = np.tile(np.eye(3), (batch, 1, 1))
        self.omega_body = np.zeros((batch, 3))
        self.weights = np.zeros((batch, 4))  # trust x slip gate: each foot's share of the last correction
        self._lost_s = np.zeros(batch)  # how long every held foot has been gated out [s]

    def reset(self, ids: np.ndarray | None = None, v_world: np.ndarray | None = None) -> None:
        """Back to the start-up state: zero velocity, or ``v_world`` (a training reset that throws the robot in
        moving: the robot's own start is at rest, where the estimate is right at once; the landing's odometry
        must not decide it), the next IMU reading's yaw zeroed again."""
        sel = slice(None) if ids is None else ids
        self.contact.reset(ids)
        self._fresh[sel] = True
        self._any_fresh = True
        self.v_world[sel] = 0.0 if v_world is None else v_world
        self.variance[sel] = _P0 if v_world is None else _P_KNOWN
        self._lost_s[sel] = 0.0
        self.position[sel] = 0.0
        self.weights[sel] = 0.0

    @property
    def trust(self) -> np.ndarray:
        """(B, 4) each foot's contact trust after the last update (before the slip gate)."""
        return self.contact.trust

    @property
    def accepted(self) -> np.ndarray:
        """(B, 4) the feet the last correction used (in contact and through the slip gate)."""
        return self.weights > 0.0

    def update_joints(self, quat, gyro, acc, q, qd, tau) -> None:
        """:meth:`update` for ``T`` consecutive updates at once, with the feet's p and v from the leg kinematics
        (the training environment: the physics substeps of one policy step).  Every argument is (T, B, n); the
        measurements of all T are computed in one pass (:meth:`measure`), then corrected in order."""
        t, b = np.shape(q)[0], self.batch
        q = np.reshape(q, (t * b, 12))
        qd = np.reshape(qd, (t * b, 12))
        shanks = np.tile(self.shanks, (t, 1))
        trig = leg_trig(q)
        m = self.measure(np.reshape(quat, (t * b, 4)), np.reshape(gyro, (t * b, 3)), np.reshape(acc, (t * b, 3)),
                         q, qd, np.reshape(tau, (t * b, 12)), kinematics.foot_position(q, shanks, trig),
                         kinematics.foot_velocity(q, qd, shanks, trig), trig)
        for k in range(t):
            self.correct(m.rows(slice(k * b, (k + 1) * b)))

    def update(self, quat, gyro, acc, q, qd, tau, p, v) -> None:
        """One update from an IMU sample (quat w, x, y, z; gyro [rad/s]; accelerometer [m/s^2], body frame)
        and one ``leg_control_data`` (q, qd, tau_est (B, 12); foot p, v in the hip frames (B, 4, 3) or (B, 12)),
        all float64 arrays.
        Results: :attr:`v_body`, :attr:`v_world`, :attr:`position`, :attr:`weights` (and :meth:`estimate`)."""
        self.correct(self.measure(quat, gyro, acc, q, qd, tau, p, v))

    def measure(self, quat, gyro, acc, q, qd, tau, p, v, trig=None) -> Measurement:
        """What one update measures, from the sensors alone (no filter state): orientation, the world
        acceleration, each foot's normal force, height and odometry (module docstring, steps 1-3).  Rows:
        B robots, or T x B (T updates of B robots, time-major), so a batch of updates costs one pass.  ``trig``:
        :func:`sim_twin.kinematics.leg_trig` of q, if already computed."""
        n = q.size // 12
        t = n // self.batch
        quat = quat.reshape(n, 4)
        q, qd, tau = q.reshape(n, 4, 3), qd.reshape(n, 4, 3), tau.reshape(n, 4, 3)
        if self._any_fresh:
            self._zero_yaw(quat[:self.batch])
        unyaw = self._unyaw if t == 1 else np.tile(self._unyaw, (t, 1, 1))
        hips, shanks = (self.hips, self.shanks) if t == 1 else (np.tile(self.hips, (t, 1, 1)),
                                                                  np.tile(self.shanks, (t, 1)))
        rot = unyaw @ quat_to_rot(quat)  # body -> world, the first yaw removed
        up = rot[:, 2]  # the world's up axis in body coordinates
        omega = gyro.reshape(n, 3)
        r = hips + p.reshape(n, 4, 3)  # the feet from the trunk's origin, body frame
        sin, cos = leg_trig(q.reshape(n, 12)) if trig is None else trig
        height = (r @ up[:, :, None])[:, :, 0]
        # each foot's odometry: the rolling sphere, minus the foot's motion relative to the trunk (module docstring)
        w_shank = self._w_shank if t == 1 else np.empty((n, 4, 3))
        w_shank[:, :, 0] = qd[:, :, 0]
        pitch = -(qd[:, :, 1] + qd[:, :, 2])  # hip and knee turn the shank about the leg plane's -y
        np.multiply(cos[:, :, 0], pitch, out=w_shank[:, :, 1])
        np.multiply(sin[:, :, 0], pitch, out=w_shank[:, :, 2])
        w_shank += omega[:, None, :]
        odo = self.params.foot_radius * (w_shank @ _skew(up)) + r @ _skew(omega) - v.reshape(n, 4, 3)
        a_world = (rot @ acc.reshape(n, 3, 1))[:, :, 0]
        a_world[:, 2] -= GRAVITY
        return Measurement(rot, omega, a_world, normal_force(sin, cos, tau, shanks), height,
                           odo @ rot.swapaxes(1, 2))

    def correct(self, m: Measurement) -> None:
        """The filter's half of one update (steps 2, 4, 5): contact, predict, slip gate, correct, integrate."""
        prm = self.params
        trust = self.contact.update(m.force, m.height)
        odo = m.odo
        vw = self.v_world + self.dt * m.a_world
        var = self.variance + self._q
        err = odo[:, :, :2] - vw[:, None, :2]
        limit = prm.gate + 3.0 * np.sqrt(var)
        w = trust * ((err * err).sum(axis=2) < limit * limit)
        total = w.sum(axis=1, keepdims=True)
        lost = (total[:, 0] == 0.0) & (trust.max(axis=1) >= 1.0)  # feet that hold the ground, every one gated out
        self._lost_s = (self._lost_s + self.dt) * lost
        if self._lost_s.max() > prm.escape_s:  # locked out (the estimate is off): widen the gate until one fits
            var = np.where((self._lost_s > prm.escape_s)[:, None], var * prm.inflate, var)
        info = total / self._r
        gain = var * info / (1.0 + var * info)
        mean = (w[:, None, :] @ odo)[:, 0] / np.maximum(total, 1e-12)
        self.v_world = vw + gain * (mean - vw)
        self.variance = var - gain * var
        self.position += self.dt * self.v_world
        self.rot, self.omega_body, self.weights, self._height = m.rot, m.omega, w, m.height

    @property
    def v_body(self) -> np.ndarray:
        """(B, 3) the last update's velocity in the body frame (computed when read: the env reads it once a policy
        step, after four updates)."""
        return (self.v_world[:, None, :] @ self.rot)[:, 0]

    def _zero_yaw(self, quat: np.ndarray) -> None:
        """The robot's orientation estimator removes the first reading's yaw: so does this one."""
        fresh = np.nonzero(self._fresh)[0]
        yaw = quat_to_rpy(quat[fresh])[:, 2]
        c, s = np.cos(yaw), np.sin(yaw)
        self._unyaw[fresh] = np.stack([np.stack([c, s, 0 * c], 1), np.stack([-s, c, 0 * c], 1),
                                       np.stack([0 * c, 0 * c, 1 + 0 * c], 1)], 1)
        self._fresh[fresh] = False
        self._any_fresh = False

    def estimate(self) -> OwnEstimate:
        """The last update as ``state_estimator`` fields: z is the trunk's height above the trusted feet's centres
        (the robot's convention), x and y the integrated velocity."""
        w, total = self.weights, self.weights.sum(axis=1)
        position = self.position.copy()
        stance = total > 0.0
        position[stance, 2] = -(w * self._height).sum(axis=1)[stance] / total[stance]
        rot = self.rot
        quat = rot_to_quat(rot)
        return OwnEstimate(position=position, v_world=self.v_world.copy(), v_body=self.v_body.copy(),
                           rpy=rot_to_rpy(rot), omega_body=self.omega_body.copy(),
                           omega_world=(rot @ self.omega_body[:, :, None])[:, :, 0], quat=quat,
                           trust=self.trust.copy())


def rot_to_rpy(rot: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (roll, pitch, yaw) of body-to-world rotations (B, 3, 3), as ``ori::quatToRPY``."""
    return np.stack([np.arctan2(rot[:, 2, 1], rot[:, 2, 2]), np.arcsin(np.clip(-rot[:, 2, 0], -1.0, 1.0)),
                     np.arctan2(rot[:, 1, 0], rot[:, 0, 0])], axis=1)


def rot_to_quat(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions (B, 4) w, x, y, z of rotations (B, 3, 3) (trace method, w >= 0)."""
    w = np.sqrt(np.maximum(1.0 + rot[:, 0, 0] + rot[:, 1, 1] + rot[:, 2, 2], 1e-12)) / 2.0
    q = np.stack([w, (rot[:, 2, 1] - rot[:, 1, 2]) / (4 * w), (rot[:, 0, 2] - rot[:, 2, 0]) / (4 * w),
                  (rot[:, 1, 0] - rot[:, 0, 1]) / (4 * w)], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)




def imu_sample(m: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(unit quat, gyro, accelerometer) in float64 from a decoded ``microstrain_lcmt``; None when a value is not
    finite or the quaternion is far from unit length (not an orientation at all)."""
    quat, omega, acc = (np.asarray(m[k], dtype=np.float64) for k in ("quat", "omega", "acc"))
    norm = float(np.sqrt(quat @ quat))
    if not (0.5 < norm < 1.5 and np.isfinite(omega).all() and np.isfinite(acc).all()):
        return None
    return quat / norm, omega, acc


class StreamEstimate:
    """The own estimate of one robot fed with its LCM stream, as ``eat-deploy run`` and ``replay estimate`` do.

    Each accepted ``leg_control_data`` is one update, with the latest accepted ``microstrain`` sample (the
    robot's IMU runs at 1 kHz, its legs at 500 Hz); before the first IMU sample nothing is updated.  The
    messages are the decoded fields of :mod:`lcm_types.fast` as sent, joint offsets not removed, so a log
    replays to the same numbers.  A message with non-finite values, or an IMU quaternion far from unit
    length, is refused (``on_*`` returns False).
    """

    def __init__(self, hips: np.ndarray, shanks: np.ndarray, params: OwnParams = OwnParams()) -> None:
        self.estimator = OwnEstimator(hips, shanks, batch=1, params=params)
        self.imu: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.updates = 0

    def on_imu(self, m: dict[str, np.ndarray]) -> bool:
        """Take a decoded ``microstrain_lcmt``; False if it is unusable (:func:`imu_sample`)."""
        sample = imu_sample(m)
        if sample is not None:
            self.imu = sample
        return sample is not None

    def on_leg(self, m: dict[str, np.ndarray]) -> bool:
        """One update from a decoded ``leg_control_data_lcmt``; False without an IMU sample yet, or if unusable."""
        if self.imu is None:
            return False
        fields = [np.asarray(m[k], dtype=np.float64) for k in ("q", "qd", "tau_est", "p", "v")]
        if not all(np.isfinite(f).all() for f in fields):
            return False
        self.estimator.update(*self.imu, *fields)
        self.updates += 1
        return True

    @property
    def v_body(self) -> np.ndarray:
        return self.estimator.v_body[0]

    @property
    def position(self) -> np.ndarray:
        return self.estimator.position[0]

    def fields(self) -> dict[str, np.ndarray]:
        """The last update as ``state_estimator_lcmt`` fields (p, vWorld, vBody, rpy, omegaBody, omegaWorld, quat)."""
        e = self.estimator.estimate()
        return {"p": e.position[0], "vWorld": e.v_world[0], "vBody": e.v_body[0], "rpy": e.rpy[0],
                "omegaBody": e.omega_body[0], "omegaWorld": e.omega_world[0], "quat": e.quat[0]}


__all__ = ["Measurement", "OwnEstimate", "OwnEstimator", "OwnParams", "StreamEstimate", "imu_sample", "rot_to_quat",
           "rot_to_rpy"]
