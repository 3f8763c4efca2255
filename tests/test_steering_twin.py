"""Steering acceptance in the twin: a scripted ``gamepad_lcmt`` on ``interface`` turns the robot 90 degrees and
then stops it (issue: heading change within 20 % of 90 degrees; speed under 0.05 m/s within 1.5 s of centring
the sticks).  Twin and controller in one process over memq (lock step, deterministic), the controller steering
a command-conditioned policy exactly as ``eat-deploy run`` does."""

from __future__ import annotations

import math

import numpy as np

from eat_deploy.control.in_process import build_in_process
from eat_deploy.control.modes import Mode
from eat_deploy.control.steering import DEAD_ZONE, RATE_LIMIT
from eat_deploy.policy.base import load_policy
from lcm_types import gamepad_lcmt
from lcm_types.channels import GAMEPAD
from sim_twin.embodiment import Embodiment

POLICY = "expert-v2-trial"
SHAPE = Embodiment(0.3, 0.2, 0.2)
YAW_RATE = 0.6  # rad/s, the turn the sticks ask for
WALK = 0.4  # m/s


def stick_for(value: float, top: float) -> float:
    """The stick deflection asking for ``value`` on an axis whose full deflection is ``top``."""
    return math.copysign(DEAD_ZONE + (1 - DEAD_ZONE) * abs(value) / top, value) if value else 0.0


def publish(lc, lx=0.0, ly=0.0, rx=0.0) -> None:
    m = gamepad_lcmt()
    m.leftStickAnalog, m.rightStickAnalog = [lx, ly], [rx, 0.0]
    lc.publish(GAMEPAD, m.encode())


def test_a_scripted_gamepad_turns_the_twin_90_degrees_and_stops_it():
    loop, ctrl, server, _ = build_in_process(load_policy(POLICY), SHAPE, seconds=None,
                                             config_overrides={"steer": True})
    dt = ctrl.config.period
    sticks = {"lx": 0.0, "ly": 0.0, "rx": 0.0}
    phase, t_phase, yaw_asked, heading0, speeds = "settle", 0.0, 0.0, 0.0, []

    def elapsed() -> float:
        return ctrl.clock() - t_phase

    for _ in range(int(40 / dt)):
        publish(ctrl.lc, **sticks)
        loop.step()
        if ctrl.done:
            break
        if ctrl.mode != Mode.POLICY:
            continue
        if phase == "settle" and elapsed() > 1.0 and ctrl.policy_seconds() > 1.0:  # standing, zero command
            phase, t_phase, heading0 = "turn", ctrl.clock(), ctrl.heading_change
            sticks = {"lx": 0.0, "ly": stick_for(WALK, 1.0), "rx": -stick_for(YAW_RATE, 1.0)}
        elif phase == "turn":
            yaw_asked += ctrl.command[2] * dt
            if yaw_asked + ctrl.command[2] ** 2 / (2 * RATE_LIMIT[2]) >= math.pi / 2:  # the ramp-down completes it
                phase, t_phase = "straight", ctrl.clock()
                sticks = {"lx": 0.0, "ly": stick_for(WALK, 1.0), "rx": 0.0}
        elif phase == "straight" and elapsed() > 2.0:
            phase, t_phase = "stop", ctrl.clock()
            turned = ctrl.heading_change - heading0
            sticks = {"lx": 0.0, "ly": 0.0, "rx": 0.0}
        elif phase == "stop":
            speeds.append((elapsed(), float(np.linalg.norm(ctrl.state.estimate.v_body[:2]))))
            if elapsed() > 3.0:
                break
    ctrl.interrupt()
    loop.run()
    assert phase == "stop", (phase, ctrl.stop_reason)
    assert not ctrl.fell and not server.twin.fallen()
    print(f"heading change {math.degrees(turned):.1f} deg for 90 deg asked")
    assert abs(turned - math.pi / 2) <= 0.2 * math.pi / 2, math.degrees(turned)
    window = [v for t, v in speeds if 1.25 <= t <= 1.5]  # a quarter-second mean: the gait's sway averages out
    print(f"speed 1.25-1.5 s after centring: {np.mean(window):.3f} m/s")
    assert window and np.mean(window) < 0.05, speeds[::10]
