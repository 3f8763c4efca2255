"""Parametric Mini Cheetah built with ``mujoco.MjSpec``, in Cheetah-Software conventions.

Element names (Menagerie style): body ``trunk`` with free joint ``root`` and site ``imu``;
per leg ``{leg}_abad_link`` / ``{leg}_thigh`` / ``{leg}_shank`` bodies, joints
``{leg}_abad`` / ``{leg}_hip`` / ``{leg}_knee`` (axes +x, -y, -y, so hip and knee are
positive when the foot swings forward), torque motors named like their joints, foot
sphere geoms and sites ``{leg}_foot``; rotors as welded bodies ``{leg}_{joint}_rotor``.
qpos = [root (7), 12 joints in robot order]; qvel = [root (6), 12 joints].

Masses, inertias and lengths come from :mod:`sim_twin.robot` (``MiniCheetah.h``); the
embodiment changes the hip spacing and the shanks (see docs/embodiment.md).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim_twin import kinematics, robot
from sim_twin.embodiment import STOCK, Embodiment
from sim_twin.terrain import FLAT, Terrain, add_relief, check_kind, ground_contact

DEFAULT_DT = 0.001  # Cheetah-Software simulator dynamics_dt
TRUNK_GEOM = "trunk"
FOOT_GEOMS = tuple(f"{leg}_foot" for leg in robot.LEGS)
#: trunk height of the fixed-base model (the robot on a stand) [m]
STAND_HEIGHT = 1.0
#: how much heavier the fixed-base model's trunk is (its weight compensated)
TRUNK_MASS_FACTOR = 1e6


def _mirror_y(inertia: np.ndarray, side: float) -> np.ndarray:
    """Full inertia of a left-leg link mirrored to a right leg (``flipAlongAxis(Y)``)."""
    flip = np.diag([1.0, side, 1.0])
    return flip @ inertia @ flip


def _fullinertia(m: np.ndarray) -> list[float]:
    return [m[0, 0], m[1, 1], m[2, 2], m[0, 1], m[0, 2], m[1, 2]]


def _trunk_inertia(hip_to_hip: float) -> list[float]:
    """Stock inertia, with Iyy/Izz scaled like a box whose length follows the hip spacing."""
    lx, _, lz = robot.BODY_SIZE
    ly = robot.BODY_SIZE[1]
    ixx, iyy, izz = robot.BODY_INERTIA
    scale_y = (hip_to_hip**2 + lz**2) / (lx**2 + lz**2)
    scale_z = (hip_to_hip**2 + ly**2) / (lx**2 + ly**2)
    return [ixx, iyy * scale_y, izz * scale_z]


def stand_height(e: Embodiment, pose: np.ndarray = robot.DEFAULT_POSE) -> float:
    """Trunk height with all feet on flat ground in ``pose`` [m]."""
    feet = kinematics.foot_position(pose, e.shanks)
    return float(-feet[:, 2].min() + robot.FOOT_RADIUS)


def _add_rotor(parent, name: str, pos) -> None:
    rotor = parent.add_body(name=name, pos=list(pos))
    rotor.mass = robot.ROTOR_MASS
    rotor.ipos = [0.0, 0.0, 0.0]
    rotor.inertia = [robot.ROTOR_INERTIA_TRANSVERSE, robot.ROTOR_INERTIA_SPIN, robot.ROTOR_INERTIA_TRANSVERSE]
    rotor.explicitinertial = True


def _add_leg(spec: mujoco.MjSpec, trunk, e: Embodiment, leg: int) -> None:
    name = robot.LEGS[leg]
    side = robot.SIDE_SIGN[leg]
    front = robot.FRONT_SIGN[leg]
    shank = float(e.shanks[leg])
    hip_pos = e.hip_positions()[leg]
    joint_kw = dict(
        type=mujoco.mjtJoint.mjJNT_HINGE,
        damping=robot.JOINT_DAMPING,
        frictionloss=robot.JOINT_DRY_FRICTION,
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
    )
    lo, hi = robot.Q_LOWER[3 * leg:3 * leg + 3], robot.Q_UPPER[3 * leg:3 * leg + 3]
    # abad rotor: fixed to the trunk, 0.065 m inboard of the pivot (MiniCheetah.h: x 0.125)
    _add_rotor(trunk, f"{name}_abad_rotor", hip_pos + np.array([-front * 0.065, 0.0, 0.0]))

    abad = trunk.add_body(name=f"{name}_abad_link", pos=list(hip_pos))
    abad.mass = robot.ABAD_MASS
    abad.ipos = [0.0, side * robot.ABAD_COM_LEFT[1], 0.0]
    abad.fullinertia = _fullinertia(_mirror_y(robot.ABAD_INERTIA_LEFT, side))
    abad.explicitinertial = True
    abad.add_joint(name=f"{name}_abad", axis=[1, 0, 0], armature=robot.ARMATURE[3 * leg], range=[lo[0], hi[0]],
                   **joint_kw)
    _add_rotor(abad, f"{name}_hip_rotor", [0.0, side * robot.HIP_ROTOR_POS[1], 0.0])

    thigh = abad.add_body(name=f"{name}_thigh", pos=[0.0, side * robot.ABAD_LINK, 0.0])
    thigh.mass = robot.THIGH_MASS
    thigh.ipos = [0.0, side * robot.THIGH_COM_LEFT[1], robot.THIGH_COM_LEFT[2]]
    thigh.fullinertia = _fullinertia(_mirror_y(robot.THIGH_INERTIA_LEFT, side))
    thigh.explicitinertial = True
    thigh.add_joint(name=f"{name}_hip", axis=[0, -1, 0], armature=robot.ARMATURE[3 * leg + 1],
                    range=[lo[1], hi[1]], **joint_kw)
    thigh.add_geom(
        name=f"{name}_thigh",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0, 0, 0, 0, 0, -robot.THIGH_LINK],
        size=[robot.THIGH_RADIUS, 0, 0],
        contype=0,
        conaffinity=1,
        rgba=[0.25, 0.25, 0.28, 1],
    )
    _add_rotor(thigh, f"{name}_knee_rotor", [0.0, 0.0, 0.0])

    scale = shank / robot.STOCK_SHANK  # a tube of the same section: m ~ L, I_transverse ~ L^3
    shank_body = thigh.add_body(
        name=f"{name}_shank", pos=[0.0, side * robot.KNEE_Y_OFFSET, -robot.THIGH_LINK]
    )
    shank_body.mass = robot.STOCK_SHANK_MASS * scale
    shank_body.ipos = [0.0, 0.0, robot.STOCK_SHANK_COM_Z * scale]
    ixx, iyy, izz = robot.STOCK_SHANK_INERTIA
    # transverse ~ m L^2 ~ L^3, axial ~ m ~ L; the small Iyy - Ixx asymmetry (knee pulley, not
    # tube) scales with the mass so the inertia stays physical (A + B >= C) at every length
    shank_body.inertia = [ixx * scale**3, ixx * scale**3 + (iyy - ixx) * scale, izz * scale]
    shank_body.explicitinertial = True
    shank_body.add_joint(
        name=f"{name}_knee", axis=[0, -1, 0], armature=robot.ARMATURE[3 * leg + 2], range=[lo[2], hi[2]], **joint_kw
    )
    shank_body.add_geom(
        name=f"{name}_shank",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0, 0, 0, 0, 0, -(shank - robot.FOOT_RADIUS)],
        size=[robot.SHANK_RADIUS, 0, 0],
        contype=0,
        conaffinity=1,
        rgba=[0.6, 0.6, 0.62, 1],
    )
    shank_body.add_geom(
        name=f"{name}_foot",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        pos=[0, 0, -shank],
        size=[robot.FOOT_RADIUS, 0, 0],
        contype=0,
        conaffinity=1,
        condim=3,
        rgba=[0.1, 0.1, 0.1, 1],
    )
    shank_body.add_site(name=f"{name}_foot", pos=[0, 0, -shank], size=[0.005, 0, 0])


def _add_terrain(spec: mujoco.MjSpec, terrain: Terrain) -> None:
    """The ground of any terrain kind: the floor plane (``step``: lowered by the step height, with the
    platform the robot starts on), then the relief of ``rough`` and ``sill`` (:func:`add_relief`)."""
    check_kind(terrain.kind)  # an unknown kind is an error, never some other ground
    ground = ground_contact(terrain.friction)
    world = spec.worldbody
    h = terrain.step_height if terrain.kind == "step" else 0.0
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=[0, 0, -h], size=[0, 0, 0.05],
                   rgba=[0.8, 0.85, 0.9, 1], **ground)
    if h > 0:
        d, back = terrain.step_distance, 5.0
        world.add_geom(
            name="platform",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[(d - back) / 2, 0, -h / 2],
            size=[(d + back) / 2, 5.0, h / 2],
            rgba=[0.7, 0.75, 0.8, 1],
            **ground,
        )
    add_relief(spec, terrain)


def build_spec(e: Embodiment = STOCK, terrain: Terrain = FLAT, dt: float = DEFAULT_DT,
               imu: bool = True, fixed_base: bool = False) -> mujoco.MjSpec:
    """The MjSpec of a Mini Cheetah of shape ``e`` on ``terrain`` with physics step ``dt``.

    ``imu``: add the IMU sensors (the twin's MicroStrain).  The training environment reads no
    sensor and builds without them: they cost ~20 % of its batched step (docs/performance.md).
    ``fixed_base``: the robot on a stand (:func:`_hold_on_stand`), the pose of twin identification.
    """
    spec = mujoco.MjSpec()
    spec.modelname = "mini_cheetah"
    spec.compiler.degree = False
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    # MiniCheetah.h's thigh inertia violates the triangle inequality (eigenvalues 0.41, 1.79,
    # 2.30 e-3): physically impossible, so MuJoCo rebalances it (docs/embodiment.md).
    spec.compiler.balanceinertia = True
    spec.option.timestep = dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL

    _add_terrain(spec, terrain)
    z0 = stand_height(e)
    trunk = spec.worldbody.add_body(name="trunk", pos=[0, 0, z0])
    trunk.mass = robot.BODY_MASS
    trunk.ipos = [0.0, 0.0, 0.0]  # MjSpec would otherwise place the CoM at the body position
    trunk.inertia = _trunk_inertia(e.hip_to_hip)
    trunk.explicitinertial = True
    trunk.add_freejoint(name="root")
    trunk.add_geom(
        name=TRUNK_GEOM,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[e.hip_to_hip / 2, robot.BODY_SIZE[1] / 2, robot.BODY_SIZE[2] / 2],
        contype=0,
        conaffinity=1,
        rgba=[0.75, 0.15, 0.12, 1],
    )
    trunk.add_site(name="imu", pos=[0, 0, 0], size=[0.01, 0, 0])
    for leg in range(robot.NUM_LEGS):
        _add_leg(spec, trunk, e, leg)

    for i, joint in enumerate(robot.JOINT_NAMES):
        limit = float(robot.SPINE_TORQUE_LIMIT[i])
        # affine actuator: force = ctrl + b1 q + b2 qd, clamped; with b = 0 a plain torque motor.
        # sim_twin.actuation.NativePD programs it with the robot's PD law.
        spec.add_actuator(
            name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gaintype=mujoco.mjtGain.mjGAIN_FIXED, gainprm=[1.0] + [0.0] * 9,
            biastype=mujoco.mjtBias.mjBIAS_AFFINE, biasprm=[0.0] * 10,
            ctrllimited=False, forcelimited=True, forcerange=[-limit, limit],
        )
    if imu:
        _add_imu(spec, dt)
    qpos = np.concatenate([[0, 0, z0, 1, 0, 0, 0], robot.DEFAULT_POSE])
    spec.add_key(name="default", qpos=qpos.tolist())
    spec.add_key(name="stand", qpos=np.concatenate([[0, 0, stand_height(e, robot.STAND_POSE), 1, 0, 0, 0],
                                                     robot.STAND_POSE]).tolist())
    if fixed_base:
        _hold_on_stand(spec, trunk)
    return spec


def _hold_on_stand(spec: mujoco.MjSpec, trunk) -> None:
    """The trunk held ``STAND_HEIGHT`` up and immovable, upright in every keyframe: the robot on a
    stand, feet clear of the ground.  Immovable means 1e6 times heavier with its weight compensated,
    not a weld constraint, which is soft and sags."""
    trunk.pos = [0.0, 0.0, STAND_HEIGHT]
    for key in spec.keys:
        q = np.array(key.qpos)
        q[:7] = [0.0, 0.0, STAND_HEIGHT, 1.0, 0.0, 0.0, 0.0]
        key.qpos = q.tolist()
    trunk.mass = trunk.mass * TRUNK_MASS_FACTOR
    trunk.inertia = [v * TRUNK_MASS_FACTOR for v in trunk.inertia]
    trunk.gravcomp = 1.0


def _add_imu(spec: mujoco.MjSpec, dt: float) -> None:
    """The MicroStrain's readings at the site ``imu``, and the same one IMU period late."""
    # the MicroStrain's readings, adjacent in sensordata in its message's order (quat, omega, acc)
    # so that one slice is one IMU sample, all taken at the same instant
    spec.add_sensor(name="imu_quat", type=mujoco.mjtSensor.mjSENS_FRAMEQUAT,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="imu")
    spec.add_sensor(name="imu_gyro", type=mujoco.mjtSensor.mjSENS_GYRO,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="imu")
    spec.add_sensor(name="imu_acc", type=mujoco.mjtSensor.mjSENS_ACCELEROMETER,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="imu")
    # the same three, one IMU period late (MuJoCo's sensor history): the twin reads two 1 kHz
    # samples per 500 Hz controller tick and so wakes Python once per tick, not twice
    for name, kind in (("quat", mujoco.mjtSensor.mjSENS_FRAMEQUAT), ("gyro", mujoco.mjtSensor.mjSENS_GYRO),
                       ("acc", mujoco.mjtSensor.mjSENS_ACCELEROMETER)):
        late = spec.add_sensor(name=f"imu_{name}_late", type=kind, objtype=mujoco.mjtObj.mjOBJ_SITE, objname="imu")
        late.delay = robot.IMU_PERIOD
        late.nsample = math.ceil(robot.IMU_PERIOD / dt - 1e-9) + 1


def build_model(e: Embodiment = STOCK, terrain: Terrain = FLAT, dt: float = DEFAULT_DT,
                imu: bool = True, fixed_base: bool = False) -> mujoco.MjModel:
    """Compiled model; see :func:`build_spec`."""
    return build_spec(e, terrain, dt, imu, fixed_base).compile()


def total_mass(model: mujoco.MjModel) -> float:
    return float(model.body_subtreemass[model.body("trunk").id])
