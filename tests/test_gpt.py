"""EAT network: shapes, masks (no NaN, no future leak), exact rolling-cache step, ONNX == torch."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from eat_deploy.policy.gpt import GPT, GPTConfig

torch.set_num_threads(1)


def _model(**kw) -> GPT:
    torch.manual_seed(0)
    cfg = dict(horizon=4, d_model=32, n_layer=2, n_head=2, dropout=0.1)
    cfg.update(kw)
    return GPT(GPTConfig(**cfg)).eval()


def _inputs(b=3, t=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, t, 45, generator=g), torch.randn(b, t, 12, generator=g),
            torch.rand(b, 1, 3, generator=g).expand(b, t, 3) * 0.2 + 0.2)


@pytest.mark.parametrize("mode", ["banded", "windowed"])
@pytest.mark.parametrize("emb_dim", [3, 0])
def test_shapes_and_no_future_leak(mode, emb_dim):
    m = _model(mode=mode, emb_dim=emb_dim)
    obs, act, emb = _inputs()
    e = emb if emb_dim else None
    pred = m(obs, act, e)
    assert pred.shape == (3, 12, 12)
    # a_t and everything after step t must not change the prediction for step t
    act2, obs2 = act.clone(), obs.clone()
    act2[:, 5:] += 10.0
    obs2[:, 6:] -= 5.0
    pred2 = m(obs2, act2, e)
    assert torch.allclose(pred[:, :6], pred2[:, :6], atol=1e-6)
    assert not torch.allclose(pred[:, 6:], pred2[:, 6:])


def test_band_limits_first_layer_context():
    """In banded mode a one-layer model at step t sees exactly the last H timesteps."""
    m = _model(mode="banded", n_layer=1, horizon=3)
    obs, act, emb = _inputs()
    pred = m(obs, act, emb)
    obs2 = obs.clone()
    obs2[:, 0] += 10.0  # outside the band of steps >= 3 (tokens of step 0 are > W back)
    pred2 = m(obs2, act, emb)
    assert torch.allclose(pred[:, 3:], pred2[:, 3:], atol=1e-6)
    assert not torch.allclose(pred[:, :3], pred2[:, :3])


def test_padding_never_nan():
    m = _model(mode="windowed")
    obs, act, emb = _inputs(b=4)
    valid = torch.ones(4, 12, dtype=torch.bool)
    valid[0] = False  # an all-padding row
    valid[1, :7] = False  # left padding
    valid[2, ::2] = False
    pred = m(obs, act, emb, valid=valid)
    assert torch.isfinite(pred).all()
    # left padding: the real steps do not depend on what sits in the padded slots
    obs2 = obs.clone()
    obs2[1, :7] = 1e4
    assert torch.allclose(m(obs2, act, emb, valid=valid)[1, 7:], pred[1, 7:], atol=1e-5)
    # gradients are finite too
    m.train()
    loss = m(obs, act, emb, valid=valid)[valid].pow(2).mean()
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)


@pytest.mark.parametrize("emb_dim,horizon,max_t", [(3, 4, 1024), (3, 1, 1024), (0, 3, 1024), (3, 20, 1024), (3, 4, 16)])
def test_step_equals_full_forward(emb_dim, horizon, max_t):
    """State-wise rolling-cache steps == the training forward pass over the whole episode.

    ``max_t`` 16 < 50 steps: past the last timestep embedding both paths clamp (long robot runs).
    """
    m = _model(emb_dim=emb_dim, horizon=horizon, max_timestep=max_t)
    b, t = 3, 50
    obs, act, emb = _inputs(b, t, seed=1)
    full = m(obs, act, emb if emb_dim else None)
    k, v, cv = m.init_cache(b)
    prev = torch.zeros(b, 12)
    outs = []
    with torch.no_grad():
        for i in range(t):
            a, k, v, cv = m.step(prev, emb[:, i] if emb_dim else torch.zeros(b, 1), obs[:, i], torch.full((b,), i),
                                 k, v, cv)
            outs.append(a)
            prev = act[:, i]
    diff = (torch.stack(outs, 1) - full).abs().max().item()
    assert diff <= 1e-5, diff
    # the in-place ring-buffer variant used for batched rollouts gives the same numbers
    state, prev, ring = m.init_ring(b), torch.zeros(b, 12), []
    with torch.no_grad():
        for i in range(t):
            ring.append(m.step_ring(prev, emb[:, i] if emb_dim else torch.zeros(b, 1), obs[:, i],
                                    torch.full((b,), i), state))
            prev = act[:, i]
    assert (torch.stack(ring, 1) - full).abs().max().item() <= 1e-5


def test_windowed_policy_matches_forward(tmp_path):
    """The windowed policy re-encodes the last H steps: equal to a forward pass over that window."""
    from eat_deploy.policy.sequence import SequencePolicy
    from sim_twin.embodiment import STOCK

    m = _model(mode="windowed", horizon=3, dropout=0.0)
    pol = SequencePolicy(m, {"kind": "eat", "architecture": {"obs_dim": 45}}, "w")
    pol.reset([STOCK])
    obs, _, _ = _inputs(1, 6)
    acts = [pol.act(obs[0, i:i + 1].numpy()) for i in range(6)]
    e = torch.from_numpy(STOCK.as_array())[None, None].expand(1, 3, 3)
    window_act = torch.from_numpy(np.concatenate(acts[2:5]))[None]
    ref = m(obs[:, 3:6], torch.cat([window_act[:, 1:], torch.zeros(1, 1, 12)], 1), e,
            torch.arange(3, 6)[None])[0, -1]
    assert np.abs(ref.detach().numpy() - acts[5][0]).max() < 1e-5


@pytest.fixture(scope="module")
def banded_ckpt(tmp_path_factory):
    """A tiny banded EAT saved with its ONNX step (one export for the module)."""
    from eat_deploy.policy.sequence import save_checkpoint

    out = tmp_path_factory.mktemp("ckpt") / "eat-tiny"
    m = _model(horizon=5, dropout=0.0)
    arch = {"type": "gpt", **m.cfg.to_dict()}
    norm = {k: getattr(m, k).numpy() for k in ("obs_mean", "obs_std", "act_mean", "act_std", "emb_mean", "emb_std")}
    save_checkpoint(out, "eat", m, arch, norm=norm, emb_range=([0.2] * 3, [0.4] * 3), training={}, onnx=True)
    return out


def test_onnx_equals_torch(banded_ckpt):
    """The saved step in ONNX Runtime (numpy cache, one per robot) == the torch ring-buffer step, for 2 robots."""
    from eat_deploy.policy.base import load_policy
    from eat_deploy.policy.onnx_policy import OnnxSequencePolicy
    from eat_deploy.policy.sequence import SequencePolicy
    from sim_twin.embodiment import Embodiment

    cfg = json.loads((banded_ckpt / "config.json").read_text())
    assert "onnx_sha256" in cfg and (banded_ckpt / "model.onnx").is_file()
    p_onnx, p_torch = load_policy(banded_ckpt), load_policy(banded_ckpt, backend="torch")
    assert isinstance(p_onnx, OnnxSequencePolicy) and isinstance(p_torch, SequencePolicy)
    e = [Embodiment(0.3, 0.2, 0.25), Embodiment(0.4, 0.3, 0.2)]
    rng = np.random.default_rng(0)
    diff = 0.0
    for _episode in range(2):  # a second reset starts from an empty cache again
        p_onnx.reset(e)
        p_torch.reset(e)
        for _ in range(40):
            o = rng.standard_normal((2, 45)).astype(np.float32)
            diff = max(diff, float(np.abs(p_onnx.act(o) - p_torch.act(o)).max()))
    assert diff <= 1e-5, diff


@pytest.mark.parametrize("kw", [dict(), dict(emb_dim=0, horizon=3), dict(horizon=1, n_layer=3, n_head=4)])
def test_numpy_cache_is_init_cache(kw):
    """The torch-free runtime's empty cache is GPT.init_cache's: shapes, dtypes and values."""
    from eat_deploy.policy.onnx_policy import init_cache

    m = _model(**kw)
    for b in (1, 3):
        ref = m.init_cache(b)
        got = init_cache(m.cfg, b)
        for r, g in zip(ref, got, strict=True):
            assert g.shape == tuple(r.shape) and g.dtype == r.numpy().dtype and np.array_equal(g, r.numpy())


def test_bench_policy_fields(banded_ckpt):
    from eat_deploy.learning.bench import bench_policy

    res = bench_policy(str(banded_ckpt), steps=40, warmup=5)
    for k in ("p50_ms", "p99_ms", "recompute_p99_ms", "max_abs_diff"):
        assert isinstance(res[k], float) and res[k] >= 0
    assert res["max_abs_diff"] <= 1e-5
    assert res["max_abs_diff_torch_step"] <= 1e-5


def test_bench_policy_times_an_untrained_architecture():
    from eat_deploy.learning.bench import bench_policy

    res = bench_policy("eat", steps=20, warmup=2, horizon=4, architecture=(32, 1, 2))
    assert (res["d_model"], res["n_layer"], res["mlp_ratio"], res["horizon"]) == (32, 1, 2, 4)
    assert res["policy"] == "untrained-stand-in" and "--architecture 32,1,2" in res["note"]
    assert res["max_abs_diff"] <= 1e-5


def test_bench_policy_bad_architecture_is_one_line():
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "bench", "policy", "--architecture", "128,x"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "Traceback" not in r.stderr and "WIDTH,LAYERS,MLP_RATIO" in r.stderr
