"""The soft stop's trajectory: stand, hold, lower to the crouch, damp; damping at once where standing is unsafe."""

from __future__ import annotations

import numpy as np
import pytest

from eat_deploy.control import safety
from eat_deploy.control.soft_stop import (
    CROUCH_POSE,
    HOLD_S,
    LOWER_S,
    STAND_S,
    Phase,
    SoftStop,
    duration,
    soft_stop_target,
    unsafe_to_stand,
)
from sim_twin import robot

PERIOD = 0.02
LEVEL = np.zeros(3)
#: a walking pose: legs at different phases of a stride, 0.2-0.5 rad from the stand
MID_STRIDE = robot.DEFAULT_POSE + np.array([0.05, 0.4, -0.5, -0.05, -0.3, 0.2, 0.0, -0.35, 0.45, 0.08, 0.25, -0.3])


def trajectory(q0, step=PERIOD, extra=0.5):
    ts = np.arange(0.0, duration(q0) + extra, step)
    return ts, [soft_stop_target(q0, t) for t in ts]


def test_phases_in_order_and_it_ends_in_damping():
    ts, targets = trajectory(MID_STRIDE)
    phases = [t.phase for t in targets]
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert order == [Phase.STAND, Phase.HOLD, Phase.LOWER, Phase.DAMP]
    assert duration(MID_STRIDE) == pytest.approx(STAND_S + HOLD_S + LOWER_S)
    last = targets[-1]
    assert last.damping and np.all(last.kp == 0) and np.allclose(last.kd, safety.DAMPING_KD)
    assert soft_stop_target(MID_STRIDE, 100.0).damping  # and stays damping


def test_stand_hold_and_lower_use_the_stand_up_gains():
    _, targets = trajectory(MID_STRIDE)
    held = [t for t in targets if not t.damping]
    kp, kd = safety.stand_gains()
    assert held and all(np.array_equal(t.kp, kp) and np.array_equal(t.kd, kd) for t in held)


def test_starts_at_the_measured_pose_and_moves_monotonically_to_the_stand_then_the_crouch():
    ts, targets = trajectory(MID_STRIDE, step=0.002)
    assert np.allclose(targets[0].q_des, MID_STRIDE)
    q = np.array([t.q_des for t in targets])
    phase = np.array([t.phase for t in targets])
    for name, start, end in ((Phase.STAND, MID_STRIDE, robot.DEFAULT_POSE), (Phase.LOWER, robot.DEFAULT_POSE,
                                                                             CROUCH_POSE)):
        seg = q[phase == name]
        direction = np.sign(end - start)
        steps = np.diff(seg, axis=0) * direction  # each joint moves only towards its end
        assert np.all(steps >= -1e-12), name
        lo, hi = np.minimum(start, end) - 1e-9, np.maximum(start, end) + 1e-9
        assert np.all((seg >= lo) & (seg <= hi)), name
    assert np.allclose(q[phase == Phase.HOLD], robot.DEFAULT_POSE)
    # the crouch is reached before damping starts
    assert np.allclose(q[phase == Phase.LOWER][-1], CROUCH_POSE, atol=1e-3)


@pytest.mark.parametrize("q0", [MID_STRIDE, robot.FOLD_POSE, robot.STAND_POSE], ids=["stride", "folded", "stand"])
def test_every_step_is_within_the_target_rate_limit_and_the_joint_limits(q0):
    _, targets = trajectory(q0)
    q = np.array([t.q_des for t in targets if not t.damping])
    assert np.max(np.abs(np.diff(q, axis=0))) <= safety.MAX_TARGET_STEP_RAD / 2
    assert np.all(q >= safety.JOINT_LOWER - 1e-12) and np.all(q <= safety.JOINT_UPPER + 1e-12)


def test_a_pose_outside_the_target_limits_starts_from_the_clamp():
    q0 = robot.DEFAULT_POSE.copy()
    q0[2] = -0.3  # a hyper-extended knee
    start = soft_stop_target(q0, 0.0).q_des
    assert start[2] == pytest.approx(safety.JOINT_LOWER[2]) and np.allclose(np.delete(start, 2), np.delete(q0, 2))


def test_a_far_pose_takes_longer_to_stand():
    assert duration(robot.FOLD_POSE) > duration(MID_STRIDE)  # 1.08 rad at 2 rad/s: 0.54 s
    assert duration(robot.FOLD_POSE) == pytest.approx(1.08 / 2.0 + HOLD_S + LOWER_S, abs=0.01)


# --- damping at once --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "q, rpy, why",
    [
        (MID_STRIDE, np.array([0.55, 0.0, 0.0]), "tilted"),
        (MID_STRIDE, np.array([0.0, -0.5, 0.0]), "tilted"),
        (np.where(np.arange(12) == 4, np.nan, MID_STRIDE), LEVEL, "non-finite"),
        (MID_STRIDE, np.array([np.nan, 0.0, 0.0]), "not finite"),
        (None, LEVEL, "no measured pose"),
    ],
    ids=["roll", "pitch at the limit", "NaN joint", "NaN orientation", "no state"],
)
def test_tilt_or_a_bad_state_damps_at_once(q, rpy, why):
    assert not unsafe_to_stand(q, rpy).ok
    stop = SoftStop.begin(q, rpy, t0=10.0)
    assert stop.damped_at_once and why in stop.damp_reason
    for t in (10.0, 10.02, 11.0):
        target = stop.target(t)
        assert target.damping and np.all(target.kp == 0) and np.allclose(target.kd, safety.DAMPING_KD)
        assert np.all(np.isfinite(target.q_des))


def test_a_level_robot_stands_and_lowers():
    stop = SoftStop.begin(MID_STRIDE, np.array([0.2, -0.3, 1.0]), t0=5.0)
    assert not stop.damped_at_once and stop.damping_from() == pytest.approx(5.0 + duration(MID_STRIDE))
    assert stop.target(5.0).phase == Phase.STAND and stop.target(5.0 + duration(MID_STRIDE) + 0.01).damping


def test_nothing_holding_the_robot_up_damps_at_once():
    stop = SoftStop.begin(MID_STRIDE, LEVEL, t0=0.0, holding=False)
    assert stop.damped_at_once and stop.target(0.0).damping


def test_a_stop_under_way_switches_to_damping_at_once():
    stop = SoftStop.begin(MID_STRIDE, LEVEL, t0=0.0)
    assert stop.target(0.5).phase in (Phase.HOLD, Phase.LOWER)
    stop.damp_now(0.6, "tilted")
    assert stop.target(0.58).phase != Phase.DAMP  # before the switch: the stop as planned
    assert stop.target(0.6).damping and stop.target(0.62).damping and stop.damp_reason == "tilted"
    assert not stop.damped_at_once and stop.damping_from() == pytest.approx(0.6)
