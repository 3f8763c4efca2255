"""Warm start by cutting a trained GPT down: the cuts keep what matters, and train --init-from records them."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from eat_deploy.errors import UserError
from eat_deploy.learning.shrink import check_compatible, drop_blocks, mlp_importance, prune_mlp
from eat_deploy.policy.gpt import GPT, GPTConfig

torch.set_num_threads(1)
CFG = dict(obs_dim=45, act_dim=12, emb_dim=3, horizon=4, d_model=16, n_layer=3, n_head=1, dropout=0.0, mlp_ratio=4)


def _model(**kw) -> GPT:
    torch.manual_seed(0)
    m = GPT(GPTConfig(**{**CFG, **kw})).eval()
    for p in m.parameters():  # weights large enough that every block changes the output
        torch.nn.init.normal_(p, std=0.3)
    return m


def _batch(n=3, t=8):
    g = torch.Generator().manual_seed(1)
    return (torch.randn(n, t, 45, generator=g), torch.randn(n, t, 12, generator=g), torch.randn(n, t, 3, generator=g),
            torch.arange(t).expand(n, t), torch.ones(n, t, dtype=torch.bool))


@torch.no_grad()
def test_pruning_keeps_the_units_that_carry_the_output():
    m = _model()
    dead = torch.arange(0, 64, 2)  # half the units of every block contribute nothing
    for b in m.blocks:
        b.mlp[2].weight[:, dead] = 0.0
    batch = _batch()
    before = m(*batch)
    kept = prune_mlp(m, mlp_importance(m, [batch]), 32)
    assert all(set(k).isdisjoint(dead.tolist()) for k in kept)
    assert all(b.mlp[0].out_features == 32 and b.mlp[2].in_features == 32 for b in m.blocks)
    torch.testing.assert_close(m(*batch), before, rtol=0, atol=1e-6)


@torch.no_grad()
def test_the_block_that_does_nothing_is_dropped_first():
    m = _model()
    idle = m.blocks[1]
    for lin in (idle.attn.proj, idle.mlp[2]):  # a block that writes nothing to the residual stream
        lin.weight.zero_()
        lin.bias.zero_()
    batch = _batch()
    before = m(*batch)
    dropped = drop_blocks(m, 2, lambda x: float((x(*batch) - before).abs().mean()))
    assert dropped == [1] and len(m.blocks) == 2
    torch.testing.assert_close(m(*batch), before, rtol=0, atol=1e-6)


def test_a_warm_start_can_only_cut_down():
    arch = {"type": "gpt", **CFG, "max_timestep": 1024}
    check_compatible("eat", arch, "eat", {**arch, "n_layer": 2, "mlp_ratio": 2}, "src")
    with pytest.raises(UserError, match="cut down"):
        check_compatible("eat", arch, "eat", {**arch, "n_layer": 4}, "src")
    with pytest.raises(UserError, match="d_model"):
        check_compatible("eat", arch, "eat", {**arch, "d_model": 32}, "src")
    with pytest.raises(UserError, match="transformer"):
        check_compatible("transformer", arch, "eat", arch, "src")


def test_train_init_from_records_the_cut_and_resumes(dataset, tmp_path):
    from eat_deploy.learning.train import TrainConfig, train
    from eat_deploy.policy.base import load_policy

    tiny = dict(horizon=4, d_model=32, n_head=2, batch_size=16, warmup=10, log_every=10, threads=1,
                export_onnx=False, save_every=20)
    train(TrainConfig(model="eat", n_layer=3, steps=40, **tiny), dataset, tmp_path / "big", progress=False,
          log=lambda m: None)
    small = tmp_path / "small"
    cfg = TrainConfig(model="eat", n_layer=2, mlp_ratio=2, steps=20, init_from=str(tmp_path / "big"), **tiny)
    train(cfg, dataset, small, progress=False, log=lambda m: None)
    c = json.loads((small / "config.json").read_text())
    big = json.loads((tmp_path / "big" / "config.json").read_text())
    assert c["architecture"]["n_layer"] == 2 and c["architecture"]["mlp_ratio"] == 2
    init = c["training"]["init"]
    assert len(init["dropped_blocks"]) == 1 and init["mlp_hidden"] == 64
    assert init["from_model_sha256"] == big["model_sha256"]
    assert c["normalization"] == big["normalization"]
    assert load_policy(small, backend="torch").model.num_params() == init["params"]
    cfg.steps = 40
    res = train(cfg, dataset, small, resume=True, progress=False, log=lambda m: None)
    assert res["steps"] == 40
    assert json.loads((small / "config.json").read_text())["training"]["init"] == init


def test_cli_init_from_a_bigger_model_is_one_line(dataset, tmp_path):
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "train", "--data", str(dataset), "--init-from", "eat",
                        "--layers", "4", "--steps", "1", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "cut down" in r.stderr
