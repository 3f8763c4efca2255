"""PPO experts: a short rsl-rl run learns, export/load round trip, the gate, parents, Ray."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from eat_deploy.cli import app
from eat_deploy.errors import UserError
from eat_deploy.learning.experts import gate, grid, registry, settings
from eat_deploy.policy.base import PolicyError, load_policy
from eat_deploy.policy.expert import ExpertPolicy, export_actor
from sim_twin.embodiment import PAPER_STOCK, Embodiment
from sim_twin.policy_io import OBS_DIM


def _random_layers(rng, dims=(OBS_DIM, 128, 64, 32, 12), scale=0.1):
    return [(rng.normal(0, scale, (dims[i + 1], dims[i])).astype(np.float32),
             rng.normal(0, scale, dims[i + 1]).astype(np.float32)) for i in range(len(dims) - 1)]


def test_short_ppo_run_increases_return(tmp_path):
    """30 rsl-rl PPO iterations (46k steps) from scratch raise the mean per-step reward.

    Tracking terms only (legged_gym sigma 0.25): with the full reward almost every reward of a
    random policy is clipped to 0 and the return stays flat for the first ~100 k steps.
    """
    import torch
    from rsl_rl.algorithms import PPO

    from eat_deploy.learning.experts.vec_env import make_vec_env
    from sim_twin.env import EnvConfig, LeggedEnv

    torch.set_num_threads(1)
    torch.manual_seed(0)
    scales = {"tracking_lin_vel": 1.0, "tracking_ang_vel": 0.5}
    env = LeggedEnv(PAPER_STOCK, 64, cfg=EnvConfig(nthread=2, tracking_sigma=0.25, reward_scales=scales), seed=0)
    venv = make_vec_env(env)
    alg = PPO.construct_algorithm(venv.get_observations(), venv, settings.rsl_cfg(), "cpu")
    obs = venv.get_observations()
    means = []
    for _ in range(30):
        total = 0.0
        with torch.inference_mode():
            for _ in range(24):
                actions = alg.act(obs)
                obs, rew, dones, extras = venv.step(actions)
                alg.process_env_step(obs, rew, dones, {"time_outs": extras["time_outs"]})
                total += float(rew.mean())
            alg.compute_returns(obs)
        alg.update()
        means.append(total / 24)
    assert np.mean(means[-5:]) > 1.2 * np.mean(means[:5]), means


def test_export_load_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(0)
    layers = _random_layers(rng)
    export_actor(tmp_path / "e", layers, embodiment=PAPER_STOCK, extra={"training": {"steps": 1}})
    pol = load_policy(tmp_path / "e")
    assert isinstance(pol, ExpertPolicy) and pol.config["kind"] == "expert-mlp"
    cfg = json.loads((tmp_path / "e" / "config.json").read_text())
    assert cfg["obs"]["obs_dim"] == OBS_DIM and cfg["embodiment"] == [0.3, 0.2, 0.2]
    obs = rng.normal(0, 1, (5, OBS_DIM)).astype(np.float32)
    x = obs.astype(np.float64)
    for i, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if i < len(layers) - 1:
            x = np.where(x > 0, x, np.exp(x) - 1)
    np.testing.assert_allclose(pol.act(obs), x, atol=1e-5)
    pol.reset([PAPER_STOCK] * 5)
    with pytest.raises(PolicyError):
        pol.act(obs[:, :40])
    # corrupt weights file
    (tmp_path / "e" / "model.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(PolicyError, match="safetensors"):
        load_policy(tmp_path / "e")
    # wrong shapes against the config
    export_actor(tmp_path / "f", _random_layers(rng, (OBS_DIM, 16, 12)), embodiment=PAPER_STOCK, extra={})
    cfg = json.loads((tmp_path / "f" / "config.json").read_text())
    cfg["architecture"]["hidden_dims"] = [32]
    (tmp_path / "f" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(PolicyError, match="shape"):
        load_policy(tmp_path / "f")
    # a pickle in place of safetensors is refused, never unpickled
    import pickle

    (tmp_path / "f" / "model.safetensors").write_bytes(pickle.dumps({"x": 1}))
    with pytest.raises(PolicyError):
        load_policy(tmp_path / "f")


def test_gate_flags_a_standing_policy():
    """A zero-action policy stands: no falls, four feet down, but it does not walk, so it fails."""
    res = gate.evaluate([lambda o: np.zeros((len(o), 12), np.float32)], [PAPER_STOCK], episodes=4, seconds=4.0)[0]
    assert res["fall_rate"] == 0.0
    assert min(res["duty"]) > 0.9
    assert abs(res["distance_m"]) < 0.5 and not res["pass"]
    assert set(res) >= {"shape", "distance_m", "fall_rate", "return", "duty", "heading_drift_deg", "pass"}


def test_parent_choice_prefers_near_and_good():
    def r(shape, ok, score):
        return {"shape": shape, "pass": ok, "gate": {"score": score}, "name": str(shape)}

    done = [r([0.3, 0.2, 0.2], True, 0.9), r([0.3, 0.25, 0.2], True, 0.5), r([0.3, 0.25, 0.25], False, 1.0),
            r([0.4, 0.2, 0.2], True, 0.99)]
    # (0.3, 0.25, 0.25): the failing exact-neighbour is skipped, two passing at distance 1 -> better score
    assert grid.choose_parent([0.3, 0.25, 0.3], done)["shape"] == [0.3, 0.25, 0.2]
    assert grid.choose_parent([0.3, 0.2, 0.25], done)["shape"] == [0.3, 0.2, 0.2]
    assert grid.choose_parent([0.4, 0.2, 0.25], done)["shape"] == [0.4, 0.2, 0.2]
    assert grid.choose_parent([0.3, 0.2, 0.2], []) is None


def test_a_damaged_manifest_is_one_line(tmp_path):
    (tmp_path / "manifest.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(UserError, match="manifest.json is not UTF-8 text .*expected the expert registry manifest"):
        registry.load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(UserError, match="manifest.json is not valid JSON"):
        registry.load_manifest(tmp_path)


def test_committed_v3_experts_load_observe_the_own_estimate_and_passed_their_gate():
    """The v3 campaign's bundle: every committed expert loads, takes layout v1+command on the own estimate, has
    its card, and its recorded gate passed; the manifest lists exactly the folders there."""
    from eat_deploy.control.policy_step import ObsSpec

    folder = registry.EXPERTS_DIR.parent / "experts-v3"
    man = registry.load_manifest(folder)
    if not man["experts"]:
        pytest.skip("no v3 experts committed yet")
    assert man["task"] == "v3"
    assert {r["name"] for r in man["experts"]} == {p.name for p in folder.iterdir() if p.is_dir()}
    for r in man["experts"]:
        pol = load_policy(folder / r["checkpoint"])
        assert ObsSpec.of(pol) == ObsSpec("v1+command", "own") and pol.config["embodiment"] == r["shape"]
        assert pol.config["gate"]["pass"] and pol.config["gate"]["velocity_source"] == "own"
        assert (folder / r["checkpoint"] / "card.md").is_file()
        assert pol.act(np.zeros((1, 48), np.float32)).shape == (1, 12)


def test_committed_experts_load():
    """Every expert in the committed registry loads with safetensors and has a gate record."""
    man = registry.load_manifest(registry.EXPERTS_DIR)
    if not man["experts"]:
        pytest.skip("no experts committed yet")
    for r in man["experts"]:
        pol = load_policy(registry.EXPERTS_DIR / r["checkpoint"])
        assert pol.config["embodiment"] == r["shape"]
        assert pol.act(np.zeros((1, OBS_DIM), np.float32)).shape == (1, 12)
        assert {"distance_m", "fall_rate", "duty", "heading_drift_deg", "pass"} <= set(r["gate"])


#: two tiny Ray jobs (the root, then its child), in a driver of their own that the test can kill
_RAY_DRIVER = """
import sys
from pathlib import Path
from eat_deploy.learning.experts import grid
from sim_twin.embodiment import PAPER_STOCK, Embodiment
out = Path(sys.argv[2])
grid.train_grid([PAPER_STOCK, Embodiment(0.3, 0.25, 0.2)], out / "experts", out / "runs", workers=1,
                ray_address=sys.argv[1], resume=len(sys.argv) > 3,
                job_overrides={"root_max_steps": 768, "child_max_steps": 3072,
                               "ppo": {"num_envs": 32, "num_steps_per_env": 24}, "gate_episodes": 1,
                               "gate_seconds": 0.5, "child_screen_every": 1})
