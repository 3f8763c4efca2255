"""run reads the IMU: the own velocity estimate needs ``microstrain``; a missing or stale IMU stream is a fault.

In-process (memq, lock step) against the real twin; the twin's ``muted`` channels stop a sensor while the
legs go on, as a dead IMU cable would.
"""

from __future__ import annotations

import numpy as np

from eat_deploy.control.controller import Mode
from eat_deploy.control.in_process import build_in_process
from eat_deploy.control.safety import SafetyEvent
from eat_deploy.control.setup import resolve_policy
from eat_deploy.exit_codes import ExitCode
from lcm_types.channels import COMMAND, IMU, OWN_ESTIMATE
from lcm_types.fast import decode_leg_control_command, decode_state_estimator
from sim_twin.embodiment import Embodiment

E = Embodiment(0.30, 0.195, 0.195)


def _make(seconds=None, **overrides):
    loop, ctrl, server, _ = build_in_process(resolve_policy("eat"), E, seconds=seconds, config_overrides=overrides)
    sent, estimates = [], []
    ctrl.lc.subscribe(COMMAND, lambda c, d: sent.append(decode_leg_control_command(d)))
    ctrl.lc.subscribe(OWN_ESTIMATE, lambda c, d: estimates.append(decode_state_estimator(d)))
    return loop, ctrl, server, sent, estimates


def _steps(loop, n):
    for _ in range(n):
        loop.step()


def test_no_imu_refuses_to_start_and_sends_nothing_but_damping():
    loop, ctrl, server, sent, _ = _make(wait_timeout=0.3)
    server.muted.add(IMU)
    _steps(loop, 40)
    assert ctrl.done and ctrl.exit_code == ExitCode.REFUSED
    assert IMU in ctrl.stop_reason and "--velocity robot" in ctrl.stop_reason
    assert sent and all(np.all(c["kp_joint"] == 0) for c in sent)  # damping only: never stood up


def test_stale_imu_while_walking_damps_with_its_own_exit_code():
    loop, ctrl, server, sent, estimates = _make()
    while ctrl.mode != Mode.POLICY:
        loop.step()
    _steps(loop, 25)  # half a second of walking on the own estimate
    assert estimates and estimates[-1]["vBody"][0] > 0.1  # it sees itself walk forward
    n = len(sent)
    server.muted.add(IMU)
    _steps(loop, 30)
    assert ctrl.done and ctrl.exit_code == ExitCode.STALE_IMU
    assert [e.code for e in ctrl.events] == [SafetyEvent.STALE_IMU]
    after = sent[n:]
    # 20, 40 ms: the last sample is still fresh (limit 50 ms); then damping, not a soft stop
    assert after[0]["kp_joint"][0] > 0 and all(np.all(c["kp_joint"] == 0) for c in after[3:])


def test_the_robot_velocity_needs_no_imu():
    loop, ctrl, server, _, estimates = _make(seconds=0.5, velocity="robot")
    server.muted.add(IMU)
    loop.run()
    assert ctrl.exit_code == ExitCode.OK and ctrl.summary()["velocity"] == "robot"
    assert not estimates  # no IMU: no own estimate to publish
