"""eat-deploy calibrate: morphology records, joint zero offsets, twin identification."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lcm_types.channels import LEG_DATA
from sim_twin import robot

runner = CliRunner()


def cli(*args: str, input: str | None = None):
    from eat_deploy.cli import app

    return runner.invoke(app, list(args), input=input)


# --- morphology ---------------------------------------------------------------------------------------
def test_morphology_record_from_options_is_read_by_run(tmp_path):
    from eat_deploy.control.morphology import load_morphology

    out = tmp_path / "m.json"
    r = cli("calibrate", "morphology", "--spacers", "S10,S10", "--front-tube", "T22", "--hind-tube", "T18",
            "--front-tibia", "0.2203", "--operator", "ada", "--no-input", "--out", str(out), "--json")
    assert r.exit_code == 0, r.output
    rec = json.loads(out.read_text())
    assert rec["embodiment"] == [0.29, 0.2203, 0.18]  # 0.27 + 2 x 1 cm; measured front; catalogue hind
    assert rec["parts"] == {"torso_spacers": ["S10", "S10"], "front_tube": "T22", "hind_tube": "T18"}
    assert rec["measured"]["front_tibia_m"] == 0.2203 and rec["operator"] == "ada" and rec["date"]
    e, _ = load_morphology(out)
    assert e.to_list() == [0.29, 0.2203, 0.18]


def test_morphology_interactive(tmp_path):
    out = tmp_path / "m.json"
    # spacers, hip-to-hip (measured), front tube, hind tube, front length, hind length (Enter: catalogue), operator
    r = cli("calibrate", "morphology", "--out", str(out), input="S40\n0.391\nT20\nT20\n0.2010\n\nbob\n")
    assert r.exit_code == 0, r.output
    rec = json.loads(out.read_text())
    assert rec["embodiment"] == [0.311, 0.201, 0.2]  # torso from the measured hip-to-hip through the mapping
    assert rec["sources"] == {"torso": "measured hip-to-hip", "front_tibia": "measured",
                              "hind_tibia": "catalogue measured_m"}
    assert rec["operator"] == "bob" and rec["warnings"] == [] and rec["nominal"]["torso"] == 0.31
    # a hip-to-hip that does not match the stack is recorded, with a warning
    r = cli("calibrate", "morphology", "--spacers", "S40", "--hip-to-hip", "0.42", "--front-tube", "T20",
            "--hind-tube", "T20", "--no-input", "--out", str(out))
    assert r.exit_code == 0 and "should give 0.3100" in r.output


def test_morphology_refuses_unknown_parts_and_bad_shapes(tmp_path):
    r = cli("calibrate", "morphology", "--spacers", "S99", "--front-tube", "T20", "--hind-tube", "T20",
            "--no-input", "--out", str(tmp_path / "x.json"))
    assert r.exit_code != 0 and "S99" in str(r.exception)
    assert not (tmp_path / "x.json").exists()


def test_morphology_takes_the_build_sheets_notation_and_the_wizards_limits(tmp_path):
    """``--spacers S10+S10+S10`` as the wizard's build sheet writes it; a tube length is refused more than 10 mm
    off its nominal, here and in the wizard alike (one rule: calibration.parts.check_measured)."""
    from calibration.parts import load_catalogue
    from eat_deploy.evolve import inputs

    out = tmp_path / "m.json"
    base = ["calibrate", "morphology", "--front-tube", "T20", "--hind-tube", "T20", "--no-input", "--json"]
    r = cli(*base, "--spacers", "S10+S10+S10", "--out", str(out))
    assert r.exit_code == 0, r.output
    rec = json.loads(out.read_text())
    assert rec["parts"]["torso_spacers"] == ["S10", "S10", "S10"] and rec["embodiment"] == [0.3, 0.2, 0.2]
    tube = load_catalogue().tube("T20")
    for length, ok in (("0.25", False), ("0.2101", False), ("0.209", True), ("0.1901", True), ("0.1899", False)):
        out = tmp_path / f"m-{length}.json"
        r = cli(*base, "--spacers", "none", "--front-tibia", length, "--out", str(out))
        if ok:
            assert r.exit_code == 0, r.output
            assert json.loads(out.read_text())["warnings"] == [
                f"front tube T20: measured {float(length):.4f} m, the catalogue lists 0.2000 m"]
            assert inputs.parse_measured(length, tube, 0.2) == float(length)
        else:
            assert r.exit_code != 0 and "more than 10 mm from its nominal 0.200 m" in str(r.exception), length
            assert not out.exists()
            with pytest.raises(inputs.InputError, match="more than 10 mm from its nominal 0.200 m"):
                inputs.parse_measured(length, tube, 0.2)


# --- joint offsets -------------------------------------------------------------------------------------
def write_pose_log(path: Path, q: np.ndarray, seconds: float = 2.0, noise: float = 0.001, moving_first: float = 0.5):
    import lcm

    from lcm_types.fast import encode_leg_control_data

    rng = np.random.default_rng(0)
    log = lcm.EventLog(str(path), "w", overwrite=True)
    z = np.zeros(12)
    for k in range(int(seconds / 0.002)):
        t = k * 0.002
        qk = q + rng.normal(0, noise, 12) + (0.3 * np.sin(10 * t) if t < moving_first else 0.0)
        log.write_event(1_700_000_000_000_000 + int(t * 1e6), LEG_DATA,
                        encode_leg_control_data(qk, z, z, z, z))
    log.close()


def test_joint_offsets_from_the_fold_pose(tmp_path):
    from calibration.joints import apply_offsets, command_offsets, load_offsets

    truth = np.random.default_rng(3).uniform(-0.05, 0.05, 12)
    log = tmp_path / "fold.lcmlog"
    write_pose_log(log, robot.FOLD_POSE + truth)
    out = tmp_path / "offsets.json"
    r = cli("calibrate", "joints", str(log), "--pose", "fold", "--out", str(out), "--json")
    assert r.exit_code == 0, r.output
    rec = json.loads(out.read_text())
    assert rec["pose"] == "fold" and rec["samples"] >= 400 and rec["window_s"][0] >= 0.5
    off = load_offsets(out)
    np.testing.assert_allclose(off, truth, atol=3e-4)
    q_measured = robot.DEFAULT_POSE + truth
    np.testing.assert_allclose(apply_offsets(q_measured), robot.DEFAULT_POSE, atol=3e-4)  # last loaded
    np.testing.assert_allclose(command_offsets(robot.DEFAULT_POSE, off), q_measured, atol=3e-4)


def test_joint_offsets_refuse_a_moving_robot_or_a_wrong_pose(tmp_path):
    log = tmp_path / "moving.lcmlog"
    write_pose_log(log, robot.FOLD_POSE, moving_first=10.0)
    r = cli("calibrate", "joints", str(log), "--out", str(tmp_path / "o.json"))
    assert r.exit_code != 0 and "not still" in str(r.exception)
    log2 = tmp_path / "stand.lcmlog"
    write_pose_log(log2, robot.DEFAULT_POSE)  # standing, not folded
    r = cli("calibrate", "joints", str(log2), "--pose", "fold", "--out", str(tmp_path / "o.json"))
    assert r.exit_code != 0 and "fold pose" in str(r.exception)
    r = cli("calibrate", "joints", str(log2), "--pose", "straight", "--out", str(tmp_path / "o.json"))
    assert r.exit_code != 0


def test_load_offsets_defaults_and_validation(tmp_path):
    from calibration.joints import OffsetError, load_offsets

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"offsets": [0.0] * 11}))
    with pytest.raises(OffsetError):
        load_offsets(bad)
    bad.write_text(json.dumps({"offsets": [0.9] + [0.0] * 11}))
    with pytest.raises(OffsetError, match="recalibrate"):
        load_offsets(bad)


# --- where the commands write -------------------------------------------------------------------------------
def test_calibrate_writes_below_the_working_directory_and_run_reads_it_back(tmp_path, monkeypatch):
    """Without --out, joints and morphology write ./runs/calibrate/..., never the package's
    calibration/data; load_offsets() (what `eat-deploy run` uses) then finds the new offsets first."""
    from calibration import DATA_DIR
    from calibration.joints import DEFAULT_PATH, load_offsets

    bundled = sorted(p.name for p in DATA_DIR.rglob("*"))
    shipped = load_offsets(DEFAULT_PATH) if DEFAULT_PATH.is_file() else np.zeros(12)
    log = tmp_path / "fold.lcmlog"
    truth = np.linspace(-0.04, 0.04, 12)
    write_pose_log(log, robot.FOLD_POSE + truth)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    np.testing.assert_array_equal(load_offsets(), shipped)  # nothing calibrated here: the bundled default
    r = cli("calibrate", "joints", str(log))
    assert r.exit_code == 0, r.output
    assert (work / "runs/calibrate/joint_offsets.json").is_file()
    np.testing.assert_allclose(load_offsets(), truth, atol=3e-4)
    r = cli("calibrate", "morphology", "--spacers", "none", "--front-tube", "T20", "--hind-tube", "T20",
            "--no-input", "--json")
    assert r.exit_code == 0, r.output
    written = Path(json.loads(r.stdout)["path"])
    assert not written.is_absolute() and written.parts[:3] == ("runs", "calibrate", "morphology")
    assert (work / written).is_file()
    assert sorted(p.name for p in DATA_DIR.rglob("*")) == bundled
    monkeypatch.chdir(tmp_path)
    np.testing.assert_array_equal(load_offsets(), shipped)  # another working directory: not found there


def test_unwritable_outputs_are_refused_before_any_work(tmp_path):
    """Each output is checked first: a path below a file, or a folder where a file goes, is one line,
    exit 2, and the fit (or the log reading) never starts."""
    import subprocess
    import sys

    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a folder")
    not_a_log = tmp_path / "x.lcmlog"
    not_a_log.write_text("not read: the output is checked first")
    for args in (("calibrate", "twin", str(not_a_log), "--out", str(blocker / "t.json")),
                 ("calibrate", "joints", str(not_a_log), "--out", str(tmp_path)),
                 ("calibrate", "morphology", "--no-input", "--out", str(blocker / "m" / "r.json"))):
        r = cli(*args)
        assert r.exit_code != 0 and getattr(r.exception, "exit_code", None) == 2, (args, r.output)
        assert "cannot write" in str(r.exception), args
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "calibrate", "twin", str(not_a_log), "--out",
                        str(blocker / "t.json")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot write the twin parameter file" in lines[0] and "is a file" in lines[0]


# --- twin identification --------------------------------------------------------------------------------
TRUTH = dict(latency_s=0.006, gain_scale=np.tile([1.0, 1.1, 1.6], 4) * np.r_[1, 1, 1, 0.95, 1, 1, 1, 1, 1.05, 1, 1, 1],
             damping=np.array([0.03, 0.04, 0.06]), friction=np.array([0.3, 0.25, 0.4]),
             torque_limit=np.array([15.0, 16.0, 22.0]))


def test_calibrate_twin_recovers_perturbed_parameters(tmp_path):
    """A twin with known perturbed parameters (knee gain x1.6, 6 ms latency, ...) makes the log;
    `calibrate twin` starts from the defaults and must recover them."""
    from calibration.twin_id import TICK, TwinParams, excitation
    from sim_twin.twin_params import load_twin_params

    truth = TwinParams(**TRUTH)
    truth_file = tmp_path / "truth.json"
    from sim_twin.twin_params import save_twin_params

    save_twin_params(truth_file, **truth.file_values())
    log = tmp_path / "excite.lcmlog"
    r = cli("calibrate", "excite", "--simulate", "--twin-params", str(truth_file), "--log", str(log))
    assert r.exit_code == 0, r.output
    assert len(excitation()) == 170 and excitation()[-1][0] == pytest.approx(3.24)
    out = tmp_path / "fitted.json"
    r = cli("calibrate", "twin", str(log), "--out", str(out), "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    p = s["params"]
    # docs/calibration.md: latency to one controller tick, a grid value L with the true latency in (L - tick, L]
    assert TRUTH["latency_s"] - 1e-9 <= p["latency_s"] < TRUTH["latency_s"] + TICK - 1e-9
    assert p["latency_s"] == pytest.approx(round(p["latency_s"] / TICK) * TICK, abs=1e-12)
    np.testing.assert_allclose(p["gain_scale"], TRUTH["gain_scale"], rtol=0.01)
    np.testing.assert_allclose(p["torque_limit"], TRUTH["torque_limit"], rtol=0.01)
    np.testing.assert_allclose(p["friction"], TRUTH["friction"], rtol=0.05)
    np.testing.assert_allclose(p["damping"], TRUTH["damping"], rtol=0.10)
    assert s["error_after"]["rms_rad"] < 0.01 * s["error_before"]["rms_rad"]
    assert s["not_identified"] == []
    # the file is what `eat-deploy twin --params` loads
    kw = load_twin_params(out)
    assert kw["latency_s"] == pytest.approx(p["latency_s"])
    np.testing.assert_allclose(kw["actuator"].kp_scale[2], 1.6, rtol=0.01)
    assert json.loads(out.read_text())["identification"]["error_after_rms_rad"] == s["error_after"]["rms_rad"]


def test_twin_latency_acts_on_the_controller_tick_grid():
    """Why latency is identified to one tick (docs/calibration.md): the twin takes a command at the first
    2 ms controller tick at or after it is due, so 4.1, 5 and 6 ms act alike and 4 ms does not."""
    from sim_twin.log_replay import make_twin
    from sim_twin.twin import JointCommand

    def response(latency: float) -> np.ndarray:
        twin = make_twin({"latency_s": latency}, None, "fixed")
        twin.set_command(JointCommand.spi_debug(robot.DEFAULT_POSE + 0.3, np.full(12, 20.0), np.full(12, 0.5)))
        out = []
        for _ in range(8):
            twin.step(round(0.002 / twin.dt))
            out.append(twin.data.qpos[7:].copy())
        return np.array(out)

    six = response(0.006)
    np.testing.assert_array_equal(response(0.005), six)
    np.testing.assert_array_equal(response(0.0041), six)
    assert np.abs(response(0.004) - six).max() > 1e-3


def test_replay_twin_with_the_fitted_file_matches(tmp_path):
    """The identified file closes the loop: replay --twin --base fixed --twin-params gives ~0 error."""
    from calibration.twin_id import TwinParams, excitation, simulate_log
    from eat_deploy.replay.twin_compare import make_twin
    from sim_twin.twin_params import save_twin_params

    truth = TwinParams(**TRUTH)
    log = tmp_path / "e.lcmlog"
    simulate_log(log, make_twin(truth.twin_kwargs(), None, "fixed"), excitation()[:60], settle_s=0.5)
    f = tmp_path / "truth.json"
    save_twin_params(f, **truth.file_values())
    good = json.loads(cli("replay", str(log), "--twin", "--base", "fixed", "--twin-params", str(f), "--json",
                          "--segment", "0.25").stdout)["twin"]
    stock = json.loads(cli("replay", str(log), "--twin", "--base", "fixed", "--json", "--segment", "0.25")
                       .stdout)["twin"]
    assert good["rms_rad"] < 1e-3 and stock["rms_rad"] > 10 * good["rms_rad"]


def test_excite_refuses_without_the_stand_confirmation(tmp_path):
    r = cli("calibrate", "excite", "--log", str(tmp_path / "x.lcmlog"), "--lcm-url", "memq://")
    assert r.exit_code != 0 and "--on-stand" in str(r.exception)
