"""The Mini Cheetah's own state estimator, batched over robots: what ``state_estimator`` carries on the robot.

On the robot (Cheetah-Software, ``robot/src/RobotRunner.cpp``, not in cheater mode) one container runs three
estimators in this order at the top of every controller tick (``controller_dt`` 0.002 s, 500 Hz,
``config/mini-cheetah-defaults.yaml``):

1. ``ContactEstimator``: a pass-through of the contact phase.  The stock SPI controller never sets one, so it
   stays at ``RobotRunner::initializeStateEstimator``'s default, 0.5 for every foot.
2. ``VectorNavOrientationEstimator`` (``common/src/Controllers/OrientationEstimator.cpp``), fed by the
   MicroStrain on the Mini Cheetah (``robot/src/HardwareBridge.cpp`` copies its quaternion, gyro and
   accelerometer into the VectorNav struct): no filtering.  The IMU quaternion with the yaw of the first
   reading removed (roll and pitch of that reading kept), rBody from it, omegaBody = gyro,
   omegaWorld = R omegaBody, aWorld = R accelerometer (R: body to world).
3. ``LinearKFPositionVelocityEstimator`` (``common/src/Controllers/PositionVelocityEstimator.cpp``): a linear
   Kalman filter with 18 states, body position and velocity (world) and the four foot positions (world),
   and 28 measurements per tick, for each foot i:

   * position ``p - f_i = -R (hip_i + p_i)`` (noise ``foot_sensor_noise_position`` 0.001),
   * velocity ``v = trust_i * (-R (omega x (hip_i + p_i) + v_i)) + (1 - trust_i) * v_prev``
     (``foot_sensor_noise_velocity`` 0.1),
   * foot height ``f_iz = (1 - trust_i) * (p_z,prev + (R (hip_i + p_i))_z)`` (``foot_height_sensor_noise``
     0.001): a trusted foot is on the ground, z = 0,

   where p_i, v_i are ``leg_control_data``'s foot position and J(q) qd in the hip frame.  The prediction uses
   ``a = aWorld + (0, 0, -9.81)``: p += dt v, v += dt a, the feet stay.  Process noise, diagonal:
   ``dt/20 * imu_process_noise_position`` (0.02) on p, ``dt*9.8/20 * imu_process_noise_velocity`` (0.02) on
   v, ``dt * foot_process_noise_position`` (0.002) on each foot.  A foot's trust comes from its contact
   phase c: ``c/0.2`` below the trust window 0.2, ``(1-c)/0.2`` above 0.8, else 1; an untrusted foot's
   process noise and its velocity and height noise are multiplied by ``1 + 100 (1 - trust)``.  Initial
   state 0, covariance 100 I.  After each update P is symmetrised and, while the determinant of its x-y
   position block exceeds 1e-6, that block's cross terms are zeroed and the block divided by 10.
   vBody = R^T vWorld.

With the default contact phase 0.5 every foot has trust 1 at all times: a swinging foot is taken for a
stance foot, so its velocity relative to the body pulls the velocity estimate, and its height is pinned
to the ground.  That is what the robot publishes under the SPI controller, and what the twin publishes
with ``estimator="robot"`` (docs/twin.md has its error in the twin and why that is not the default).

The estimators run before ``setupStep`` refreshes the leg data, so each tick's update sees the joint
readings of the previous tick (``legs_one_tick_late``) and the latest IMU sample.

Implementation notes.  The filter is separable by axis: A, C, Q and R act on x, y and z alike, P starts
isotropic and the covariance reset only touches the x-y position block, so the 18-state filter is run as
three 6-state filters (p, v, f_1..4 along one axis) with 12 measurement rows each; x and y have no foot
height row (a zero row with unit noise, an exact no-op).  The covariance never depends on the data, only
on the trusts and the number of updates since start-up, so one recursion serves every robot of the same
age (:class:`_SharedCovariance`): a batch of envs costs one covariance update per tick, not one per env.
``tests/test_estimator.py`` checks the result against a literal 18-state transcription.  The robot runs
the filter in float32; this runs in float64.

Rate: at ``dt = controller_dt`` this is the robot's filter.  The training environment updates at its physics
step (0.005 s): the process noise scales with dt as in the source, and the measurement noise is scaled by
``controller_dt / dt`` (sampled white noise), so the filter keeps the robot's bandwidth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_twin import kinematics

#: the robot's controller period, ``controller_dt`` in mini-cheetah-defaults.yaml [s]
CONTROLLER_DT = 0.002
#: gravity in the filter's prediction (the source's ``g``) [m/s^2]
GRAVITY = 9.81
#: contact phase the stock SPI controller leaves in place (RobotRunner::initializeStateEstimator)
DEFAULT_CONTACT_PHASE = 0.5
TRUST_WINDOW = 0.2
#: noise multiplier of a fully untrusted foot, ``high_suspect_number``
HIGH_SUSPECT = 100.0
#: the covariance reset fires while det(P[xy position]) exceeds this
_P_XY_DET = 1e-6
_P0 = 100.0

KINDS = ("robot", "cheater")


@dataclass(frozen=True)
class KFParams:
    """The filter's noise parameters (robot parameters in mini-cheetah-defaults.yaml)."""

    imu_process_noise_position: float = 0.02
    imu_process_noise_velocity: float = 0.02
    foot_process_noise_position: float = 0.002
    foot_sensor_noise_position: float = 0.001
    foot_sensor_noise_velocity: float = 0.1
    foot_height_sensor_noise: float = 0.001


