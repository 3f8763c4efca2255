"""The own velocity estimate end to end: contact and velocity on a walking twin, replay's recomputation, the
bench and replay CLIs, and the contact detector's normal force against the full Jacobian."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from eat_deploy.exit_codes import ExitCode
from lcm_types.channels import IMU, OWN_ESTIMATE

WALK_S = 3.0


@pytest.fixture(scope="module")
def walk_row() -> dict:
    """The bench's nominal walking row (bundled eat, stock shape), short: a real in-process twin, no mocks."""
    from eat_deploy.bench.estimator import NOMINAL_ROW, run_row, select

    return run_row(select([NOMINAL_ROW])[0], seconds=WALK_S)


@pytest.fixture(scope="module")
def cheater_log(tmp_path_factory) -> Path:
    """run_logged with the controller's --log recorder, the twin's state_estimator being ground truth."""
    from eat_deploy.control.in_process import run_logged
    from eat_deploy.control.setup import parse_embodiment, resolve_policy
    from sim_twin.twin import TWIN_DT, SensorNoise, Twin

    e = parse_embodiment("0.30,0.195,0.195")
    log = tmp_path_factory.mktemp("own") / "walk.lcmlog"
    twin = Twin(e, dt=TWIN_DT, noise=SensorNoise(), estimator="cheater")
    summary = run_logged(resolve_policy("eat"), e, seconds=1.5, log=log, twin=twin)
    assert summary["exit_code"] == 0 and summary["policy_steps"] == 75
    return log


def test_trusted_feet_agree_with_the_non_slipping_truth_on_a_walking_twin(walk_row):
    assert walk_row["samples"] > 0.9 * (WALK_S - 0.5) / 0.002 and not walk_row["fell"]
    assert walk_row["trusted_agreement"] >= 0.85, walk_row
    assert walk_row["contact_agreement"] >= 0.7, walk_row


def test_the_estimate_is_within_target_on_a_short_walk(walk_row):
    assert walk_row["true_vx_mean"] > 0.3  # it walks
    assert abs(walk_row["vx_mean"]) <= 0.05, walk_row
    assert walk_row["vx_rms"] <= 0.15, walk_row
    assert walk_row["vy_rms"] <= 0.10, walk_row


def test_replay_recomputes_the_online_estimate(cheater_log):
    from eat_deploy.replay.estimate import evaluate
    from eat_deploy.replay.reader import scan_log
    from sim_twin.embodiment import Embodiment

    out, rec, _ = evaluate(scan_log(cheater_log).events, Embodiment.parse("0.30,0.195,0.195"))
    own = out[OWN_ESTIMATE]
    assert own["compared"] >= 75  # one per command, the loopback copies skipped
    assert own["max_rel_diff"] <= 1e-6 and own["equal"], own
    assert out["reference_kind"] == "twin-cheater", out["reference"]
    assert out["compared"] == out["updates"] == len(rec.t)
    assert out["vx"]["rms"] < 0.15 and out["vy"]["rms"] < 0.10


