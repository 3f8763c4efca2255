"""The learned kinds as torch modules: building, saving and loading checkpoints, and the torch policies.

Kinds (``config.json["kind"]``):

``eat``          the Embodiment-aware Transformer (tokens e, s, a), :class:`SequencePolicy`
``transformer``  the vanilla Transformer baseline (tokens s, a), :class:`SequencePolicy`
``eabc``         embodiment-aware behaviour cloning (MLP on [s, e]), :class:`EABCPolicy`

This is the ``torch`` backend of :func:`eat_deploy.policy.base.load_policy` (training, batched
evaluation, benchmarks, the reference of the ONNX graphs); the default backend runs the same
checkpoints without torch (:mod:`eat_deploy.policy.onnx_policy`).  The checkpoint format is
:mod:`eat_deploy.policy.checkpoint`'s.  Loading reads safetensors and JSON only: no pickled code
ever runs, and any missing, extra, misshapen or non-finite tensor, or a file that does not match
its recorded hash, is a :class:`PolicyError`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from eat_deploy.policy.base import PolicyError
from eat_deploy.policy.checkpoint import (
    CONFIG_VERSION,
    EMBODIMENT_INPUTS,
    KINDS,
    NORM_KEYS,
    embodiment_input,
    gpt_config,
    has_onnx_export,
    require_torch,
    sha256,
    validate_config,
    verify_file,
)
from eat_deploy.policy.learned_policy import LearnedPolicy
from sim_twin.embodiment import Embodiment
from sim_twin.policy_io import layout_metadata

_sha256 = sha256  # the name older callers import


__all__ = ["CONFIG_VERSION", "EMBODIMENT_INPUTS", "KINDS", "EABCPolicy", "SequencePolicy", "build_model",
           "embodiment_input", "load_model", "load_torch_policy", "parameter_tensors", "save_checkpoint",
           "export_checkpoint"]


# --------------------------------------------------------------------------------------------
# building, saving and loading
# --------------------------------------------------------------------------------------------
def build_model(kind: str, arch: dict):
    """The torch module for a kind and its architecture dict."""
    from eat_deploy.policy.gpt import GPT, MLP

    if kind == "eabc":
        return MLP(obs_dim=arch["obs_dim"], act_dim=arch["act_dim"], emb_dim=arch["emb_dim"],
                   hidden=tuple(arch["hidden"]), dropout=arch.get("dropout", 0.0))
    cfg = gpt_config(arch)
    if (kind == "eat") != bool(cfg.emb_dim):
        raise ValueError(f"kind {kind!r} with emb_dim {cfg.emb_dim}")
    return GPT(cfg)


def parameter_tensors(model) -> dict:
    """The tensors that go into model.safetensors: everything but the normalisation buffers."""
    return {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items() if k not in NORM_KEYS}


def save_checkpoint(out_dir: Path, kind: str, model, arch: dict, *, norm: dict, emb_range, training: dict,
                    onnx: bool = False) -> Path:
    """Write ``config.json`` + ``model.safetensors``, and ``model.onnx`` if asked and the kind has an export.

    A save without the export removes a stale ``model.onnx``, so the folder never holds an export of
    other weights.
    """
    from safetensors.torch import save_file

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "model.safetensors.tmp"
    save_file(parameter_tensors(model), str(tmp), metadata={"kind": kind})
    tmp.replace(out_dir / "model.safetensors")
    config = {
        "kind": kind,
        "config_version": CONFIG_VERSION,
        "architecture": arch,
        "obs": layout_metadata(),
        "normalization": {k: [float(x) for x in np.asarray(v).ravel()] for k, v in norm.items()},
        "embodiment_range": None if emb_range is None else [list(map(float, emb_range[0])),
                                                            list(map(float, emb_range[1]))],
        "embodiment_order": list(Embodiment.FIELDS),
        "embodiment_input": "clamp",
        "training": training,
        "model_sha256": sha256(out_dir / "model.safetensors"),
    }
    onnx_path = out_dir / "model.onnx"
    if onnx and has_onnx_export(kind, arch):
        from eat_deploy.policy.export import write_onnx

        write_onnx(model, kind, out_dir, config)
    elif onnx_path.exists():
        onnx_path.unlink()
    write_config(out_dir, config)
    return out_dir


def write_config(out_dir: Path, config: dict) -> None:
    """``config.json`` atomically, in the layout every learned checkpoint uses (indent 1)."""
    tmpc = Path(out_dir) / "config.json.tmp"
    tmpc.write_text(json.dumps(config, indent=1) + "\n")
    tmpc.replace(Path(out_dir) / "config.json")


def load_model(path: Path, config: dict):
    """Validate the config and the safetensors file (contents, then hash) and return the eval-mode torch module."""
    import torch
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    validate_config(path, config)
    kind, arch, norm = config["kind"], config["architecture"], config["normalization"]
    try:
        model = build_model(kind, arch)
    except (KeyError, TypeError, ValueError) as exc:
        raise PolicyError(f"{path / 'config.json'}: bad architecture ({exc})") from None
    file = path / "model.safetensors"
    if not file.is_file():
        raise PolicyError(f"{path}: no model.safetensors")
    try:
        tensors = load_file(str(file))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise PolicyError(f"{file} is not a valid safetensors file ({exc}); policies are never unpickled") from None
    expected = parameter_tensors(model)
    miss = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if miss or extra:
        raise PolicyError(f"{file}: tensors missing {miss[:4]}{'...' if len(miss) > 4 else ''}, "
                          f"unexpected {extra[:4]}{'...' if len(extra) > 4 else ''}")
    for k, v in expected.items():
        if tuple(tensors[k].shape) != tuple(v.shape):
            raise PolicyError(f"{file}: {k} has shape {tuple(tensors[k].shape)}, architecture says {tuple(v.shape)}")
        if tensors[k].is_floating_point() and not torch.isfinite(tensors[k]).all():
            raise PolicyError(f"{file}: {k} holds non-finite values")
    verify_file(path, config, "model.safetensors", "model_sha256")
    state = dict(tensors)
    for k in NORM_KEYS:
        ref = model.state_dict()[k]
        val = torch.tensor(norm[k], dtype=torch.float32)
        if val.shape != ref.shape or not torch.isfinite(val).all() or (k.endswith("_std") and (val <= 0).any()):
            raise PolicyError(f"{path / 'config.json'}: normalization {k} is malformed")
        state[k] = val
    model.load_state_dict(state, strict=True)
    return model.eval()


def export_checkpoint(path: Path) -> dict:
    """``eat-deploy policy export``: (re)write a checkpoint's ``model.onnx`` from its verified safetensors."""
    from eat_deploy.policy.base import resolve
    from eat_deploy.policy.export import write_onnx

    path = resolve(path)
    try:
        config = json.loads((path / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PolicyError(f"{path / 'config.json'} is not a readable policy config: {exc}") from None
    kind = config.get("kind") if isinstance(config, dict) else None
    if kind not in KINDS:
        raise PolicyError(f"{path}: kind {kind!r} has nothing to export (only {', '.join(KINDS)} run from "
                          "model.onnx; the experts run in numpy)")
    arch = config.get("architecture") if isinstance(config.get("architecture"), dict) else {}
    if kind in ("eat", "transformer") and not has_onnx_export(kind, arch):
        raise PolicyError(f"{path}: a windowed {kind} has no one-step update to export (it runs in torch)")
    require_torch(f"{path}: exporting model.onnx")
    model = load_model(path, config)
    old = config.get("onnx_sha256")
    diff = write_onnx(model, kind, path, config)
    write_config(path, config)
    return {"path": str(path), "kind": kind, "onnx_sha256": config["onnx_sha256"], "replaced": old is not None,
            "unchanged": old == config["onnx_sha256"], "max_abs_diff": diff}


# --------------------------------------------------------------------------------------------
# policies
# --------------------------------------------------------------------------------------------
class EABCPolicy(LearnedPolicy):
    """MLP on [s, e]: stateless."""

    def __init__(self, model, config: dict, name: str, path: Path | None = None) -> None:
        super().__init__(config, name, path)
        self.model = model

    def reset(self, embodiments: list[Embodiment]) -> None:
        import torch

        self._set_embodiments(embodiments)
        self._et = torch.from_numpy(self._e)

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        x = self._check_obs(obs)
        with torch.inference_mode():
            return self.model(torch.from_numpy(x), self._et).numpy().astype(np.float32)


class SequencePolicy(LearnedPolicy):
    """EAT or the vanilla Transformer in torch, batched; history is kept inside, per robot.

    Banded: the in-place ring-buffer step (:meth:`GPT.step_ring`); windowed: the last H steps
    re-encoded every step.
    """

    def __init__(self, model, config: dict, name: str, path: Path | None = None) -> None:
        super().__init__(config, name, path)
        self.model = model
        self.cfg = model.cfg

    def reset(self, embodiments: list[Embodiment]) -> None:
        import torch

        b = self._set_embodiments(embodiments)
        cfg = self.cfg
        self._t = np.zeros(b, dtype=np.int64)
        self._prev = np.zeros((b, cfg.act_dim), dtype=np.float32)
        if cfg.mode == "banded":
            self._ring = self.model.init_ring(b)
            self._et = torch.from_numpy(self._e)
        else:
            h = cfg.horizon
            self._hist = {
                "obs": torch.zeros(b, h, cfg.obs_dim), "act": torch.zeros(b, h, cfg.act_dim),
                "t": torch.zeros(b, h, dtype=torch.long), "valid": torch.zeros(b, h, dtype=torch.bool),
            }
            self._et = torch.from_numpy(self._e)[:, None, :].expand(b, h, 3)

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        x = self._check_obs(obs)
        emb = self._e if self.cfg.emb_dim else np.zeros((len(x), 1), np.float32)
        if self.cfg.mode == "banded":
            with torch.inference_mode():
                a = self.model.step_ring(torch.from_numpy(self._prev), torch.from_numpy(emb), torch.from_numpy(x),
                                         torch.from_numpy(self._t), self._ring).numpy()
        else:
            hs = self._hist
            for key in hs:
                hs[key] = torch.roll(hs[key], -1, dims=1)
            hs["obs"][:, -1] = torch.from_numpy(x)
            hs["act"][:, -1] = 0.0  # placeholder: s_t never attends to a_t
            hs["t"][:, -1] = torch.from_numpy(self._t)
            hs["valid"][:, -1] = True
            with torch.inference_mode():
                pred = self.model(hs["obs"], hs["act"], self._et if self.cfg.emb_dim else None, hs["t"], hs["valid"])
            a = pred[:, -1].numpy()
            hs["act"][:, -1] = torch.from_numpy(a)
        a = np.asarray(a, dtype=np.float32)
        self._prev = a.copy()
        self._t = self._t + 1
        return a


def load_torch_policy(path: Path, config: dict):
    """The torch policy of a learned checkpoint (``backend="torch"``, and windowed models)."""
    path = Path(path)
    model = load_model(path, config)
    if config["kind"] == "eabc":
        return EABCPolicy(model, config, name=path.name, path=path)
    return SequencePolicy(model, config, name=path.name, path=path)
