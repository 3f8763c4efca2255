"""Warm start for a smaller sequence model: a trained GPT cut down to fewer blocks and a narrower MLP.

Why: the onboard step of a width-128, 3-block, 4x-MLP EAT reads 2.4 MB of block weights per
control step, more than one core's 2 MB L2 on the machines we measured, so its cost and its
spread come from memory traffic, not arithmetic (``docs/performance.md``, "Model size").  A
model retrained from scratch at a smaller size loses hours of training; cutting the trained one
down and fine-tuning it (``eat-deploy train --init-from``) recovers in minutes.

Two cuts, both ranked on training windows of the dataset being trained on:

* MLP units: unit j of a block is kept by its mean |GELU activation| times the norm of its
  outgoing weights (``fc2.weight[:, j]``), the output it can contribute;
* blocks: dropped greedily, each time the block whose removal raises the validation loss least.

Embeddings, LayerNorms, head and normalisation are kept as they are.
"""

from __future__ import annotations

import copy

import numpy as np

from eat_deploy.errors import UserError

#: architecture fields the warm start must share with its source
_SAME = ("type", "obs_dim", "act_dim", "emb_dim", "horizon", "mode", "d_model", "n_head", "max_timestep")


def check_compatible(source_kind: str, source_arch: dict, kind: str, arch: dict, name: str) -> None:
    """Raise a UserError unless ``arch`` is ``source_arch`` with at most as many blocks and MLP units."""
    if source_kind != kind:
        raise UserError(f"--init-from {name} is a {source_kind!r} checkpoint, not {kind!r}")
    diff = [k for k in _SAME if source_arch.get(k) != arch.get(k)]
    if diff:
        shown = ", ".join(f"{k} {source_arch.get(k)!r} vs {arch.get(k)!r}" for k in diff)
        raise UserError(f"--init-from {name}: a warm start keeps {', '.join(_SAME)}; differs in {shown}")
    if arch["n_layer"] > source_arch["n_layer"] or arch["mlp_ratio"] > source_arch["mlp_ratio"]:
        raise UserError(f"--init-from {name} has {source_arch['n_layer']} layers and MLP ratio "
                        f"{source_arch['mlp_ratio']}: it can only be cut down, not grown")


def mlp_importance(model, batches) -> list:
    """Per block, the importance of each MLP unit over ``batches`` of (obs, act, emb, t, valid) tensors."""
    import torch

    sums = [torch.zeros(b.mlp[0].out_features) for b in model.blocks]

    def hook(i):
        def f(_mod, _inp, out):
            sums[i] += out.abs().flatten(0, -2).mean(0).detach().cpu()
        return f

    handles = [b.mlp[1].register_forward_hook(hook(i)) for i, b in enumerate(model.blocks)]
    try:
        with torch.no_grad():
            for o, a, e, t, v in batches:
                model(o, a, e, t, v)
    finally:
        for h in handles:
            h.remove()
    n = max(len(batches), 1)
    return [s / n * b.mlp[2].weight.detach().cpu().norm(dim=0) for s, b in zip(sums, model.blocks, strict=True)]


def prune_mlp(model, importance: list, hidden: int) -> list[list[int]]:
    """Keep the ``hidden`` most important units of every block's MLP (in place); returns the kept indices."""
    import torch

    kept = []
    for block, imp in zip(model.blocks, importance, strict=True):
        idx = torch.sort(torch.argsort(imp, descending=True)[:hidden]).values
        fc, fc2 = block.mlp[0], block.mlp[2]
        new_fc = torch.nn.Linear(fc.in_features, hidden).to(fc.weight.device)
        new_fc2 = torch.nn.Linear(hidden, fc2.out_features).to(fc2.weight.device)
        with torch.no_grad():
            new_fc.weight.copy_(fc.weight[idx])
            new_fc.bias.copy_(fc.bias[idx])
            new_fc2.weight.copy_(fc2.weight[:, idx])
            new_fc2.bias.copy_(fc2.bias)
        block.mlp[0], block.mlp[2] = new_fc, new_fc2
        kept.append(idx.tolist())
    return kept


def drop_blocks(model, n_layer: int, loss_of) -> list[int]:
    """Remove blocks (in place), least harmful first by ``loss_of(model)``, until ``n_layer`` remain.

    Returns the dropped blocks' indices in the source model."""
    original = list(range(len(model.blocks)))
    dropped = []
    while len(model.blocks) > n_layer:
        losses = []
        for i in range(len(model.blocks)):
            trial = copy.deepcopy(model)
            del trial.blocks[i]
            losses.append(loss_of(trial))
        i = int(np.argmin(losses))
        del model.blocks[i]
        dropped.append(original.pop(i))
    return dropped


def shrink(source, arch: dict, batches, loss_of) -> tuple[object, dict]:
    """A copy of the trained GPT ``source`` cut to ``arch``'s blocks and MLP width, and a record of the cut."""
    from eat_deploy.policy.gpt import GPT, GPTConfig

    model = copy.deepcopy(source).eval()
    record = {"source_params": source.num_params(), "source_val_loss": round(loss_of(model), 6)}
    hidden = arch["mlp_ratio"] * arch["d_model"]
    if hidden < model.blocks[0].mlp[0].out_features:
        prune_mlp(model, mlp_importance(model, batches), hidden)
        record["mlp_hidden"] = hidden
    record["dropped_blocks"] = drop_blocks(model, arch["n_layer"], loss_of)
    target = GPT(GPTConfig.from_dict({k: v for k, v in arch.items() if k != "type"}))
    target.load_state_dict(model.state_dict(), strict=True)  # the cut model has exactly the new shapes
    record["params"] = target.num_params()
    record["val_loss"] = round(loss_of(target.eval()), 6)
    return target, record