@dataclass
class Estimate:
    """One tick's estimate for every robot, the fields of ``state_estimator_lcmt`` (each (B, n))."""

    position: np.ndarray
    v_world: np.ndarray
    v_body: np.ndarray
    rpy: np.ndarray
    omega_body: np.ndarray
    omega_world: np.ndarray
    quat: np.ndarray  # (w, x, y, z), first yaw removed


def check_kind(kind: str) -> str:
    """``kind`` if it names an estimator ("robot" or "cheater"), else a ValueError."""
    if kind not in KINDS:
        raise ValueError(f"estimator must be one of {', '.join(KINDS)}, got {kind!r}")
    return kind


def contact_trust(phase: np.ndarray) -> np.ndarray:
    """Trust of each foot from its contact phase (the source's trust window)."""
    phase = np.minimum(np.asarray(phase, dtype=np.float64), 1.0)
    return np.where(phase < TRUST_WINDOW, phase / TRUST_WINDOW,
                    np.where(phase > 1.0 - TRUST_WINDOW, (1.0 - phase) / TRUST_WINDOW, 1.0))


# --- quaternions, (B, 4) w, x, y, z ---------------------------------------------------------------
def _bilinear_tables() -> tuple[np.ndarray, np.ndarray]:
    """Constant tables that turn the Hamilton product and the rotation matrix into one matrix product
    of an outer product each (a few NumPy calls instead of dozens: the twin runs this at 500 Hz)."""
    mul = np.zeros((4, 4, 4))  # out_k = sum_ab mul[a, b, k] a_a b_b
    for k, terms in enumerate((((0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, -1)),
                               ((0, 1, 1), (1, 0, 1), (2, 3, 1), (3, 2, -1)),
                               ((0, 2, 1), (1, 3, -1), (2, 0, 1), (3, 1, 1)),
                               ((0, 3, 1), (1, 2, 1), (2, 1, -1), (3, 0, 1)))):
        for a, b, sign in terms:
            mul[a, b, k] = sign
    rot = np.zeros((4, 4, 3, 3))  # R_ij = I_ij + sum_ab rot[a, b, i, j] q_a q_b (w, x, y, z = 0..3)
    for (a, b, i, j, c) in ((2, 2, 0, 0, -2), (3, 3, 0, 0, -2), (1, 2, 0, 1, 2), (0, 3, 0, 1, -2),
                            (1, 3, 0, 2, 2), (0, 2, 0, 2, 2), (1, 2, 1, 0, 2), (0, 3, 1, 0, 2),
                            (1, 1, 1, 1, -2), (3, 3, 1, 1, -2), (2, 3, 1, 2, 2), (0, 1, 1, 2, -2),
                            (1, 3, 2, 0, 2), (0, 2, 2, 0, -2), (2, 3, 2, 1, 2), (0, 1, 2, 1, 2),
                            (1, 1, 2, 2, -2), (2, 2, 2, 2, -2)):
        rot[a, b, i, j] = c
    return mul.reshape(16, 4), rot.reshape(16, 9)


