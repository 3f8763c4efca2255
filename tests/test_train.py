"""Training: the loss goes down, checkpoints resume, bad files are refused, DDP with 2 processes."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from eat_deploy.learning.train import TrainConfig, train
from eat_deploy.policy.base import PolicyError, load_policy

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parent.parent
TINY = dict(horizon=4, d_model=32, n_layer=2, n_head=2, batch_size=16, warmup=10, log_every=10, hidden=[64, 64],
            threads=1, export_onnx=False)


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory) -> dict:
    out = {}
    root = tmp_path_factory.mktemp("runs")
    for model, steps in (("eat", 150), ("transformer", 30), ("eabc", 150)):
        cfg = TrainConfig(model=model, steps=steps, save_every=50, **TINY)
        out[model] = (root / model, train(cfg, dataset, root / model, progress=False, log=lambda m: None))
    return out


def test_short_training_lowers_the_loss(trained):
    for model in ("eat", "eabc"):
        _, res = trained[model]
        assert res["final_loss"] < 0.8 * res["first_loss"], (model, res)


def test_checkpoints_load_as_policies(trained):
    from sim_twin.embodiment import STOCK, Embodiment

    for model, (path, _) in trained.items():
        cfg = json.loads((path / "config.json").read_text())
        assert cfg["kind"] == model and cfg["obs"]["obs_version"] == 1
        assert set(cfg["normalization"]) >= {"obs_mean", "obs_std", "act_mean", "act_std"}
        pol = load_policy(path, backend="torch")
        pol.reset([STOCK, Embodiment(0.2, 0.3, 0.25)])
        a = pol.act(np.zeros((2, 45), np.float32))
        assert a.shape == (2, 12) and np.isfinite(a).all()
        rng = pol.embodiment_range()
        assert (rng is None) == (model == "transformer")


def test_embodiment_outside_the_trained_range_is_clamped_unless_raw(trained, tmp_path):
    from sim_twin.embodiment import Embodiment

    for model in ("eat", "eabc"):
        path = trained[model][0]
        assert json.loads((path / "config.json").read_text())["embodiment_input"] == "clamp"
        lo, hi = load_policy(path, backend="torch").embodiment_range()
        outside = Embodiment(0.4, 0.15, 0.3)  # a tibia below anything the synthetic data holds
        assert outside.front_tibia < lo[1]
        nearest = Embodiment(*np.clip(outside.as_array(), lo, hi).tolist())
        obs = np.random.default_rng(0).normal(size=(3, 45)).astype(np.float32)

        def actions(pol, e, obs=obs):
            pol.reset([e])
            return np.stack([pol.act(o[None]) for o in obs])

        pol = load_policy(path, backend="torch")
        assert np.array_equal(actions(pol, outside), actions(pol, nearest))
        pol.embodiment_input = "raw"
        assert not np.allclose(actions(pol, outside), actions(pol, nearest))
        raw = _copy(path, tmp_path / f"{model}-raw")
        cfg = json.loads((raw / "config.json").read_text())
        (raw / "config.json").write_text(json.dumps({**cfg, "embodiment_input": "raw"}))
        assert load_policy(raw, backend="torch").embodiment_input == "raw"
        (raw / "config.json").write_text(json.dumps({**cfg, "embodiment_input": "nearest"}))
        with pytest.raises(PolicyError, match="embodiment_input"):
            load_policy(raw)


def test_bundle_exports_the_onnx_step_of_a_mid_run_checkpoint(trained, tmp_path):
    from eat_deploy.learning.bundle import bundle
    from eat_deploy.policy.sequence import _sha256

    path = trained["eat"][0]
    assert not (path / "model.onnx").exists()  # TINY runs export no ONNX
    dst = bundle(path, "eat-test", root=tmp_path)
    cfg = json.loads((dst / "config.json").read_text())
    assert cfg["onnx_sha256"] == _sha256(dst / "model.onnx")
    assert load_policy(dst).config["model_sha256"] == json.loads((path / "config.json").read_text())["model_sha256"]


def test_resume_continues(dataset, tmp_path):
    cfg = TrainConfig(model="eat", steps=20, save_every=10, seed=3, **TINY)
    train(cfg, dataset, tmp_path / "r", progress=False, log=lambda m: None)
    cfg.steps = 40
    res = train(cfg, dataset, tmp_path / "r", resume=True, progress=False, log=lambda m: None)
    assert res["steps"] == 40
    st = json.loads((tmp_path / "r" / "train_state.json").read_text())
    assert st["step"] == 40
    assert json.loads((tmp_path / "r" / "config.json").read_text())["training"]["step"] == 40


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_bad_checkpoints_are_refused(trained, tmp_path):
    src = trained["eabc"][0]
    # truncated safetensors
    p = _copy(src, tmp_path / "trunc")
    data = (p / "model.safetensors").read_bytes()
    (p / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(PolicyError, match="safetensors"):
        load_policy(p, backend="torch")
    # wrong kind
    p = _copy(src, tmp_path / "kind")
    cfg = json.loads((p / "config.json").read_text())
    (p / "config.json").write_text(json.dumps({**cfg, "kind": "eat"}))
    with pytest.raises(PolicyError):
        load_policy(p)
    (p / "config.json").write_text(json.dumps({**cfg, "kind": "nonsense"}))
    with pytest.raises(PolicyError, match="unknown policy kind"):
        load_policy(p)
    # missing tensor
    from safetensors.torch import load_file, save_file

    p = _copy(src, tmp_path / "missing")
    t = load_file(str(p / "model.safetensors"))
    t.pop(sorted(t)[0])
    save_file(t, str(p / "model.safetensors"))
    with pytest.raises(PolicyError, match="missing"):
        load_policy(p)
    # wrong observation layout version
    p = _copy(src, tmp_path / "obsver")
    cfg = json.loads((p / "config.json").read_text())
    cfg["obs"]["obs_version"] = 99
    (p / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(PolicyError, match="layout version"):
        load_policy(p, backend="torch")
    # corrupt JSON
    p = _copy(src, tmp_path / "json")
    (p / "config.json").write_text("{not json")
    with pytest.raises(PolicyError):
        load_policy(p)


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {os.environ['EAT_TEST_MARKER']}",))


def test_pickle_is_never_executed(trained, tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    monkeypatch.setenv("EAT_TEST_MARKER", str(marker))
    for model in ("eat", "eabc"):
        p = _copy(trained[model][0], tmp_path / f"pickle-{model}")
        (p / "model.safetensors").write_bytes(pickle.dumps({"w": _Evil()}))
        with pytest.raises(PolicyError, match="never unpickled"):
            load_policy(p, backend="torch")
        torch.save({"w": torch.zeros(2)}, p / "model.safetensors")  # a torch pickle under the right name
        with pytest.raises(PolicyError):
            load_policy(p, backend="torch")
    assert not marker.exists()


def test_cli_bad_policy_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "eval", "--policy", str(tmp_path / "nope"),
                        "--grid", "0.3,0.2,0.2", "--trials", "1", "--agents", "1"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "no policy named or at" in r.stderr


def test_ddp_two_processes(dataset, tmp_path):
    """torchrun --nproc_per_node 2 (gloo on CPU): a few DDP steps; rank 0 writes the checkpoint."""
    torchrun = shutil.which("torchrun")
    if torchrun is None:
        pytest.skip("torchrun not installed")
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([torchrun, "--standalone", "--nproc_per_node", "2", "-m", "eat_deploy.cli", "train",
                        "--model", "eat", "--data", str(dataset), "--out", str(out), "--horizon", "3", "--width", "32",
                        "--layers", "1", "--heads", "1", "--steps", "6", "--batch-size", "8", "--save-every", "3",
                        "--threads", "1", "--json"],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["world_size"] == 2 and res["steps"] == 6
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["training"]["world_size"] == 2
    load_policy(out)


def test_ctrl_c_saves_the_steps_done_and_resume_continues(dataset, tmp_path):
    """A real SIGINT to `eat-deploy train` between periodic saves: nothing trained is lost."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "eat_deploy.cli", "train", "--model", "eabc", "--data", str(dataset),
           "--out", str(out), "--steps", "1000000", "--save-every", "1000000", "--hidden", "64,64",
           "--threads", "1", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 60
    while not (out / "log.jsonl").is_file() or (out / "log.jsonl").stat().st_size == 0:
        assert time.time() < deadline and proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "Traceback" not in err
    step = json.loads((out / "train_state.json").read_text())["step"]
    assert step > 0  # no periodic save ran: the Ctrl-C path saved
    cfg = TrainConfig(model="eabc", steps=step + 5, save_every=1000000, **{**TINY, "hidden": [64, 64]})
    res = train(cfg, dataset, out, resume=True, progress=False, log=lambda m: None)
    assert res["steps"] == step + 5


