"""The reality-gap evaluation: strict ``--perturb`` parsing, each perturbation changes the twin, one tiny run."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from eat_deploy.errors import UserError
from eat_deploy.learning.gap import GAP_SUITE, NOMINAL, Perturbation, parse_perturb, perturbations
from lcm_types.channels import TWIN_CONTROL
from sim_twin import robot
from sim_twin.twin import CONTROL_TICK, JointCommand, Twin

ROOT = Path(__file__).resolve().parent.parent
KNEES = np.array([j % 3 == 2 for j in range(12)])


def twin_of(text: str, **kw) -> Twin:
    return Twin(**parse_perturb(text).twin_kwargs(), **kw) if text else Twin(**kw)


# --- parsing -------------------------------------------------------------------------------------------------
def test_parse_good_values_and_labels():
    p = parse_perturb("latency_ms=20, knee_gain=1.6,velocity=robot")
    assert p.values == {"latency_ms": 20.0, "knee_gain": 1.6, "velocity": "robot"}
    assert p.label == "latency_ms=20,knee_gain=1.6,velocity=robot"
    assert parse_perturb(p.label) == p
    sill = parse_perturb("terrain=sill").terrain()
    assert sill.kind == "sill" and sill.sill_height == pytest.approx(0.04)  # the documented default
    assert parse_perturb("terrain=rough,rough_cm=3").terrain().rough_height == pytest.approx(0.03)


@pytest.mark.parametrize("text", ["", "latency_ms", "=3", "latency=3", "latency_ms=abc", "latency_ms=-1",
                                  "latency_ms=nan", "friction=0", "estimator=kalman", "terrain=stairs",
                                  "rough_cm=2", "terrain=sill,rough_cm=2", "latency_ms=1,latency_ms=2",
                                  "payload_x_m=0.1", "kp_scale=1,"])
def test_parse_bad_is_one_line_exit_2(text):
    with pytest.raises(UserError) as err:
        parse_perturb(text)
    assert err.value.exit_code == 2 and "\n" not in str(err.value) and str(err.value).startswith("--perturb")


def test_suite_is_nominal_then_one_perturbation_each_and_cli_refuses_bad_key():
    perts = perturbations(None, "gap")
    assert perts[0].label == NOMINAL and not perts[0].values
    assert [p.label for p in perts[1:]] == [parse_perturb(t).label for t, _ in GAP_SUITE]
    with pytest.raises(UserError):
        perturbations(None, "hard")
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "eval", "--policy", "ppo-single", "--perturb",
                        "latncy_ms=5"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "latncy_ms" in r.stderr
    assert "Traceback" not in r.stderr


# --- each perturbation changes the twin -------------------------------------------------------------------------
def test_latency_delays_the_command():
    def applied_after(twin: Twin, seconds: float) -> bool:
        twin.set_command(JointCommand.spi_debug(robot.DEFAULT_POSE, np.full(12, 20.0), np.full(12, 0.5)))
        twin.step(round(seconds / twin.dt))
        return twin.command.enabled

    assert applied_after(twin_of(""), CONTROL_TICK)
    late = twin_of("latency_ms=20")
    assert late.latency_s == pytest.approx(0.02)
    assert not applied_after(late, 0.018)
    late.step(round(0.004 / late.dt))
    assert late.command.enabled


def _pd_torque(twin: Twin) -> np.ndarray:
    """Joint torques one tick after a 0.1 rad PD step on the stand (kd 0: the kp part alone)."""
    twin.set_command(JointCommand.spi_debug(robot.DEFAULT_POSE + 0.1, np.full(12, 20.0), np.zeros(12)))
    twin.step(1)
    twin.step(1)
    return twin.data.actuator_force.copy()


def test_knee_gain_and_kp_scale_change_the_actuator_law():
    base = _pd_torque(twin_of("", fixed_base=True))
    knee = _pd_torque(twin_of("knee_gain=1.6", fixed_base=True))
    soft = _pd_torque(twin_of("kp_scale=0.7", fixed_base=True))
    assert np.allclose(knee[KNEES], 1.6 * base[KNEES], rtol=0.02) and np.allclose(knee[~KNEES], base[~KNEES])
    assert np.allclose(soft, 0.7 * base, rtol=0.02)


def test_friction_payload_and_offset():
    assert twin_of("friction=0.3").model.geom("floor").friction[0] == pytest.approx(0.3)
    nominal = twin_of("")
    trunk = nominal.model.body("trunk").id
    heavy = twin_of("payload_kg=3")
    assert heavy.model.body_mass.sum() == pytest.approx(nominal.model.body_mass.sum() + 3.0)
    ahead = twin_of("payload_kg=1,payload_x_m=0.1")
    m0 = nominal.model.body_mass[trunk]
    assert ahead.model.body_ipos[trunk][0] == pytest.approx(0.1 / (m0 + 1.0))


def test_imu_bias_tilts_every_orientation_reading():
    for est in ("cheater", "robot"):
        nominal, tilted = twin_of("", estimator=est), twin_of("imu_bias_deg=3", estimator=est)
        pitch = tilted.state().rpy[1] - nominal.state().rpy[1]
        assert math.degrees(pitch) == pytest.approx(3.0, abs=0.05)
    assert math.degrees(tilted.imu()[5] - nominal.imu()[5]) == pytest.approx(3.0, abs=0.05)


def test_joint_offset_is_on_the_readings_not_the_joints():
    nominal, off = twin_of(""), twin_of("joint_offset_rad=0.05")
    assert np.allclose(off.state().q - nominal.state().q, 0.05)
    assert np.allclose(off.data.qpos, nominal.data.qpos)


def test_the_twin_reports_the_robots_estimate_not_truth():
    twin = twin_of("")
    assert twin.estimator == "robot"
    twin.push(np.array([1.0, 0.0, 0.0]))
    twin.step(240)  # the shove's 50 ms and 10 more
    truth = twin.data.qvel[0]
    s = twin.state()
    assert np.allclose(s.v_world, twin._estimate["v_world"])
    assert abs(s.v_world[0] - truth) > 0.05
    cheat = twin_of("").with_params(estimator="cheater")
    cheat.push(np.array([1.0, 0.0, 0.0]))
    cheat.step(240)
    assert cheat.state().v_world[0] == pytest.approx(cheat.data.qvel[0], abs=1e-9)


def _ground_height(twin: Twin, x: float, y: float = 0.0) -> float:
    """Height of the ground at (x, y), by a ray from above (the robot's geoms excluded)."""
    geomid = np.zeros(1, dtype=np.int32)
    robot_body = twin.model.body("trunk").id
    d = mujoco.mj_ray(twin.model, twin.data, np.array([x, y, 1.0]), np.array([0.0, 0.0, -1.0]), None, 1, robot_body,
                      geomid)
    return 1.0 - d


def test_sill_and_rough_terrain_have_relief_and_count_as_ground():
    sill = twin_of("terrain=sill,sill_cm=4")
    assert _ground_height(sill, 0.9) == pytest.approx(0.0, abs=1e-6)
    assert _ground_height(sill, 1.02) == pytest.approx(0.04, abs=1e-6)
    assert _ground_height(sill, 1.2) == pytest.approx(0.0, abs=1e-6)
    assert sill.model.geom("sill").id in sill._ground
    rough = twin_of("terrain=rough,rough_cm=2")
    heights = [_ground_height(rough, 0.5 + 0.2 * i, 0.1) for i in range(20)]
    assert _ground_height(rough, 0.0) == pytest.approx(0.0, abs=1e-6)  # the start is clear
    assert max(heights) <= 0.02 + 1e-6 and np.std(heights) > 0.002



def test_set_terrain_over_lcm_refuses_the_kinds_the_message_cannot_carry():
    """eat_twin_control has a step's fields only: a rough or sill code is refused (counted, said), not made flat."""
    import lcm

    from lcm_types import eat_twin_control_t
    from sim_twin.server import TwinControl, TwinServer
    from sim_twin.terrain import Terrain

    lc = lcm.LCM("memq://")
    server = TwinServer(Twin(terrain=Terrain("sill")), lc)
    msg = eat_twin_control_t()
    msg.command, msg.terrain = TwinControl.SET_TERRAIN, 3
    lc.publish(TWIN_CONTROL, msg.encode())
    server.poll()
    assert server.stats.bad_commands == 1 and server.twin.terrain.kind == "sill"
    assert "code 3 is not one eat_twin_control carries" in server.last_error and "--terrain" in server.last_error
    msg.terrain = 1
    lc.publish(TWIN_CONTROL, msg.encode())
    server.poll()
    assert server.stats.bad_commands == 1 and server.twin.terrain.kind == "step"
    server.close()

# --- end to end ----------------------------------------------------------------------------------------------
def test_eval_perturb_end_to_end(tmp_path):
    out = tmp_path / "gap"
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "eval", "--policy", "ppo-single", "--perturb",
                        "friction=0.3", "--trials", "1", "--seconds", "1.5", "--json", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    assert res["perturbations"] == [NOMINAL, "friction=0.3"] and res["embodiment"] == [0.3, 0.195, 0.195]
    cells = res["policies"]["ppo-single"]["cells"]
    assert cells[NOMINAL]["distance_m"] > 0.1 and cells[NOMINAL]["fall_rate"] == 0.0
    assert cells["friction=0.3"]["of_nominal"] == pytest.approx(
        cells["friction=0.3"]["distance_m"] / cells[NOMINAL]["distance_m"], abs=1e-2)
    assert json.loads((out / "gap.json").read_text())["policies"].keys() == res["policies"].keys()
    assert (out / "gap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert Perturbation().label == NOMINAL