_QUAT_MUL, _QUAT_ROT = _bilinear_tables()
_EYE9 = np.eye(3).reshape(9)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (B, 4) w, x, y, z quaternions (``ori::quatProduct``)."""
    return (a[:, :, None] * b[:, None, :]).reshape(-1, 16) @ _QUAT_MUL


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Body-to-world rotation (B, 3, 3) of unit quaternions: the transpose of Cheetah-Software's rBody
    (1 - 2 (y^2 + z^2), 2 (xy - wz), ... as ``ori::quaternionToRotationMatrix``)."""
    return (_EYE9 + (q[:, :, None] * q[:, None, :]).reshape(-1, 16) @ _QUAT_ROT).reshape(-1, 3, 3)


def quat_to_rpy(q: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (roll, pitch, yaw), as ``ori::quatToRPY``."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty((*q.shape[:-1], 3))
    out[..., 0] = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    out[..., 1] = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    out[..., 2] = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return out


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    out = np.zeros((len(yaw), 4))
    out[..., 0], out[..., 3] = np.cos(yaw / 2), np.sin(yaw / 2)
    return out


_SKEW = np.zeros((3, 9))  # [w]x as a linear map of w: [w]x.reshape(9) = w @ _SKEW
for _i, _j, _k, _sign in ((0, 2, 1, 1), (0, 1, 2, -1), (1, 0, 2, 1), (1, 2, 0, -1), (2, 1, 0, 1), (2, 0, 1, -1)):
    _SKEW[_i, 3 * _j + _k] = _sign


def _skew(w: np.ndarray) -> np.ndarray:
    """(B, 3) -> (B, 3, 3) cross-product matrices: _skew(w) @ v = w x v."""
    return (w @ _SKEW).reshape(-1, 3, 3)


class OrientationEstimator:
    """``VectorNavOrientationEstimator``: the IMU's quaternion with the first reading's yaw removed."""

    def __init__(self, batch: int) -> None:
        self.batch = batch
        self._unyaw = np.tile([1.0, 0.0, 0.0, 0.0], (batch, 1))
        self._first = np.ones(batch, dtype=bool)

    def reset(self, ids: np.ndarray | None = None) -> None:
        self._first[slice(None) if ids is None else ids] = True

    def update(self, quat: np.ndarray, gyro: np.ndarray, acc: np.ndarray):
        """(quat, rot body->world, rpy, omega_body, omega_world, a_world) from one IMU sample per robot."""
        if self._first.any():
            first = np.nonzero(self._first)[0]
            self._unyaw[first] = _yaw_quat(-quat_to_rpy(quat[first])[:, 2])
            self._first[first] = False
        q = quat_mul(self._unyaw, quat)
        rot = quat_to_rot(q)
        rpy = np.empty((self.batch, 3))  # ori::quatToRPY, written with rot's entries
        rpy[:, 0] = np.arctan2(rot[:, 2, 1], rot[:, 2, 2])
        rpy[:, 1] = np.arcsin(np.clip(-rot[:, 2, 0], -1.0, 1.0))
        rpy[:, 2] = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
        world = rot @ np.stack([gyro, acc], axis=2)
        return q, rot, rpy, gyro.copy(), world[:, :, 0], world[:, :, 1]


def _kf_matrices(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One axis's transition A (6, 6) and measurement matrices C (3, 12, 6): rows 0-3 p - f_i, 4-7 v,
    8-11 f_i (z only)."""
    a = np.eye(6)
    a[0, 1] = dt
    c = np.zeros((3, 12, 6))
    for i in range(4):
        c[:, i, 0] = 1.0
        c[:, i, 2 + i] = -1.0
        c[:, 4 + i, 1] = 1.0
    c[2, 8:12, 2:6] = np.eye(4)
    return a, c


class PositionVelocityKF:
    """``LinearKFPositionVelocityEstimator``, batched, as three per-axis filters (see the module docstring).

    State ``x`` (B, 3, 6): per axis (x, y, z) the body position, body velocity and the four foot positions,
    world frame.  The covariance never sees the data: with the trusts fixed (the robot's contact phase never
    changes), every robot of the same age (updates since its reset) has the same covariance and gain, so the
    recursion runs once per age (:class:`_SharedCovariance`), not once per robot.
    """

    def __init__(self, batch: int, dt: float = CONTROLLER_DT, trust: np.ndarray = np.ones(4),
                 params: KFParams = KFParams(), controller_dt: float = CONTROLLER_DT) -> None:
        if dt <= 0:
            raise ValueError(f"estimator dt must be positive, got {dt}")
        self.batch, self.dt, self.params = batch, dt, params
        self.trust = np.array(trust, dtype=np.float64).reshape(4)
        self._c = _kf_matrices(dt)[1]
        self._ct = self._c.swapaxes(-1, -2)
        self._all_trusted = bool(np.all(self.trust == 1.0))
        self.covariance = _SharedCovariance(dt, self.trust, params, controller_dt)
        self.x = np.zeros((batch, 3, 6))
        self.age = np.zeros(batch, dtype=np.int64)

    def reset(self, ids: np.ndarray | None = None) -> None:
        sel = slice(None) if ids is None else ids
        self.x[sel] = 0.0
        self.age[sel] = 0

    @property
    def P(self) -> np.ndarray:
        """(B, 3, 6, 6) each robot's covariance after its last update (the prior before the first)."""
        return self.covariance.posterior(self.age)

    def update(self, a_world: np.ndarray, p_f: np.ndarray, dp_f: np.ndarray) -> None:
        """One tick: predict with ``a_world`` (B, 3: aWorld + g, the body's acceleration), correct with the feet.

        ``p_f`` (B, 4, 3): each foot relative to the body, world axes, R (hip + p); ``dp_f`` (B, 4, 3): its
        velocity relative to the body, R (omega x (hip + p) + v).
        """
        x, dt, trust = self.x, self.dt, self.trust
        y = np.zeros((self.batch, 3, 12))
        y[:, :, 0:4] = -p_f.swapaxes(1, 2)
        if self._all_trusted:
            y[:, :, 4:8] = -dp_f.swapaxes(1, 2)
        else:
            y[:, :, 4:8] = (1.0 - trust) * x[:, :, 1, None] - trust * dp_f.swapaxes(1, 2)
            y[:, 2, 8:12] = (1.0 - trust) * (x[:, 2, 0, None] + p_f[:, :, 2])
        gain = self.covariance.gains(self.age)  # (B, 3, 6, 12)
        x[:, :, 0] += dt * x[:, :, 1]  # predict
        x[:, :, 1] += dt * a_world
        ey = y - (x[:, :, None, :] @ self._ct)[:, :, 0]  # y - C x
        x += (gain @ ey[..., None])[..., 0]
        self.age += 1

    @property
    def position(self) -> np.ndarray:
        return self.x[:, :, 0].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self.x[:, :, 1].copy()


class _SharedCovariance:
    """The filter's covariance recursion and its gains by age, stored for the ages in use.

    Age k's gain comes from the covariance after k updates from P0 = 100 I, by the source's predict, gain,
    ``(I - K C) Pm``, symmetrisation and x-y reset on one (3, 6, 6) covariance.  Ages younger than the
    youngest robot are dropped (a lone twin stores one); a reset to a dropped age restarts the recursion.
    """

    def __init__(self, dt: float, trust: np.ndarray, params: KFParams, controller_dt: float) -> None:
        self._a, self._c = _kf_matrices(dt)
        self._ct = self._c.swapaxes(-1, -2)
        suspect = 1.0 + (1.0 - trust) * HIGH_SUSPECT  # (4,)
        r_scale = controller_dt / dt
        r = np.ones((3, 12))
        r[:, 0:4] = params.foot_sensor_noise_position * r_scale
        r[:, 4:8] = params.foot_sensor_noise_velocity * r_scale * suspect
        r[2, 8:12] = params.foot_height_sensor_noise * r_scale * suspect
        q = np.empty((3, 6))
        q[:, 0] = dt / 20.0 * params.imu_process_noise_position
        q[:, 1] = dt * 9.8 / 20.0 * params.imu_process_noise_velocity
        q[:, 2:] = dt * params.foot_process_noise_position * suspect
        self._q, self._r = q, r
        self._restart(0)

    def _restart(self, lo: int) -> None:
        """Recompute from P0, storing ages from ``lo`` on."""
        self._p = np.broadcast_to(_P0 * np.eye(6), (3, 6, 6)).copy()  # the covariance after `_hi` updates
        self._hi = 0
        self._lo = lo  # stored: ages [lo, hi) at buffer rows [start, start + hi - lo)
        self._start = 0
        self._gain = np.empty((16, 3, 6, 12))  # gain of update k + 1
        self._post = np.empty((16, 3, 6, 6))  # covariance after update k + 1

    def gains(self, ages: np.ndarray) -> np.ndarray:
        """(B, 3, 6, 12) the gain of each robot's next update (``ages``: updates since its reset)."""
        lo = int(ages.min())
        self._cover(lo, int(ages.max()) + 1)
        self._drop_below(lo)
        return self._gain[self._start + ages - self._lo]

    def posterior(self, ages: np.ndarray) -> np.ndarray:
        """(B, 3, 6, 6) the covariance after ``ages`` updates."""
        self._cover(max(int(ages.min()) - 1, 0), int(ages.max()))
        out = self._post[self._start + np.maximum(ages - 1, self._lo) - self._lo]
        out[ages == 0] = _P0 * np.eye(6)
        return out

    def _cover(self, lo: int, hi: int) -> None:
        if lo < self._lo:
            self._restart(lo)
        while self._hi < hi:
            gain, self._p = self._step(self._p)
            if self._hi >= self._lo:
                row = self._start + self._hi - self._lo
                if row == len(self._gain):
                    self._compact()
                    row = self._hi - self._lo
                self._gain[row], self._post[row] = gain, self._p
            self._hi += 1

    def _drop_below(self, lo: int) -> None:
        if lo > self._lo:
            self._start += min(lo, self._hi) - self._lo
            self._lo = lo

    def _compact(self) -> None:
        """Move the stored rows to the front of storage at least twice their number."""
        n = max(self._hi - self._lo, 0)
        size = max(2 * n, 16)
        for name in ("_gain", "_post"):
            old = getattr(self, name)
            new = np.empty((size, *old.shape[1:]))
            new[:n] = old[self._start:self._start + n]
            setattr(self, name, new)
        self._start = 0

    def _step(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One update of the source's covariance: (gain (3, 6, 12), posterior (3, 6, 6))."""
        pm = self._a @ p @ self._a.T
        pm[:, np.arange(6), np.arange(6)] += self._q
        pct = pm @ self._ct  # (3, 6, 12)
        s = self._c @ pct
        s[:, np.arange(12), np.arange(12)] += self._r
        gain_t = np.linalg.solve(s, pct.swapaxes(-1, -2))  # S^-1 C Pm = K^T
        post = pm - gain_t.swapaxes(-1, -2) @ pct.swapaxes(-1, -2)  # (I - K C) Pm
        post = 0.5 * (post + post.swapaxes(-1, -2))
        if post[0, 0, 0] * post[1, 0, 0] > _P_XY_DET:  # det of the x-y position block (no cross term)
            post[:2, 0, 1:] = 0.0
            post[:2, 1:, 0] = 0.0
            post[:2, 0, 0] /= 10.0
        return gain_t.swapaxes(-1, -2), post


class StateEstimator:
    """The robot's estimator chain for B robots: orientation from the IMU, then the linear KF on the legs.

    ``hips`` (B, 4, 3) or (4, 3): abad pivots in the body frame (``Quadruped::getHipLocation``; the twin's
    ``Embodiment.hip_positions``); ``shanks`` (B, 4) or (4,): the leg kinematics' shank lengths.
    ``dt``: update interval (the robot's 0.002 s in the twin; the physics step in training).
    ``legs_one_tick_late``: use the previous update's leg readings, as RobotRunner's order does.
    ``contact_phase``: per foot, fixed, the same for every robot; the SPI controller's 0.5 gives trust 1
    to every foot.
    """

    def __init__(self, hips: np.ndarray, shanks: np.ndarray, batch: int | None = None,
                 dt: float = CONTROLLER_DT, legs_one_tick_late: bool = True, params: KFParams = KFParams(),
                 contact_phase: float | np.ndarray = DEFAULT_CONTACT_PHASE) -> None:
        hips, shanks = np.asarray(hips, dtype=np.float64), np.asarray(shanks, dtype=np.float64)
        batch = batch or (hips.shape[0] if hips.ndim == 3 else shanks.shape[0] if shanks.ndim == 2 else 1)
        self.batch, self.dt = batch, dt
        self.hips = np.broadcast_to(hips, (batch, 4, 3)).copy()
        self.shanks = np.broadcast_to(shanks, (batch, 4)).copy()
        self.legs_one_tick_late = legs_one_tick_late
        self.trust = np.broadcast_to(contact_trust(contact_phase), (4,)).copy()
        self.orientation = OrientationEstimator(batch)
        self.kf = PositionVelocityKF(batch, dt, self.trust, params)
        self._legs: tuple[np.ndarray, np.ndarray] | None = None
        self._legs_valid = np.zeros(batch, dtype=bool)
        self._v_body = np.zeros((batch, 3))
        self.estimate: Estimate | None = None

    def reset(self, ids: np.ndarray | None = None) -> None:
        """Back to the start-up state (the next IMU reading's yaw is zeroed again)."""
        sel = slice(None) if ids is None else ids
        self.orientation.reset(ids)
        self.kf.reset(ids)
        self._legs_valid[sel] = False
        self._v_body[sel] = 0.0

    @property
    def v_body(self) -> np.ndarray:
        """(B, 3) body-frame velocity of the last update; the filter's initial zero after a reset."""
        return self._v_body
    def update(self, quat: np.ndarray, gyro: np.ndarray, acc: np.ndarray, q: np.ndarray, qd: np.ndarray) -> Estimate:
        """One tick from the IMU sample (quat w, x, y, z; gyro rad/s; accelerometer m/s^2, body) and the joints."""
        q = np.reshape(q, (self.batch, 12))
        qd = np.reshape(qd, (self.batch, 12))
        p = kinematics.foot_position(q, self.shanks)
        v = kinematics.foot_velocity(q, qd, self.shanks)
        return self.update_legs(quat, gyro, acc, p, v)

    def update_legs(self, quat, gyro, acc, p, v) -> Estimate:
        """As :meth:`update`, from ``leg_control_data``'s foot p and v (hip frames, (B, 4, 3) or (B, 12))."""
        b = self.batch
        quat, gyro, acc = (np.reshape(np.asarray(a, dtype=np.float64), (b, n)) for a, n in
                           ((quat, 4), (gyro, 3), (acc, 3)))
        p = np.array(p, dtype=np.float64).reshape(b, 4, 3)  # copies: kept for the next tick
        v = np.array(v, dtype=np.float64).reshape(b, 4, 3)
        if self.legs_one_tick_late:
            p, v = self._late_legs(p, v)
        quat_est, rot, rpy, omega_body, omega_world, a_world = self.orientation.update(quat, gyro, acc)
        a_world[:, 2] -= GRAVITY
        p_rel = self.hips + p
        rot_t = rot.swapaxes(1, 2)
        p_f = p_rel @ rot_t
        dp_f = (p_rel @ _skew(omega_body).swapaxes(1, 2) + v) @ rot_t
        self.kf.update(a_world, p_f, dp_f)
        v_world = self.kf.velocity
        self._v_body = (v_world[:, None, :] @ rot)[:, 0]
        self.estimate = Estimate(position=self.kf.position, v_world=v_world, v_body=self._v_body, rpy=rpy,
                                 omega_body=omega_body, omega_world=omega_world, quat=quat_est)
        return self.estimate

    def _late_legs(self, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The previous update's leg readings (this one's where there is none yet); store this one's."""
        prev, self._legs = self._legs, (p, v)
        if not self._legs_valid.all():
            fresh = ~self._legs_valid
            self._legs_valid[:] = True
            if prev is None:
                return p, v
            prev[0][fresh], prev[1][fresh] = p[fresh], v[fresh]
        return prev


__all__ = ["CONTROLLER_DT", "DEFAULT_CONTACT_PHASE", "Estimate", "KFParams", "KINDS", "OrientationEstimator",
           "PositionVelocityKF", "StateEstimator", "check_kind", "contact_trust"]
