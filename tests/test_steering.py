"""Gamepad steering (eat_deploy.control.steering): DesiredStateCommand's axes and signs, dead band, ranges,
rate limit, the stand/walk toggle and the stale stream; and ``--command`` parsing."""

from __future__ import annotations

import numpy as np
import pytest

from eat_deploy.cli_common import parse_command
from eat_deploy.control.steering import DEAD_ZONE, RATE_LIMIT, STALE_S, Steering, Sticks, stick_axis, stick_command
from eat_deploy.errors import UserError
from sim_twin.policy_io import COMMAND_RANGES


def sticks(lx=0.0, ly=0.0, rx=0.0, ry=0.0, toggle=False, t=0.0) -> Sticks:
    return Sticks((lx, ly), (rx, ry), toggle, t)


def test_axes_and_signs_are_desired_state_commands():
    (vx_lo, vx_hi), (vy_lo, vy_hi), (wz_lo, wz_hi) = COMMAND_RANGES
    # left stick up: forward at the top of the range; left stick right (+x): -vy (to the robot's right)
    assert np.allclose(stick_command(sticks(ly=1.0)), [vx_hi, 0, 0])
    assert np.allclose(stick_command(sticks(ly=-1.0)), [vx_lo, 0, 0])
    assert np.allclose(stick_command(sticks(lx=1.0)), [0, vy_lo, 0])
    assert np.allclose(stick_command(sticks(lx=-1.0)), [0, vy_hi, 0])
    # right stick right (+x): negative yaw rate (clockwise seen from above, a right turn)
    assert np.allclose(stick_command(sticks(rx=1.0)), [0, 0, wz_lo])
    assert np.allclose(stick_command(sticks(rx=-1.0)), [0, 0, wz_hi])
    assert np.allclose(stick_command(sticks(ry=1.0)), 0)  # the right stick's y steers nothing


def test_dead_band_then_linear_and_clipped():
    assert stick_axis(DEAD_ZONE * 0.99, -1, 1) == 0.0 and stick_axis(-DEAD_ZONE, -1, 1) == 0.0
    half = DEAD_ZONE + (1 - DEAD_ZONE) / 2
    assert stick_axis(half, -0.3, 1.0) == pytest.approx(0.5) and stick_axis(-half, -0.3, 1.0) == pytest.approx(-0.15)
    assert stick_axis(3.0, -0.3, 1.0) == 1.0  # a reading beyond the stick's travel is the top of the range


def test_the_command_is_rate_limited_and_a_stale_or_missing_stream_brings_it_to_zero():
    dt = 0.02
    steer = Steering()
    full = sticks(ly=1.0, rx=-1.0)
    cmd = steer.update(full, 0.0, dt)
    assert np.allclose(cmd, RATE_LIMIT * dt * [1, 0, 1])  # one step's worth, not the stick's value
    for k in range(1, 100):
        cmd = steer.update(sticks(ly=1.0, rx=-1.0, t=k * dt), k * dt, dt)
    assert np.allclose(cmd, [1.0, 0, 1.0])
    # the stream stops: the last reading is held for STALE_S, then the command ramps to zero
    t_last = 99 * dt
    held = steer.update(sticks(ly=1.0, rx=-1.0, t=t_last), t_last + STALE_S - dt, dt)
    assert np.allclose(held, [1.0, 0, 1.0])
    for k in range(60):
        cmd = steer.update(sticks(ly=1.0, rx=-1.0, t=t_last), t_last + STALE_S + k * dt, dt)
    assert np.allclose(cmd, 0)
    assert np.allclose(Steering().update(None, 0.0, dt), 0)


def test_the_toggle_switches_stand_and_walk_on_its_press_edge():
    dt, steer = 0.02, Steering()
    assert steer.walking  # run --yes starts in walk
    for k in range(100):  # the toggle held from start-up is not a press
        steer.update(sticks(ly=1.0, toggle=True, t=k * dt), k * dt, dt)
    assert steer.walking and steer.toggles == 0
    steer.update(sticks(ly=1.0, t=2.0), 2.0, dt)
    steer.update(sticks(ly=1.0, toggle=True, t=2.02), 2.02, dt)  # press: stand
    assert not steer.walking and steer.toggles == 1
    for k in range(100):  # standing: the sticks are ignored, the command ramps to zero
        cmd = steer.update(sticks(ly=1.0, toggle=True, t=2.04 + k * dt), 2.04 + k * dt, dt)
    assert np.allclose(cmd, 0) and not steer.walking


def test_command_option_parsing():
    assert parse_command(None) is None
    assert parse_command("0.5,0,-0.2") == (0.5, 0.0, -0.2)
    for bad, why in (("1,2", "three"), ("a,b,c", "three numbers"), ("nan,0,0", "finite"),
                     ("1.2,0,0", "vx 1.2 is outside"), ("0,0,-1.5", "yaw -1.5 is outside")):
        with pytest.raises(UserError, match=why):
            parse_command(bad)


def test_a_fixed_command_is_refused_for_a_policy_that_takes_none():
    from eat_deploy.control.setup import check_command_fits
    from eat_deploy.policy.base import load_policy

    check_command_fits(load_policy("expert-v2-trial"), (0.0, 0.0, 0.5))  # command-conditioned: fine
    check_command_fits(load_policy("ppo-single"), None)  # no --command: fine
    with pytest.raises(UserError, match="takes no velocity command"):
        check_command_fits(load_policy("ppo-single"), (0.0, 0.0, 0.5))


def test_a_command_just_outside_the_range_shows_the_value_given():
    import pytest

    from eat_deploy.control.steering import check_command

    with pytest.raises(ValueError, match=r"yaw -1\.0000001 is outside"):
        check_command([0.5, 0.0, -1.0000001])


def test_a_huge_embodiment_value_is_shown_short():
    import pytest

    from sim_twin.embodiment import Embodiment, EmbodimentError

    with pytest.raises(EmbodimentError) as exc:
        Embodiment.parse("1e308,0.2,0.2")
    assert "1e+308" in str(exc.value) and len(str(exc.value)) < 100, str(exc.value)
