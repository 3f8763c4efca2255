"""The parametric robot model against the reference leg formula, masses and conventions."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sim_twin import kinematics, robot
from sim_twin.embodiment import STOCK, Embodiment, EmbodimentError, parse_grid
from sim_twin.model import build_model, stand_height, total_mass
from sim_twin.terrain import Terrain

SHAPES = [STOCK, Embodiment(0.2, 0.3, 0.15), Embodiment(0.4, 0.15, 0.3), Embodiment(0.35, 0.25, 0.2)]


def reference_foot(q, l3, side):
    """computeLegJacobianAndPosition, written out from the protocol sheet (section 6.3)."""
    l1, l2, l4 = 0.062, 0.209, 0.004
    q1, q2, q3 = q
    return np.array([
        l3 * np.sin(q2 + q3) + l2 * np.sin(q2),
        (l1 + l4) * side * np.cos(q1) + np.sin(q1) * (l3 * np.cos(q2 + q3) + l2 * np.cos(q2)),
        (l1 + l4) * side * np.sin(q1) - np.cos(q1) * (l3 * np.cos(q2 + q3) + l2 * np.cos(q2)),
    ])


@pytest.mark.parametrize("e", SHAPES, ids=str)
def test_mujoco_feet_match_the_leg_formula(e):
    model = build_model(e)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(20):
        data.qpos[:] = model.qpos0
        data.qpos[3:7] = [1, 0, 0, 0]
        data.qpos[7:] = rng.uniform(-1.5, 1.5, 12)
        mujoco.mj_kinematics(model, data)
        formula = kinematics.foot_position(data.qpos[7:], e.shanks)
        for leg, name in enumerate(robot.LEGS):
            foot = data.site(f"{name}_foot").xpos - data.body(f"{name}_abad_link").xpos
            ref = reference_foot(data.qpos[7 + 3 * leg: 10 + 3 * leg], e.shanks[leg], robot.SIDE_SIGN[leg])
            assert np.abs(foot - ref).max() < 1e-6
            assert np.abs(formula[leg] - ref).max() < 1e-12


def test_jacobian_is_the_derivative_of_the_formula():
    rng = np.random.default_rng(1)
    q, qd = rng.normal(0, 1, 12), rng.normal(0, 1, 12)
    eps = 1e-6
    numeric = (kinematics.foot_position(q + eps * qd, STOCK.shanks)
               - kinematics.foot_position(q - eps * qd, STOCK.shanks)) / (2 * eps)
    assert np.abs(kinematics.foot_velocity(q, qd, STOCK.shanks) - numeric).max() < 1e-8
    jac = kinematics.foot_jacobian(q, STOCK.shanks)
    assert np.abs(np.einsum("lij,lj->li", jac, qd.reshape(4, 3)) - numeric).max() < 1e-8


def test_zero_pose_is_legs_straight_down_and_signs_follow_cheetah_software():
    feet = kinematics.foot_position(np.zeros(12), STOCK.shanks)
    np.testing.assert_allclose(feet[:, 2], -0.404, atol=1e-12)
    np.testing.assert_allclose(feet[:, 1], 0.066 * robot.SIDE_SIGN, atol=1e-12)
    q = np.zeros(12)
    q[1] = 0.3  # FR hip positive: the foot swings forward
    assert kinematics.foot_position(q, STOCK.shanks)[0, 0] > 0.05
    q = np.zeros(12)
    q[3] = 0.3  # FL abad positive about +x: a left foot moves outward (+y)... and up
    assert kinematics.foot_position(q, STOCK.shanks)[1, 1] > 0.066


def test_total_mass_and_stand_height_match_the_reference():
    model = build_model(STOCK)
    assert total_mass(model) == pytest.approx(3.3 + 4 * (0.54 + 0.634 + 0.064) + 12 * 0.055, abs=1e-9)
    # stand pose (0, -0.8, 1.6): feet 0.2815 m under the hips, plus the 2 cm foot radius
    assert stand_height(STOCK, robot.STAND_POSE) == pytest.approx(0.28147 + 0.02, abs=1e-4)
    assert kinematics.foot_position(robot.STAND_POSE, STOCK.shanks)[0] == pytest.approx(
        [-0.010, -0.066, -0.282], abs=1e-3)


def test_shank_mass_and_inertia_scale_as_a_tube():
    short, long_ = build_model(Embodiment(0.3, 0.15, 0.15)), build_model(Embodiment(0.3, 0.3, 0.3))
    ratio = 0.3 / 0.15
    m_s, m_l = (m.body_mass[m.body("FR_shank").id] for m in (short, long_))
    i_s, i_l = (m.body_inertia[m.body("FR_shank").id] for m in (short, long_))
    assert m_l / m_s == pytest.approx(ratio)
    assert i_l[0] / i_s[0] == pytest.approx(ratio**3)  # transverse ~ m L^2
    assert i_l[2] / i_s[2] == pytest.approx(ratio)  # about the tube axis ~ m


def test_torso_maps_to_hip_spacing_through_calibration():
    assert STOCK.hip_to_hip == pytest.approx(0.38)
    model = build_model(Embodiment(0.4, 0.2, 0.2))
    x = model.body_pos[model.body("FR_abad_link").id][0] - model.body_pos[model.body("HR_abad_link").id][0]
    assert x == pytest.approx(0.48)


def test_joint_elements_are_named_and_in_robot_order():
    model = build_model()
    names = [model.joint(i).name for i in range(1, model.njnt)]
    assert names == list(robot.JOINT_NAMES)
    assert [model.actuator(i).name for i in range(model.nu)] == list(robot.JOINT_NAMES)
    np.testing.assert_allclose(model.dof_armature[6:], robot.ARMATURE)
    np.testing.assert_allclose(model.dof_damping[6:], 0.01)
    np.testing.assert_allclose(model.dof_frictionloss[6:], 0.2)


@pytest.mark.parametrize("text, message", [
    ("0.3,0.2", "TORSO,FRONT_TIBIA,HIND_TIBIA"),
    ("0.3,abc,0.2", "numbers"),
    ("0.9,0.2,0.2", "outside the physical range"),
    ("0.3,0.05,0.2", "outside the physical range"),
    ("0.15,0.3,0.3", "would collide"),
    ("nan,0.2,0.2", "finite"),
])
def test_invalid_embodiments_are_refused_clearly(text, message):
    with pytest.raises(EmbodimentError, match=message):
        Embodiment.parse(text)


def test_paper_grids_are_valid_and_sized():
    assert len(parse_grid("paper27")) == 27
    assert len(parse_grid("paper80")) == 80
    assert len(parse_grid("ld8")) == 8
    assert parse_grid("0.3,0.2,0.2;0.25,0.15,0.3") == [Embodiment(0.3, 0.2, 0.2), Embodiment(0.25, 0.15, 0.3)]
    val = parse_grid("val16")
    assert len(set(val)) == 16 and not set(val) & (set(parse_grid("paper27")) | set(parse_grid("paper80")))


def test_step_terrain_drops_at_the_given_distance():
    model = build_model(STOCK, Terrain("step", step_height=0.1, step_distance=0.7, friction=0.8))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    platform = model.geom("platform")
    top = model.geom_pos[platform.id][2] + model.geom_size[platform.id][2]
    edge = model.geom_pos[platform.id][0] + model.geom_size[platform.id][0]
    assert top == pytest.approx(0.0) and edge == pytest.approx(0.7)
    assert model.geom_pos[model.geom("floor").id][2] == pytest.approx(-0.1)
    assert model.geom_friction[model.geom("floor").id][0] == pytest.approx(0.8)
    with pytest.raises(ValueError, match="terrain"):
        Terrain("stairs")


def _geom_names(model: mujoco.MjModel) -> set[str]:
    return {model.geom(i).name for i in range(model.ngeom)}


def test_sill_and_rough_are_built_by_build_model_not_a_step():
    """build_model alone (no twin) gives the relief of the terrain, on a floor at the start's height."""
    model = build_model(STOCK, Terrain("sill", sill_height=0.05, sill_distance=0.8, friction=0.7))
    names = _geom_names(model)
    assert "sill" in names and "platform" not in names
    assert model.geom_pos[model.geom("floor").id][2] == pytest.approx(0.0)
    sill = model.geom("sill").id
    near = model.geom_pos[sill][0] - model.geom_size[sill][0]
    top = model.geom_pos[sill][2] + model.geom_size[sill][2]
    assert near == pytest.approx(0.8) and top == pytest.approx(0.05)
    floor = model.geom("floor").id
    for field in ("geom_friction", "geom_priority", "geom_contype", "geom_conaffinity"):
        assert np.array_equal(getattr(model, field)[sill], getattr(model, field)[floor]), field
    assert model.geom_friction[sill][0] == pytest.approx(0.7)
    rough = build_model(STOCK, Terrain("rough", rough_height=0.03, seed=1))
    tiles = [n for n in _geom_names(rough) if n.startswith("rough_")]
    assert len(tiles) > 100 and "platform" not in _geom_names(rough)
    tops = [rough.geom_pos[rough.geom(n).id][2] * 2 for n in tiles]
    assert max(tops) <= 0.03 + 1e-9 and min(tops) > 0.0


def test_an_unknown_terrain_kind_is_refused_not_built_as_some_other_ground():
    with pytest.raises(ValueError, match="terrain must be one of flat, step, rough, sill, got 'ice'"):
        Terrain("ice")
    forged = Terrain("step")
    object.__setattr__(forged, "kind", "ice")  # past the dataclass's own check
    with pytest.raises(ValueError, match="got 'ice'"):
        build_model(STOCK, forged)
