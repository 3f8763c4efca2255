"""Writing ``model.onnx`` from the torch modules (needs torch: the ``[train]`` extra).

Two graphs, both with the normalisation inside (raw observations in, raw actions out):

* a banded EAT / Transformer: :class:`~eat_deploy.policy.gpt.StepModule`, the one-step update
  against a rolling key/value cache, batch 1 (the runtime keeps one cache per robot);
* EABC: the MLP on [s, e], with a dynamic batch axis.

Every export is checked against the torch module it came from before its hash is recorded.
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import numpy as np

from eat_deploy.policy.base import PolicyError
from eat_deploy.policy.checkpoint import MLP_NAMES, STEP_NAMES, sha256

#: an export whose actions differ from torch's by more than this is refused
EXPORT_TOLERANCE = 1e-5


@contextlib.contextmanager
def _quiet():
    """The dynamo exporter prints progress and warnings: keep them off the user's terminal."""
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def export_step_onnx(model, out: Path, batch: int = 1) -> Path:
    """Export the rolling-cache step of a banded GPT to ONNX (dynamo exporter, opset 20: GELU is one node)."""
    import torch

    from eat_deploy.policy.gpt import StepModule

    cfg = model.cfg
    k, v, cv = model.init_cache(batch)
    args = (torch.zeros(batch, cfg.act_dim), torch.zeros(batch, max(cfg.emb_dim, 1)), torch.zeros(batch, cfg.obs_dim),
            torch.zeros(batch, dtype=torch.long), k, v, cv)
    was_training = model.training
    model.eval()
    with _quiet(), torch.no_grad():
        torch.onnx.export(StepModule(model), args, str(out), input_names=STEP_NAMES[0], output_names=STEP_NAMES[1],
                          dynamo=True, opset_version=20, external_data=False, verbose=False)
    model.train(was_training)
    return Path(out)


def export_mlp_onnx(model, out: Path) -> Path:
    """Export EABC's MLP (obs, emb) -> act with a dynamic batch axis."""
    import torch

    batch = torch.export.Dim("batch", min=1)
    args = (torch.zeros(2, model.obs_mean.shape[0]), torch.zeros(2, model.emb_mean.shape[0]))
    was_training = model.training
    model.eval()
    with _quiet(), torch.no_grad():
        torch.onnx.export(model, args, str(out), input_names=MLP_NAMES[0], output_names=MLP_NAMES[1], dynamo=True,
                          opset_version=20, external_data=False, verbose=False,
                          dynamic_shapes={"obs": {0: batch}, "emb": {0: batch}})
    model.train(was_training)
    return Path(out)


def export_diff(model, kind: str, onnx_path: Path, steps: int = 64, seed: int = 0) -> float:
    """Max abs difference of the actions of ``onnx_path`` and of the torch ``model`` over one random episode."""
    import torch

    from eat_deploy.policy.onnx_policy import RollingStep, init_cache, open_session

    sess = open_session(onnx_path)
    rng = np.random.default_rng(seed)
    mean, std = model.obs_mean.numpy(), model.obs_std.numpy()
    obs = (mean + std * rng.standard_normal((steps, mean.shape[0]))).astype(np.float32)
    emb = (model.emb_mean.numpy() + 0.5 * model.emb_std.numpy()).astype(np.float32)[None]
    with torch.inference_mode():
        if kind == "eabc":
            ref = model(torch.from_numpy(obs), torch.from_numpy(np.repeat(emb, steps, 0))).numpy()
            got = sess.run(None, {"obs": obs, "emb": np.repeat(emb, steps, 0)})[0]
            return float(np.abs(ref - got).max())
        step = RollingStep(sess, init_cache(model.cfg, 1))
        prev, acts = np.zeros((1, model.cfg.act_dim), np.float32), []
        for t in range(steps):  # closed loop: a_{t-1} is the export's own last action
            prev = step(prev, emb, obs[t:t + 1], t)
            acts.append(prev[0])
        got = np.stack(acts)
        e = torch.from_numpy(emb)[None].expand(1, steps, emb.shape[1]) if model.cfg.emb_dim else None
        ref = model(torch.from_numpy(obs)[None], torch.from_numpy(got)[None], e, torch.arange(steps)[None])[0].numpy()
    return float(np.abs(ref - got).max())


def write_onnx(model, kind: str, out_dir: Path, config: dict) -> float:
    """Export ``out_dir/model.onnx``, check it against ``model`` and record its SHA-256 in ``config``.

    Returns the check's max abs action difference; above :data:`EXPORT_TOLERANCE` nothing is kept.
    """
    out_dir = Path(out_dir)
    tmp = out_dir / "model.onnx.tmp"
    (export_mlp_onnx if kind == "eabc" else export_step_onnx)(model, tmp)
    diff = export_diff(model, kind, tmp)
    if not diff <= EXPORT_TOLERANCE:
        tmp.unlink()
        raise PolicyError(f"{out_dir}: the ONNX export differs from torch by {diff:.2e} (> {EXPORT_TOLERANCE:g}); "
                          "not written")
    tmp.replace(out_dir / "model.onnx")
    config["onnx_sha256"] = sha256(out_dir / "model.onnx")
    return diff
