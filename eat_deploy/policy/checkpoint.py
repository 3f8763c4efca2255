"""What a learned checkpoint folder must hold, checked without torch: config fields, file hashes, exports.

A learned checkpoint (kinds ``eat``, ``transformer``, ``eabc``) is ``config.json`` (kind, architecture,
observation layout and version, normalisation, embodiment range, training record, ``model_sha256``
and, where exported, ``onnx_sha256``), ``model.safetensors`` (the parameters) and ``model.onnx``
(the network as one ONNX graph: the rolling-cache step of a banded GPT, the MLP of EABC).  Every
file that is read is first checked against its recorded SHA-256: a copy that was altered, truncated
or swapped is refused with one line instead of being run.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from eat_deploy.policy.base import PolicyError
from eat_deploy.policy.gpt_config import GPTConfig
from sim_twin.policy_io import ACT_DIM, OBS_VERSION, layout_metadata, layout_named

CONFIG_VERSION = 1
KINDS = ("eat", "transformer", "eabc")
NORM_KEYS = ("obs_mean", "obs_std", "act_mean", "act_std", "emb_mean", "emb_std")
EMBODIMENT_INPUTS = ("clamp", "raw")
#: input and output names of the exported graphs
STEP_NAMES = (["prev_act", "emb", "obs", "t", "k_cache", "v_cache", "cache_valid"],
              ["act", "k_out", "v_out", "valid_out"])
MLP_NAMES = (["obs", "emb"], ["act"])
#: what the command that writes a missing or stale export is called
EXPORT_COMMAND = "eat-deploy policy export"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify_file(path: Path, config: dict, name: str, key: str) -> Path:
    """``path/name`` if its SHA-256 is the one ``config[key]`` records, else a one-line :class:`PolicyError`."""
    file = Path(path) / name
    recorded = config.get(key)
    if not isinstance(recorded, str):
        raise PolicyError(f"{file}: config.json records no {key}, so the file cannot be checked")
    if not file.is_file():
        raise PolicyError(f"{file} is missing")
    if sha256(file) != recorded:
        raise PolicyError(f"{file} does not match the {key} in config.json (altered or truncated copy)")
    return file


def has_onnx_export(kind: str, arch: dict) -> bool:
    """EABC's MLP and a banded GPT's one-step update export exactly; a windowed GPT has no step."""
    return kind == "eabc" or arch.get("mode") == "banded"


def embodiment_input(config: dict, name: str = "policy") -> str:
    """How a checkpoint presents e to its network: ``clamp`` (default) to the trained range, or ``raw``."""
    mode = config.get("embodiment_input", "clamp")
    if mode not in EMBODIMENT_INPUTS:
        raise PolicyError(f"{name}: config.json embodiment_input must be one of {EMBODIMENT_INPUTS}, got {mode!r}")
    return mode


def gpt_config(arch: dict) -> GPTConfig:
    return GPTConfig.from_dict({k: v for k, v in arch.items() if k != "type"})


def validate_config(path: Path, config: dict) -> None:
    """Kind, version, observation layout, architecture and normalisation fields, or a :class:`PolicyError`."""
    kind = config.get("kind")
    if kind not in KINDS:
        raise PolicyError(f"{path}: kind {kind!r} is not one of {KINDS}")
    if config.get("config_version") != CONFIG_VERSION:
        raise PolicyError(f"{path}: config_version {config.get('config_version')!r}, this code reads "
                          f"{CONFIG_VERSION}")
    obs = config.get("obs")
    version = obs.get("obs_version") if isinstance(obs, dict) else None
    if version != OBS_VERSION:
        raise PolicyError(f"{path}: observation layout version {version!r} != {OBS_VERSION} of sim_twin.policy_io "
                          "(retrain the policy)")
    name = layout_named(obs.get("obs_layout"))
    if name is None or obs.get("obs_layout") != layout_metadata(name)["obs_layout"]:
        raise PolicyError(f"{path}: observation layout differs from sim_twin.policy_io's")
    arch, norm = config.get("architecture"), config.get("normalization")
    if not isinstance(arch, dict) or not isinstance(norm, dict):
        raise PolicyError(f"{path / 'config.json'}: missing or malformed 'architecture' / 'normalization'")
    missing = [k for k in NORM_KEYS if k not in norm]
    if missing:
        raise PolicyError(f"{path / 'config.json'}: normalization lacks {', '.join(missing)}")
    try:
        if kind == "eabc":
            [int(h) for h in arch["hidden"]]
            int(arch["emb_dim"])
        else:
            cfg = gpt_config(arch)
            if (kind == "eat") != bool(cfg.emb_dim):
                raise ValueError(f"kind {kind!r} with emb_dim {cfg.emb_dim}")
    except (KeyError, TypeError, ValueError) as exc:
        raise PolicyError(f"{path / 'config.json'}: bad architecture ({exc})") from None
    if arch.get("obs_dim") != obs.get("obs_dim") or arch.get("act_dim") != ACT_DIM:
        raise PolicyError(f"{path}: network dims {arch.get('obs_dim')}->{arch.get('act_dim')} do not match "
                          f"the observation layout {obs.get('obs_dim')}->{ACT_DIM}")
    embodiment_input(config, path.name)


def require_torch(what: str) -> None:
    """Import torch, or a one-line :class:`PolicyError` naming the extra that installs it (``[train]``)."""
    try:
        import torch  # noqa: F401
    except ModuleNotFoundError as exc:
        if exc.name != "torch":
            raise
        from eat_deploy.extras import install_command

        raise PolicyError(f"{what} needs PyTorch, the [train] extra: {install_command('train')}") from None
