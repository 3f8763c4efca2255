"""Mini Cheetah constants and conventions, from Cheetah-Software ``MiniCheetah.h``.

Everything here is in the robot's own convention (Cheetah-Software): legs FR, FL, HR, HL;
joints abad, hip, knee; flat 12-vectors indexed ``leg * 3 + joint``; q = 0 with the legs
straight down; hip and knee positive about -y (foot swings forward).  There is no other
convention anywhere in the project, so nothing is ever remapped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEGS = ("FR", "FL", "HR", "HL")
JOINTS = ("abad", "hip", "knee")
JOINT_NAMES = tuple(f"{leg}_{joint}" for leg in LEGS for joint in JOINTS)
NUM_LEGS = 4
NUM_JOINTS = 12

#: +1 for left legs, -1 for right legs (``getSideSign``).
SIDE_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])
#: +1 for front legs, -1 for hind legs.
FRONT_SIGN = np.array([1.0, 1.0, -1.0, -1.0])

#: the MicroStrain IMU's sample period [s] (its LCM logger publishes every sample, 1 kHz)
IMU_PERIOD = 0.001

# --- link geometry [m] ---------------------------------------------------------------
ABAD_LINK = 0.062  # l1: abad pivot to hip axis, along y
THIGH_LINK = 0.209  # l2: hip axis to knee axis, along -z
STOCK_SHANK = 0.195  # l3: knee axis to foot centre (the "tibia")
KNEE_Y_OFFSET = 0.004  # l4
HIP_Y = 0.049  # abad pivot y-offset from the trunk centre line
STOCK_HIP_TO_HIP = 0.38  # abad pivot x-distance front to hind
FOOT_RADIUS = 0.02
THIGH_RADIUS = 0.015  # the thigh and shank capsules' radii (collision and drawing)
SHANK_RADIUS = 0.01
BODY_SIZE = (0.38, 0.098, 0.10)  # trunk model box (stock length)

# --- masses [kg] and inertias [kg m^2] -------------------------------------------------
BODY_MASS = 3.3
BODY_INERTIA = (0.011253, 0.036203, 0.042673)
ABAD_MASS = 0.54
ABAD_COM_LEFT = (0.0, 0.036, 0.0)
ABAD_INERTIA_LEFT = np.array([[381, 58, 0.45], [58, 560, 0.95], [0.45, 0.95, 444]]) * 1e-6
THIGH_MASS = 0.634
THIGH_COM_LEFT = (0.0, 0.016, -0.02)
THIGH_INERTIA_LEFT = np.array([[1983, 245, 13], [245, 2103, 1.5], [13, 1.5, 408]]) * 1e-6
STOCK_SHANK_MASS = 0.064
STOCK_SHANK_COM_Z = -0.061
#: shank inertia about its CoM in the link frame: MiniCheetah.h gives diag(6, 248, 245)e-6
#: in a frame rotated 90 deg about y, i.e. diag(245, 248, 6)e-6 with z along the tube.
STOCK_SHANK_INERTIA = (245e-6, 248e-6, 6e-6)
ROTOR_MASS = 0.055
ROTOR_INERTIA_SPIN = 63e-6  # about the spin axis
ROTOR_INERTIA_TRANSVERSE = 33e-6
ABAD_ROTOR_POS = (0.125, 0.049, 0.0)  # body frame, front-left; x mirrored hind, y mirrored right
HIP_ROTOR_POS = (0.0, 0.04, 0.0)  # abad frame, left
# the knee rotor sits at the hip-frame origin

# --- drive train -----------------------------------------------------------------------
GEAR_RATIO = np.array([6.0, 6.0, 9.33] * NUM_LEGS)
#: reflected rotor inertia I_spin * N^2, entered as MuJoCo joint armature.
ARMATURE = ROTOR_INERTIA_SPIN * GEAR_RATIO**2
MOTOR_KT = 0.05
MOTOR_R = 0.173
BATTERY_V = 24.0
MOTOR_TAU_MAX = 3.0  # rotor side
#: no-load joint speed at BATTERY_V [rad/s], per joint: the speed at which the back-EMF (2 Kt N qd,
#: Cheetah-Software's ``ActuatorModel``, sim_twin.actuation) reaches the battery voltage: 40 rad/s at
#: abad and hip, 25.7 at the knee
NO_LOAD_SPEED = BATTERY_V / (2.0 * MOTOR_KT * GEAR_RATIO)
JOINT_DAMPING = 0.01
JOINT_DRY_FRICTION = 0.2


# --- joint limits: THE table ------------------------------------------------------------
@dataclass(frozen=True)
class JointLimits:
    """The limits of one joint type (a row of :data:`JOINT_LIMITS`), robot sign convention.

    * ``lower``/``upper`` [rad]: the mechanical range: the MuJoCo joint ``range``
      (sim_twin.model) and the training env's ``dof_pos_limits`` term (sim_twin.env).
      From the Mini Cheetah URDF (``mini_cheetah.urdf``: abad +-1.6, hip +-2.6, knee +-2.6),
      except the knee's upper stop, 2.7: Cheetah-Software's fold pose (``FSM_State_RecoveryStand``
      ``fold_jpos`` 0, -1.4, 2.7), in which the folded knee rests against its stop (the
      reference of ``eat-deploy calibrate joints --pose fold``).
    * ``target_lower``/``target_upper`` [rad]: the safety clamp of every q_des
      (eat_deploy.control.safety, which gives the reasons), inside the mechanical range:
      abad +-1.0 (inside the soft stop), hip +-2.6, knee [0.2, 2.7] (never hyper-extended:
      the knee has no soft stop; 2.7 = the fold pose).
    * ``soft_stop`` [rad]: beyond +-soft_stop the spine board replaces the PD by a stiff spring
      (inf: none), and ``torque`` [N m]: the spine board's torque clamp; both Cheetah-Software
      ``SpineBoard.cpp`` (``q_limit_p`` 1.5 / 5.0 / none, ``kp_softstop`` 100, ``kd_softstop``
      0.4, ``max_torque`` 17 / 17 / 26).

    The rotor limit (MOTOR_TAU_MAX at the joint, :data:`MOTOR_TORQUE_LIMIT`, 18 / 18 / 28 N m) belongs to
    the motor model (sim_twin.actuation).  No joint velocity limit is enforced anywhere: the motor's back-EMF
    window is what limits speed.
    """

    lower: float
    upper: float
    target_lower: float
    target_upper: float
    soft_stop: float
    torque: float


#: THE joint-limit table, one row per joint type; every joint limit in the project is read from it.
JOINT_LIMITS = {
    "abad": JointLimits(lower=-1.6, upper=1.6, target_lower=-1.0, target_upper=1.0, soft_stop=1.5, torque=17.0),
    "hip": JointLimits(lower=-2.6, upper=2.6, target_lower=-2.6, target_upper=2.6, soft_stop=5.0, torque=17.0),
    "knee": JointLimits(lower=-2.6, upper=2.7, target_lower=0.2, target_upper=2.7, soft_stop=np.inf, torque=26.0),
}


def _per_joint(name: str) -> np.ndarray:
    """One column of JOINT_LIMITS as a flat 12-vector in robot order."""
    return np.array([getattr(JOINT_LIMITS[joint], name) for _ in LEGS for joint in JOINTS])


#: mechanical range per joint (MJCF joint range, env limit) [rad]
Q_LOWER = _per_joint("lower")
Q_UPPER = _per_joint("upper")
#: safety clamp of the targets per joint [rad]
TARGET_LOWER = _per_joint("target_lower")
TARGET_UPPER = _per_joint("target_upper")
#: spine-board soft stops: |q| beyond these replaces the user PD by a stiff spring (no knee stop).
SOFT_STOP = _per_joint("soft_stop")
SOFT_STOP_KP = 100.0
SOFT_STOP_KD = 0.4
#: spine-board torque clamp per joint [N m]
SPINE_TORQUE_LIMIT = _per_joint("torque")
#: the motors' limit at the joint per joint [N m]: MOTOR_TAU_MAX through the gear, 18 / 18 / 28 (sim_twin.actuation)
MOTOR_TORQUE_LIMIT = GEAR_RATIO * MOTOR_TAU_MAX

# --- reference poses (robot order) ----------------------------------------------------
STAND_POSE = np.array([0.0, -0.8, 1.6] * NUM_LEGS)
#: RL default pose (rapid-locomotion / Ijxuan bridge): abad splayed outward by 0.1 rad.
DEFAULT_POSE = np.array([v for s in SIDE_SIGN for v in (0.1 * s, -0.8, 1.62)])
FOLD_POSE = np.array([0.0, -1.4, 2.7] * NUM_LEGS)

#: robot-side PD gains of the RL deployments (kp 20, kd 0.5 on every joint).
POLICY_KP = 20.0
POLICY_KD = 0.5


def leg_index(leg: str) -> int:
    """Index of a leg name (FR, FL, HR, HL)."""
    return LEGS.index(leg)