def test_embodiment_jitter_is_one_draw_per_window_and_off_for_validation():
    from eat_deploy.learning.train import _jitter

    e = np.tile(np.array([0.3, 0.2, 0.25], np.float32), (64, 40, 1))
    cfg = TrainConfig(model="eat", emb_noise=0.015)
    out = _jitter(e, cfg, np.random.default_rng(0), "train")
    assert out.dtype == np.float32 and out.shape == e.shape
    assert np.allclose(out, out[:, :1])  # constant within a window, as e is within an episode
    assert 0.01 < float((out[:, 0] - e[:, 0]).std()) < 0.02  # one draw per window, about the requested size
    assert np.array_equal(_jitter(e, cfg, np.random.default_rng(0), "val"), e)
    assert np.array_equal(_jitter(e, TrainConfig(model="eat"), np.random.default_rng(0), "train"), e)
    steps = _jitter(e[:, 0], cfg, np.random.default_rng(1), "train")  # EABC: (B, 3)
    assert steps.shape == (64, 3) and not np.array_equal(steps, e[:, 0])


def test_embodiment_jitter_per_dimension():
    from eat_deploy.learning.train import _jitter

    e = np.tile(np.array([0.3, 0.2, 0.25], np.float32), (4000, 1))
    out = _jitter(e, TrainConfig(model="eabc", emb_noise=[0.03, 0.0, 0.01]), np.random.default_rng(0), "train")
    std = (out - e).std(0)
    assert 0.027 < std[0] < 0.033 and std[1] == 0.0 and 0.009 < std[2] < 0.011


def test_emb_noise_option_rejects_bad_input(dataset, tmp_path):
    cmd = [sys.executable, "-m", "eat_deploy.cli", "train", "--data", str(dataset), "--out", str(tmp_path / "o"),
           "--emb-noise", "0.01,0.02"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and "--emb-noise" in res.stderr and "Traceback" not in res.stderr
