"""Mini Cheetah constants and conventions, from Cheetah-Software ``MiniCheetah.h``.

Everything here is in the robot's own convention (Cheetah-Software): legs FR, FL, HR, HL;
joints abad, hip, knee; flat 12-vectors indexed ``leg * 3 + joint``; q = 0 with the legs
straight down; hip and knee positive about -y (foot swings forward).  There is no other
convention anywhere in the project, so nothing is ever remapped.
"""

from __future__ import annotations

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
SPINE_TORQUE_LIMIT = np.array([17.0, 17.0, 26.0] * NUM_LEGS)
JOINT_DAMPING = 0.01
JOINT_DRY_FRICTION = 0.2

#: spine-board soft stops: |q| beyond these replaces the user PD by a stiff spring (no knee stop).
SOFT_STOP = np.array([1.5, 5.0, np.inf] * NUM_LEGS)
SOFT_STOP_KP = 100.0
SOFT_STOP_KD = 0.4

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