"""


def test_train_grid_on_local_ray_survives_a_killed_driver(tmp_path):
    """The --ray path on a local 2-CPU Ray runtime started here: a driver trains the root and starts its child as
    Ray tasks, is killed (SIGKILL) while the child trains, and a new driver resumes: the finished root is kept,
    the child goes on from its checkpoint, and both experts load."""
    import signal
    import subprocess
    import sys
    import time

    import ray

    ctx = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    address = ctx.address_info["address"]
    runs = tmp_path / "runs"
    try:
        driver = subprocess.Popen([sys.executable, "-c", _RAY_DRIVER, address, str(tmp_path)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        child_ckpt = runs / "t0300_f0250_h0200" / "ckpt.pt"
        end = time.monotonic() + 240
        while not child_ckpt.exists() and driver.poll() is None and time.monotonic() < end:
            time.sleep(0.2)
        assert child_ckpt.exists(), driver.stderr.read().decode()[-2000:] if driver.poll() is not None else "timeout"
        driver.send_signal(signal.SIGKILL)
        driver.wait(30)
        before = json.loads((tmp_path / "experts" / "manifest.json").read_text())
        assert [r["name"] for r in before["experts"]] == ["t0300_f0200_h0200"]  # the root, and only it, finished
        resumed = subprocess.run([sys.executable, "-c", _RAY_DRIVER, address, str(tmp_path), "resume"],
                                 capture_output=True, text=True, timeout=300)
        assert resumed.returncode == 0, resumed.stderr[-2000:]
    finally:
        ray.shutdown()
    man = json.loads((tmp_path / "experts" / "manifest.json").read_text())
    assert [r["name"] for r in man["experts"]] == ["t0300_f0200_h0200", "t0300_f0250_h0200"]
    assert man["experts"][0] == before["experts"][0]  # the root was not trained again
    log = (runs / "t0300_f0250_h0200" / "train.log").read_text()
    assert "resumed t0300_f0250_h0200 at" in log  # the child continued from its checkpoint
    assert man["experts"][1]["parent"].endswith("t0300_f0200_h0200_seed0")
    for r in man["experts"]:
        load_policy(tmp_path / "experts" / r["checkpoint"])


def test_train_grid_on_a_local_process_pool(tmp_path):
    """The default path: the root, then a child warm-started from it, in a spawned worker; the manifest,
    status.json and the stock copy (--single-out) are written."""
    shapes = [PAPER_STOCK, Embodiment(0.3, 0.25, 0.2)]
    seen = []
    man = grid.train_grid(shapes, tmp_path / "experts", tmp_path / "runs", workers=1,
                          job_overrides={"root_max_steps": 768, "child_max_steps": 768, "ppo": {"num_envs": 32},
                                         "gate_episodes": 1, "gate_seconds": 0.5},
                          single_dir=tmp_path / "single", progress=seen.append)
    assert [r["name"] for r in man["experts"]] == ["t0300_f0200_h0200", "t0300_f0250_h0200"]
    child = man["experts"][1]
    assert child["parent"].endswith("t0300_f0200_h0200_seed0") and child["steps"] == 768
    assert json.loads((tmp_path / "experts" / "manifest.json").read_text()) == json.loads(json.dumps(man))
    assert json.loads((tmp_path / "runs" / "status.json").read_text())["finished"] == 2
    res = CliRunner().invoke(app, ["experts", "status", "--runs", str(tmp_path / "runs"), "--json"])
    assert res.exit_code == 0, res.output
    st = json.loads(res.stdout)
    assert (st["finished"], st["left"], st["running"]) == (2, 0, [])
    assert [d["name"] for d in st["done"]] == ["t0300_f0200_h0200", "t0300_f0250_h0200"] and st["eta_s"] is not None
    res = CliRunner().invoke(app, ["experts", "card", "--experts", str(tmp_path / "experts")])
    assert res.exit_code == 0, res.output
    card = (tmp_path / "experts" / "t0300_f0250_h0200" / "card.md").read_text()
    assert "(0.3, 0.25, 0.2)" in card and "## Gate" in card and "started from t0300_f0200_h0200_seed0" in card

    assert seen[0]["note"] == "root race" and seen[-1]["note"] == "done"
    root_cfg = json.loads((tmp_path / "single" / "config.json").read_text())
    assert root_cfg["embodiment"] == [0.3, 0.2, 0.2] and root_cfg["training"]["ppo"]["num_envs"] == 32
    for r in man["experts"]:
        load_policy(tmp_path / "experts" / r["checkpoint"])

def test_an_expert_records_the_velocity_source_its_task_observes():
    """Both exporters (the job's, the root race's) write obs from one function: v3 observes the own estimate."""
    from sim_twin.env import EnvConfig

    assert registry.obs_record(EnvConfig.v3())["velocity_source"] == "own"
    assert registry.obs_record(EnvConfig())["velocity_source"] == "truth"
    assert registry.obs_record(EnvConfig.v2())["velocity_source"] is None  # layout v2 has no base velocity


def test_train_writes_below_the_working_directory_and_checks_it_first(tmp_path, monkeypatch):
    """`experts train` writes ./runs/experts/... (or --out), never the bundled registry, and an output
    it cannot write is one line, exit 2, before any training."""
    from typer.testing import CliRunner

    from eat_deploy.cli import app

    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").write_text("a file where the runs folder would go")
    r = CliRunner().invoke(app, ["experts", "train", "--shape", "0.3,0.25,0.25"])
    assert getattr(r.exception, "exit_code", None) == 2, r.output
    assert str(r.exception).startswith("cannot write the expert registry to runs/experts/registry:")
    assert f"{tmp_path / 'runs'} is a file" in str(r.exception)
    r = CliRunner().invoke(app, ["experts", "train", "--shape", "0.3,0.25,0.25", "--out", str(tmp_path / "reg"),
                                 "--runs", str(tmp_path / "runs" / "x")])
    assert getattr(r.exception, "exit_code", None) == 2 and "checkpoints folder" in str(r.exception), r.output
    assert not (tmp_path / "reg").exists()


def test_runner_trains_as_the_loop_written_out_by_hand(tmp_path, capfd):
    """train_one drives rsl-rl's OnPolicyRunner; three iterations give the weights of PPO's loop written out
    by hand from the same seeds, and nothing the job prints reaches stdout (it goes to train.log)."""
    import torch
    from rsl_rl.algorithms import PPO

    from eat_deploy.learning.experts.runner import train_one
    from eat_deploy.learning.experts.vec_env import make_vec_env
    from sim_twin.env import EnvConfig, LeggedEnv, Randomization

    n, iters = 32, 3
    job = {"shape": PAPER_STOCK.to_list(), "run_dir": str(tmp_path / "runs"), "out_dir": str(tmp_path / "reg"),
           "ppo": {"num_envs": n}, "max_steps": n * 24 * iters, "no_export": True, "gate_episodes": 1,
           "gate_seconds": 0.2}
    res = train_one(job)
    assert res["steps"] == n * 24 * iters and not res["pass"]
    run = tmp_path / "runs" / "t0300_f0200_h0200"
    assert capfd.readouterr().out == ""
    assert "Actor Model" in (run / "train.log").read_text()
    assert not (tmp_path / "reg").exists()  # no_export
    state = torch.load(run / "ckpt.pt", weights_only=True)
    assert state["steps"] == res["steps"] and state["iter"] == iters

    cfg = EnvConfig(nthread=1, reward_scales=settings.reward_scales())
    env = LeggedEnv(PAPER_STOCK, n, cfg=cfg, rand=Randomization(), seed=0)
    env.episode_length[:] = np.random.default_rng(0).integers(0, env.max_episode_length, n)
    venv = make_vec_env(env)
    torch.manual_seed(0)
    alg = PPO.construct_algorithm(venv.get_observations(), venv, settings.rsl_cfg(settings.ppo_settings(job["ppo"])),
                                  "cpu")
    obs = venv.get_observations()
    alg.train_mode()
    for _ in range(iters):
        with torch.inference_mode():
            for _ in range(24):
                obs, rew, dones, extras = venv.step(alg.act(obs))
                alg.process_env_step(obs, rew, dones, extras)
            alg.compute_returns(obs)
        alg.update()
    for k, v in alg.actor.state_dict().items():
        assert torch.equal(v, state["actor_state_dict"][k]), k


def test_train_json_says_where_the_registry_is(tmp_path):
    """`experts train --json` prints one JSON object on stdout (progress goes to stderr): here a resumed
    registry whose one shape is finished, so nothing trains."""
    from typer.testing import CliRunner

    from eat_deploy.cli import app

    reg, runs = tmp_path / "reg", tmp_path / "runs"
    name = registry.shape_name([0.3, 0.25, 0.25])
    export_actor(reg / name, _random_layers(np.random.default_rng(1)), embodiment=Embodiment(0.3, 0.25, 0.25),
                 extra={})
    rec = {"name": name, "shape": [0.3, 0.25, 0.25], "steps": 100, "wall_s": 1.0, "parent": None, "pass": True,
           "gate": {"pass": True, "score": 1.0}, "checkpoint": name + "/"}
    registry.write_manifest(reg, {"version": 1, "grid": "custom", "experts": [rec], "total_steps": 100})
    r = CliRunner().invoke(app, ["experts", "train", "--shape", "0.3,0.25,0.25", "--resume", "--out", str(reg),
                                 "--runs", str(runs), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["registry"] == str(reg) and res["runs"] == str(runs)
    assert (res["experts"], res["passed"], res["failed"], res["total_steps"]) == (1, 1, [], 100)
    assert json.loads((runs / "status.json").read_text())["note"] == "done" and res["status"] == str(
        runs / "status.json")
    assert "1/1 finished" in r.stderr


def test_bench_env_takes_threads():
    from typer.testing import CliRunner

    from eat_deploy.cli import app

    r = CliRunner().invoke(app, ["bench", "env", "--num-envs", "2", "--steps", "3", "--threads", "1", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["nthread"] == 1 and res["num_envs"] == 2 and res["steps_per_s"] > 0
    # the campaign's task by default, its own estimate timed against ground truth in the same run
    assert (res["task"], res["estimator"]) == ("v3", "own") and res["truth_steps_per_s"] > 0
    assert 0 < res["estimator_ratio"] and 0 < res["ratio"]
    r = CliRunner().invoke(app, ["bench", "env", "--num-envs", "2", "--steps", "3", "--threads", "1", "--task", "v1",
                                 "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["task"] == "v1", r.output



def test_an_aborted_pool_stops_its_workers_and_sigterm_interrupts_the_grid():
    """Ctrl-C or SIGTERM in ``experts train`` stops its training workers (none left orphaned, training on):
    SIGTERM raises KeyboardInterrupt in the grid, and the pool's abort terminates the running jobs."""
    import os
    import signal
    import time

    pool = grid.LocalPool(1, fn=time.sleep)
    future = pool.submit(60)
    deadline = time.monotonic() + 30

    def started() -> bool:
        procs = list(pool.ex._processes.values())
        return future.running() and bool(procs) and all(w.is_alive() for w in procs)

    while time.monotonic() < deadline and not started():
        time.sleep(0.05)
    time.sleep(1.0)  # the job is picked up by the worker (spawned: it imports this package first)
    pids = [w.pid for w in pool.ex._processes.values()]
    assert started() and not future.done()
    pool.abort()

    def running(pid: int) -> bool:  # a zombie (killed, not yet reaped by the pool's thread) runs nothing
        try:
            return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
        except (FileNotFoundError, ProcessLookupError):  # gone, or gone while being read
            return False

    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(running(p) for p in pids):
        time.sleep(0.05)
    assert not any(running(p) for p in pids)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt), grid.sigterm_interrupts():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1)
    assert signal.getsignal(signal.SIGTERM) is before  # restored after the grid


def test_sigterm_of_experts_train_says_how_to_resume_and_marks_the_status_interrupted(tmp_path):
    """A real ``experts train`` stopped by SIGTERM once its root is training: exit 130, one line with the
    command that resumes it (``--resume`` added, ``--overwrite`` left out), and status.json says interrupted,
    nothing running."""
    import signal

    from interrupting import interrupt_when

    reg, runs = tmp_path / "reg", tmp_path / "runs"
    status = runs / "status.json"
    args = ["experts", "train", "--shape", "0.3,0.2,0.2", "--out", str(reg), "--runs", str(runs), "--workers", "1",
            "--root-max-steps", "10000000", "--overwrite"]
    rc, stdout, stderr = interrupt_when(args, lambda err: "root race" in err and status.is_file(), signal.SIGTERM)
    assert rc == 130 and stdout == "", stderr
    assert stderr.strip().splitlines()[-1] == (
        f"interrupted: resume with eat-deploy experts train --shape 0.3,0.2,0.2 --out {reg} --runs {runs} "
        "--workers 1 --root-max-steps 10000000 --resume"), stderr
    assert "Traceback" not in stderr
    st = json.loads(status.read_text())
    assert st["state"] == "interrupted" and st["running"] == [] and st["note"] == "interrupted", st
