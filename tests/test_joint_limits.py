"""One joint-limit table (sim_twin.robot.JOINT_LIMITS): the MJCF joints, the training env and the
safety clamp all read it, and the fixed-base twin is an option of the model builder."""

from __future__ import annotations

import numpy as np
import pytest

from eat_deploy.control import safety
from sim_twin import robot
from sim_twin.embodiment import STOCK, Embodiment
from sim_twin.env import EnvConfig, LeggedEnv, Randomization, soft_joint_limits
from sim_twin.model import STAND_HEIGHT, build_model
from sim_twin.twin import JointCommand, Twin


def _row(joint_name: str) -> robot.JointLimits:
    return robot.JOINT_LIMITS[joint_name.split("_")[1]]


@pytest.mark.parametrize("e", [STOCK, Embodiment(0.4, 0.3, 0.15)])
def test_mjcf_joint_ranges_are_the_table(e):
    model = build_model(e)
    for name in robot.JOINT_NAMES:
        j = model.joint(name)
        row = _row(name)
        assert model.jnt_limited[j.id], name
        assert tuple(model.jnt_range[j.id]) == (row.lower, row.upper), name
        assert model.actuator(name).forcerange.tolist() == [-row.torque, row.torque], name


def test_safety_clamp_is_the_table_and_inside_the_mechanical_range():
    far = np.full(12, 10.0)
    hi, _ = safety.clamp_q_des(far, None)
    lo, _ = safety.clamp_q_des(-far, None)
    for i, name in enumerate(robot.JOINT_NAMES):
        row = _row(name)
        assert (lo[i], hi[i]) == (row.target_lower, row.target_upper), name
        assert row.lower <= row.target_lower < row.target_upper <= row.upper, name
        assert row.soft_stop > row.target_upper or np.isinf(row.soft_stop), name
    # every stock pose is a target the clamp leaves alone
    for pose in (robot.STAND_POSE, robot.DEFAULT_POSE, robot.FOLD_POSE):
        out, changed = safety.clamp_q_des(pose, None)
        assert not changed and np.array_equal(out, pose)


def test_env_joint_limit_term_uses_the_table():
    env = LeggedEnv(STOCK, 1, cfg=EnvConfig(obs_noise=0.0, nthread=1), rand=Randomization.off(), seed=0)
    lo, hi = soft_joint_limits(env.cfg.soft_dof_pos_limit)
    for i, name in enumerate(robot.JOINT_NAMES):
        row = _row(name)
        mid, half = (row.lower + row.upper) / 2, (row.upper - row.lower) / 2 * env.cfg.soft_dof_pos_limit
        assert (lo[i], hi[i]) == pytest.approx((mid - half, mid + half), abs=1e-12), name

    def term(q):
        env.qpos[0, 7:] = q
        return float(env.reward_terms(env.base_state())["dof_pos_limits"][0])

    knee = robot.JOINT_NAMES.index("HL_knee")
    q = robot.DEFAULT_POSE.copy()
    assert term(q) == 0.0
    q[knee] = hi[knee] - 0.01
    assert term(q) == 0.0
    q[knee] = hi[knee] + 0.05
    assert term(q) == pytest.approx(0.05, abs=1e-9)


def test_the_twin_stops_a_joint_at_its_range():
    """A target far past the knee's stop: the MJCF range holds the joint (MuJoCo's default soft limit gives
    under 0.1 rad at the full 26 N m clamp)."""
    twin = Twin(fixed_base=True)
    knee = robot.JOINT_NAMES.index("FR_knee")
    q_des = robot.DEFAULT_POSE.copy()
    q_des[knee] = 3.5
    twin.set_command(JointCommand.spi_debug(q_des, np.full(12, 40.0), np.full(12, 1.0)))
    twin.step(int(1.0 / twin.dt))
    q = twin.state().q
    assert robot.JOINT_LIMITS["knee"].upper < q[knee] < robot.JOINT_LIMITS["knee"].upper + 0.1
    free = Twin(fixed_base=True)  # the same pull without the range reaches the target
    free.model.jnt_limited[free.model.joint("FR_knee").id] = False
    free.set_command(JointCommand.spi_debug(q_des, np.full(12, 40.0), np.full(12, 1.0)))
    free.step(int(1.0 / free.dt))
    assert free.state().q[knee] == pytest.approx(3.5, abs=0.05)


def test_fixed_base_is_a_model_option_and_leaves_other_twins_alone():
    fixed = build_model(fixed_base=True)
    free = build_model()
    assert fixed.key("default").qpos[2] == STAND_HEIGHT and free.key("default").qpos[2] < 0.4
    assert fixed.body("trunk").mass[0] == pytest.approx(free.body("trunk").mass[0] * 1e6)
    for fb in (True, False):
        twin = Twin(fixed_base=fb)
        twin.set_command(JointCommand.spi_debug(robot.DEFAULT_POSE, np.zeros(12), np.zeros(12)))  # limp
        twin.step(int(0.5 / twin.dt))
        z = twin.data.qpos[2]
        assert (z == pytest.approx(STAND_HEIGHT, abs=1e-4)) if fb else z < 0.2, (fb, z)
