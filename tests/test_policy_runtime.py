"""The torch-free policy runtime: ONNX == torch over a recorded episode, no torch import, hash checks on load."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from eat_deploy.policy.base import BUNDLED_DIR, PolicyError, load_policy
from sim_twin.embodiment import Embodiment

ROOT = Path(__file__).resolve().parent.parent
EPISODE_STEPS = 250
#: two robots of different shapes: the ONNX path steps a batch (one rolling cache per robot)
SHAPES = [Embodiment(0.3, 0.2, 0.2), Embodiment(0.4, 0.25, 0.3)]

#: python -c prelude: any import of torch fails, as on the robot's install
BLOCK_TORCH = textwrap.dedent("""
    import importlib.abc, sys
    class _NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ModuleNotFoundError(f"No module named {name!r} (blocked by the test)", name=name)
            return None
    sys.meta_path.insert(0, _NoTorch())
""")


def _run_blocked(code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK_TORCH + textwrap.dedent(code)], capture_output=True,
                          text=True, cwd=ROOT, timeout=timeout)


def record_episode(policy, steps: int = EPISODE_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """(obs, actions), each (steps, robots, dim): ``policy`` walking the training env in closed loop."""
    from sim_twin.env import EnvConfig, LeggedEnv

    env = LeggedEnv(SHAPES, cfg=EnvConfig(episode_s=steps * 0.02 + 1.0, nthread=1), seed=0)
    obs = env.reset()
    policy.reset(SHAPES)
    seen, acts = [], []
    for _ in range(steps):
        a = policy.act(obs)
        seen.append(obs.copy())
        acts.append(a.copy())
        obs = env.step(a)[0]
    return np.stack(seen), np.stack(acts)


def replay(policy, obs: np.ndarray) -> np.ndarray:
    policy.reset(SHAPES)
    return np.stack([policy.act(o) for o in obs])


@pytest.mark.parametrize("name", ["eat", "transformer", "eabc"])
def test_onnx_equals_torch_over_a_twin_episode(name):
    """The bundled ONNX graph walks the env; the torch modules fed the same observations act the same (<= 1e-5)."""
    from eat_deploy.policy.onnx_policy import OnnxMLPPolicy, OnnxSequencePolicy

    onnx_pol = load_policy(name)
    assert isinstance(onnx_pol, OnnxMLPPolicy if name == "eabc" else OnnxSequencePolicy)
    obs, acts = record_episode(onnx_pol)
    assert np.isfinite(acts).all() and np.abs(acts).max() > 0.1  # it really acted
    torch_acts = replay(load_policy(name, backend="torch"), obs)
    diff = float(np.abs(torch_acts - acts).max())
    assert diff <= 1e-5, diff
    # and the ONNX policy is reset to a clean history: the replay repeats its own episode exactly
    assert np.array_equal(replay(onnx_pol, obs), acts)


def test_every_bundled_policy_loads_and_steps_without_torch():
    """With torch unimportable, every bundled policy loads and steps 2 robots: ONNX Runtime and numpy only."""
    code = """
        import sys
        from pathlib import Path
        import numpy as np
        from eat_deploy.control.policy_step import ObsSpec
        from eat_deploy.policy.base import BUNDLED_DIR, load_policy
        from sim_twin.embodiment import Embodiment

        shapes = [Embodiment(0.3, 0.2, 0.2), Embodiment(0.4, 0.25, 0.3)]
        paths = sorted(p.parent for p in BUNDLED_DIR.glob("**/config.json"))
        for path in paths:
            pol = load_policy(path)
            pol.reset(shapes)
            for _ in range(3):
                a = pol.act(ObsSpec.of(pol).zeros(2))
            assert a.shape == (2, 12) and np.isfinite(a).all(), path
        heavy = {"torch", "mujoco", "scipy", "onnx", "onnxscript", "h5py", "rsl_rl", "matplotlib"}
        assert not heavy & {m.partition(".")[0] for m in sys.modules}, heavy & set(sys.modules)
        print(len(paths), "policies:", " ".join(sorted({load_policy(p).config["kind"] for p in paths})))
    """
    r = _run_blocked(code)
    assert r.returncode == 0, r.stderr[-3000:]
    n = len(list(BUNDLED_DIR.glob("**/config.json")))
    assert r.stdout.split()[0] == str(n) and n >= 31
    assert {"eabc", "eat", "expert-mlp", "transformer"} <= set(r.stdout.split(":")[1].split())


def test_torch_backend_and_windowed_checkpoints_name_the_train_extra(tmp_path):
    """Without torch, what needs it says so in one line: the torch backend, and a windowed GPT (no ONNX step)."""
    windowed = _tiny_gpt_checkpoint(tmp_path / "windowed", mode="windowed")
    code = f"""
        from eat_deploy.policy.base import PolicyError, load_policy
        for spec, backend in (("eat", "torch"), ({str(windowed)!r}, "onnx")):
            try:
                load_policy(spec, backend=backend)
            except PolicyError as exc:
                print(exc)
    """
    r = _run_blocked(code)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 2 and all("needs PyTorch, the [train] extra: pip install " in line for line in lines), lines
    assert "windowed" in lines[1]


def _copy(name: str, dst: Path) -> Path:
    return Path(shutil.copytree(BUNDLED_DIR / name, dst))


def _flip_every_7th(path: Path) -> None:
    """Every 7th weight of every tensor changes sign; written back with safetensors (a valid file)."""
    from safetensors.numpy import load_file, save_file

    tensors = load_file(str(path))
    for k, v in tensors.items():
        flat = v.reshape(-1).copy()
        flat[::7] *= -1
        tensors[k] = flat.reshape(v.shape)
    save_file(tensors, str(path))


@pytest.mark.parametrize("name", ["eat", "eabc", "ppo-single"])
def test_altered_weights_are_refused(name, tmp_path):
    p = _copy(name, tmp_path / name)
    _flip_every_7th(p / "model.safetensors")
    for backend in ("onnx", "torch"):
        with pytest.raises(PolicyError, match=r"model\.safetensors does not match the model_sha256"):
            load_policy(p, backend=backend)


def test_truncated_or_unreadable_onnx_is_refused(tmp_path):
    p = _copy("eat", tmp_path / "eat")
    data = (p / "model.onnx").read_bytes()
    (p / "model.onnx").write_bytes(data[: len(data) // 2])
    with pytest.raises(PolicyError, match=r"model\.onnx does not match the onnx_sha256"):
        load_policy(p)
    # the right hash recorded for a broken file: ONNX Runtime's refusal, still one PolicyError line
    from eat_deploy.policy.checkpoint import sha256

    cfg = json.loads((p / "config.json").read_text())
    (p / "config.json").write_text(json.dumps({**cfg, "onnx_sha256": sha256(p / "model.onnx")}))
    with pytest.raises(PolicyError, match="not a readable ONNX model") as err:
        load_policy(p)
    assert "\n" not in str(err.value)


def test_expert_without_a_recorded_hash_is_refused(tmp_path):
    p = _copy("ppo-single", tmp_path / "e")
    cfg = json.loads((p / "config.json").read_text())
    del cfg["model_sha256"]
    (p / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(PolicyError, match="records no model_sha256"):
        load_policy(p)


def test_missing_onnx_is_refused_until_exported_by_the_command(tmp_path):
    """Loading never exports; `eat-deploy policy export` does, and the result loads torch-free."""
    p = _copy("transformer", tmp_path / "tr")
    (p / "model.onnx").unlink()
    with pytest.raises(PolicyError, match=r"no model\.onnx; export it with `eat-deploy policy export ") as err:
        load_policy(p)
    assert str(p) in str(err.value)
    assert not (p / "model.onnx").exists()
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "policy", "export", str(p), "--json"],
                       capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout)
    assert res["max_abs_diff"] <= 1e-5 and res["replaced"] and (p / "model.onnx").is_file()
    cfg = json.loads((p / "config.json").read_text())
    from eat_deploy.policy.checkpoint import sha256

    assert cfg["onnx_sha256"] == res["onnx_sha256"] == sha256(p / "model.onnx")
    r = _run_blocked(f"""
        import numpy as np
        from eat_deploy.policy.base import load_policy
        from sim_twin.embodiment import STOCK
        pol = load_policy({str(p)!r})
        pol.reset([STOCK])
        print(type(pol).__name__, pol.act(np.zeros((1, 45), np.float32)).shape)
    """)
    assert r.returncode == 0 and r.stdout.split() == ["OnnxSequencePolicy", "(1,", "12)"], r.stderr[-3000:]


def test_export_command_refuses_what_has_no_export(tmp_path):
    for name in ("ppo-single",):
        r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "policy", "export", name],
                           capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert r.returncode == 2 and "Traceback" not in r.stderr and "nothing to export" in r.stderr


def test_demo_with_altered_weights_exits_2_in_one_line(tmp_path):
    p = _copy("eat", tmp_path / "eat-altered")
    _flip_every_7th(p / "model.safetensors")
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "demo", "--policy", str(p), "--seconds", "1"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2, (r.stdout[-2000:], r.stderr[-2000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "model.safetensors does not match the model_sha256" in lines[0]


def _tiny_gpt_checkpoint(out: Path, mode: str = "banded", kind: str = "eat", onnx: bool = False) -> Path:
    import torch

    from eat_deploy.policy.gpt import GPT, GPTConfig
    from eat_deploy.policy.sequence import save_checkpoint

    torch.manual_seed(0)
    m = GPT(GPTConfig(horizon=3, d_model=32, n_layer=1, n_head=2, dropout=0.0, mode=mode,
                      emb_dim=3 if kind == "eat" else 0)).eval()
    arch = {"type": "gpt", **m.cfg.to_dict()}
    norm = {k: getattr(m, k).numpy() for k in ("obs_mean", "obs_std", "act_mean", "act_std", "emb_mean", "emb_std")}
    emb_range = ([0.2] * 3, [0.4] * 3) if kind == "eat" else None
    return save_checkpoint(out, kind, m, arch, norm=norm, emb_range=emb_range, training={}, onnx=onnx)


def test_save_checkpoint_exports_eabc_and_it_runs_a_batch(tmp_path):
    """A freshly saved EABC carries its ONNX MLP (dynamic batch): torch-free, equal to torch for 3 robots."""
    import torch

    from eat_deploy.policy.gpt import MLP
    from eat_deploy.policy.onnx_policy import OnnxMLPPolicy
    from eat_deploy.policy.sequence import save_checkpoint

    torch.manual_seed(0)
    m = MLP(hidden=(32, 16)).eval()
    m.set_normalization({"emb_mean": torch.tensor([0.3, 0.25, 0.25]), "emb_std": torch.tensor([0.08, 0.04, 0.04])})
    arch = {"type": "mlp", "obs_dim": 45, "act_dim": 12, "emb_dim": 3, "hidden": [32, 16], "activation": "relu",
            "dropout": 0.0}
    norm = {k: getattr(m, k).numpy() for k in ("obs_mean", "obs_std", "act_mean", "act_std", "emb_mean", "emb_std")}
    out = save_checkpoint(tmp_path / "eabc", "eabc", m, arch, norm=norm, emb_range=([0.2] * 3, [0.4] * 3),
                          training={}, onnx=True)
    from eat_deploy.policy.checkpoint import sha256

    assert json.loads((out / "config.json").read_text())["onnx_sha256"] == sha256(out / "model.onnx")
    onnx_pol, torch_pol = load_policy(out), load_policy(out, backend="torch")
    assert isinstance(onnx_pol, OnnxMLPPolicy)
    shapes = [*SHAPES, Embodiment(0.2, 0.3, 0.2)]
    obs = np.random.default_rng(0).standard_normal((3, 45)).astype(np.float32)
    onnx_pol.reset(shapes)
    torch_pol.reset(shapes)
    assert np.abs(onnx_pol.act(obs) - torch_pol.act(obs)).max() <= 1e-5
    # a later save without the export removes the stale file (and its hash)
    save_checkpoint(out, "eabc", m, arch, norm=norm, emb_range=None, training={}, onnx=False)
    assert not (out / "model.onnx").exists() and "onnx_sha256" not in json.loads((out / "config.json").read_text())
