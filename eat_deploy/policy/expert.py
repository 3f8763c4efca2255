"""Per-embodiment PPO expert: the deterministic actor mean of an ELU MLP, in NumPy.

Why NumPy: for one robot at 50 Hz a 45-128-64-32-12 MLP is ~10 us in NumPy against ~100 us
of torch dispatch overhead, and it keeps the onboard controller free of torch.  Weights are
read from ``model.safetensors`` only (no pickle); every shape is checked against the config and
the file against the ``model_sha256`` it records.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from eat_deploy.policy.base import PolicyError, register_loader
from eat_deploy.policy.checkpoint import sha256, verify_file
from sim_twin.embodiment import Embodiment
from sim_twin.policy_io import ACT_DIM, layout_metadata

KIND = "expert-mlp"
CONFIG_VERSION = 1


def _elu(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0)))


class ExpertPolicy:
    """Deterministic MLP expert; ignores the embodiment (it was trained on one shape)."""

    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]], config: dict,
                 name: str = "expert") -> None:
        self.weights = weights
        self.config = config
        self.name = name
        self.obs_dim = weights[0][0].shape[1]

    def reset(self, embodiments: list[Embodiment]) -> None:
        """Stateless: nothing to reset."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        if x.shape[-1] != self.obs_dim:
            raise PolicyError(f"{self.name}: observation has {x.shape[-1]} dims, "
                              f"the expert expects {self.obs_dim}")
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(self.weights):
            x = x @ w.T + b
            if i < last:
                x = _elu(x)
        return x.astype(np.float32)

    def embodiment_range(self) -> tuple[np.ndarray, np.ndarray] | None:
        return None

    @property
    def embodiment(self) -> Embodiment:
        return Embodiment.from_sequence(self.config["embodiment"])


def export_actor(out_dir: Path, layers: list[tuple[np.ndarray, np.ndarray]], *, embodiment: Embodiment,
                 extra: dict) -> Path:
    """Write ``config.json`` (with the weights' ``model_sha256``) + ``model.safetensors`` for an MLP [(W, b), ...]."""
    from safetensors.numpy import save_file

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tensors = {}
    for i, (w, b) in enumerate(layers):
        tensors[f"layers.{i}.weight"] = np.ascontiguousarray(w, dtype=np.float32)
        tensors[f"layers.{i}.bias"] = np.ascontiguousarray(b, dtype=np.float32)
    hidden = [int(w.shape[0]) for w, _ in layers[:-1]]
    config = {
        "kind": KIND,
        "config_version": CONFIG_VERSION,
        "architecture": {"type": "mlp", "input_dim": int(layers[0][0].shape[1]), "hidden_dims": hidden,
                         "output_dim": int(layers[-1][0].shape[0]), "activation": "elu",
                         "output": "deterministic gaussian mean"},
        "obs": layout_metadata(),
        "embodiment": embodiment.to_list(),
        "embodiment_order": list(Embodiment.FIELDS),
        **extra,
    }
    tmp = out_dir / "model.safetensors.tmp"
    save_file(tensors, str(tmp))
    tmp.replace(out_dir / "model.safetensors")
    config["model_sha256"] = sha256(out_dir / "model.safetensors")
    (out_dir / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    return out_dir


def load_expert(path: Path, config: dict, backend: str = "onnx") -> ExpertPolicy:
    """Loader registered for ``kind: expert-mlp``: safetensors weights, validated against the config.

    The same numpy MLP on every ``backend``: the experts never need torch or ONNX Runtime.
    """
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    path = Path(path)
    file = path / "model.safetensors"
    arch = config.get("architecture")
    if not isinstance(arch, dict) or not isinstance(arch.get("hidden_dims"), list):
        raise PolicyError(f"{path / 'config.json'}: missing or malformed 'architecture'")
    if not file.is_file():
        raise PolicyError(f"{path}: no model.safetensors")
    try:
        tensors = load_file(str(file))
    except (SafetensorError, OSError, ValueError) as exc:
        raise PolicyError(f"{file} is not a valid safetensors file: {exc}") from None
    dims = [arch.get("input_dim"), *arch["hidden_dims"], arch.get("output_dim")]
    if dims[-1] != ACT_DIM:
        raise PolicyError(f"{path}: output_dim {dims[-1]} != {ACT_DIM} joints")
    layers = []
    for i in range(len(dims) - 1):
        w, b = tensors.get(f"layers.{i}.weight"), tensors.get(f"layers.{i}.bias")
        if w is None or b is None:
            raise PolicyError(f"{file}: tensor layers.{i}.weight/bias missing")
        if w.shape != (dims[i + 1], dims[i]) or b.shape != (dims[i + 1],):
            raise PolicyError(f"{file}: layer {i} has shape {w.shape}/{b.shape}, config says "
                              f"({dims[i + 1]}, {dims[i]})")
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
            raise PolicyError(f"{file}: layer {i} holds non-finite values")
        layers.append((w.astype(np.float32), b.astype(np.float32)))
    if len(tensors) != 2 * len(layers):
        raise PolicyError(f"{file}: {len(tensors)} tensors, expected {2 * len(layers)}")
    obs = config.get("obs", {})
    if obs.get("obs_dim") != dims[0]:
        raise PolicyError(f"{path}: obs layout dim {obs.get('obs_dim')} != network input {dims[0]}")
    verify_file(path, config, "model.safetensors", "model_sha256")
    return ExpertPolicy(layers, config, name=path.name)


register_loader(KIND, load_expert)