def test_replay_estimate_cli_json_and_plot(cheater_log, tmp_path):
    from typer.testing import CliRunner

    from eat_deploy.cli import app

    png = tmp_path / "estimate.png"
    res = CliRunner().invoke(app, ["replay", "estimate", str(cheater_log), "--json", "--plot", str(png)])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["reference_kind"] == "twin-cheater" and out[OWN_ESTIMATE]["equal"] is True
    assert set(out["vx"]) == {"mean", "rms", "p99_abs"} and png.stat().st_size > 10_000
    # the old form stays what it was
    res = CliRunner().invoke(app, ["replay", str(cheater_log), "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["channels"][OWN_ESTIMATE]["count"] > 0


def test_replay_estimate_on_a_log_without_imu_is_one_line(cheater_log, tmp_path, monkeypatch, capsys):
    from eat_deploy import cli
    from eat_deploy.replay.reader import scan_log, write_log

    bare = tmp_path / "no_imu.lcmlog"
    write_log(bare, [e for e in scan_log(cheater_log).events if e.channel != IMU])
    monkeypatch.setattr(sys, "argv", ["eat-deploy", "replay", "estimate", str(bare)])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    err = capsys.readouterr().err.strip()
    assert exc.value.code == ExitCode.NOTHING_TO_COMPARE
    assert len(err.splitlines()) == 1 and IMU in err and "Traceback" not in err, err


def test_bench_estimator_cli_on_one_short_row():
    from typer.testing import CliRunner

    from eat_deploy.cli import app

    res = CliRunner().invoke(app, ["bench", "estimator", "--rows", "standing", "--seconds", "1.2", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    (row,) = out["rows"]
    assert row["row"] == "standing" and row["samples"] > 250
    for key in ("vx_mean", "vx_rms", "vx_p99_abs", "vy_mean", "vy_rms", "trusted_agreement", "contact_agreement",
                "cost_p50_us", "cost_p99_us"):
        assert np.isfinite(row[key]), key
    assert row["vx_rms"] <= 0.02 and row["targets"]["vx_rms"]["met"]
    assert set(row["targets"]) == {"vx_rms", "vy_rms", "trusted_agreement", "cost_p99_us"}
    assert isinstance(out["targets_met"], bool) and "missed" in out


def test_bench_estimator_refuses_an_unknown_row():
    from eat_deploy.bench.estimator import select
    from eat_deploy.errors import UserError

    with pytest.raises(UserError, match="unknown row"):
        select(["walking-fast"])
    assert [r.name for r in select(["gap:friction=0.3"])] == ["walk-eat", "gap:friction=0.3"]


def test_normal_force_matches_the_full_jacobian_solve():
    """GRF = -J^-T tau (world z, level trunk): the planar 2x2 solve of sim_twin.contact agrees."""
    from sim_twin import kinematics
    from sim_twin.contact import normal_force

    def leg_trig(q):  # (n, 4, 3) -> (sin, cos) (n, 4, 4) of abad, hip, knee, hip + knee
        if hasattr(kinematics, "leg_trig"):
            return kinematics.leg_trig(q.reshape(len(q), 12))
        from sim_twin.contact import leg_trig as contact_trig  # before leg_trig moved to kinematics

        return contact_trig(q)

    rng = np.random.default_rng(3)
    n = 200
    shanks = rng.uniform(0.17, 0.25, (n, 4))
    q = np.zeros((n, 4, 3))
    q[:, :, 1] = rng.uniform(-1.3, 0.2, (n, 4))  # hip
    q[:, :, 2] = rng.uniform(0.6, 2.4, (n, 4))  # knee (sin well away from 0)
    tau = rng.normal(0.0, 4.0, (n, 4, 3))  # any torques, abad's included

    def full_solve(q, tau):
        jac = kinematics.foot_jacobian(q.reshape(n, 12), shanks)  # (n, 4, 3, 3): hip frame = world (level trunk)
        return -np.linalg.solve(np.swapaxes(jac, -1, -2), tau[..., None])[..., 0]

    # abad 0: hip and knee see only the in-plane force, so the 2x2 solve is exact
    mine = normal_force(*leg_trig(q), tau, shanks)
    assert np.allclose(mine, full_solve(q, tau)[..., 2], rtol=1e-9, atol=1e-9)
    # abad up to 0.15 rad, a stance foot's force (20-60 N up, tangential up to 30 %): within a few %
    q[:, :, 0] = rng.uniform(-0.15, 0.15, (n, 4))
    fz = rng.uniform(20.0, 60.0, (n, 4))
    grf = np.stack([rng.uniform(-0.3, 0.3, (n, 4)) * fz, rng.uniform(-0.3, 0.3, (n, 4)) * fz, fz], axis=-1)
    jac = kinematics.foot_jacobian(q.reshape(n, 12), shanks)
    tau = -(np.swapaxes(jac, -1, -2) @ grf[..., None])[..., 0]
    assert np.allclose(full_solve(q, tau), grf)
    mine = normal_force(*leg_trig(q), tau, shanks)
    assert (np.abs(mine - fz) / fz).max() < 0.06
