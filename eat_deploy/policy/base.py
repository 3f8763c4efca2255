"""The policy interface and the loader that resolves a name or a path to a policy.

A policy maps observations (built by :func:`sim_twin.policy_io.build_observation`) to raw
actions (mapped to joint targets by :func:`sim_twin.policy_io.action_to_q_des`), one
control step at a time, for a batch of robots that share nothing but the weights.
Sequence models keep their history inside; :meth:`Policy.reset` starts new episodes.

A checkpoint on disk is a folder (or the ``config.json`` inside it) holding
``config.json`` (with at least ``"kind"`` and the SHA-256 of each weight file),
``model.safetensors`` and, for the learned kinds, ``model.onnx``.  Loading never executes
pickled code and refuses a file whose hash differs from the recorded one.  Bundled policies live
in ``eat_deploy/policies/<name>/`` and are selected by name.

Backends: ``onnx`` (the default) runs every bundled policy with ONNX Runtime and numpy alone,
never importing torch; ``torch`` gives the learned kinds as torch modules (training, batched
evaluation, benchmarks).  The PPO experts are numpy MLPs under either.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from eat_deploy.errors import UserError
from sim_twin.embodiment import Embodiment

BUNDLED_DIR = Path(__file__).resolve().parent.parent / "policies"


class PolicyError(UserError):
    """A policy that cannot be found, read or used."""


@runtime_checkable
class Policy(Protocol):
    """What every policy offers (expert MLP, EAT, EABC, vanilla Transformer)."""

    name: str
    config: dict

    def reset(self, embodiments: list[Embodiment]) -> None:
        """Start new episodes for a batch of robots with these shapes (len = batch size)."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """One control step: observations (B, obs_dim) float32 -> raw actions (B, 12) float32."""

    def embodiment_range(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(min, max) of the embodiments it was trained on, or None if it ignores e."""


Loader = Callable[..., Policy]  # loader(path, config, backend=...) -> Policy
_LOADERS: dict[str, Loader] = {}
BACKENDS = ("onnx", "torch")


def register_loader(kind: str, loader: Loader) -> None:
    """Make ``config.json`` files with ``"kind": kind`` loadable; the loader takes ``backend=`` too."""
    _LOADERS[kind] = loader


def _import_loaders() -> None:
    # policy modules register themselves on import; import lazily to keep the CLI fast
    import importlib

    for mod in ("eat_deploy.policy.expert", "eat_deploy.policy.learned"):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise


def bundled_names() -> list[str]:
    if not BUNDLED_DIR.is_dir():
        return []
    return sorted(p.name for p in BUNDLED_DIR.iterdir() if (p / "config.json").is_file())


def resolve(name_or_path: str | Path) -> Path:
    """The checkpoint folder for a bundled name or a path."""
    path = Path(name_or_path)
    if path.name == "config.json":
        path = path.parent
    if (path / "config.json").is_file():
        return path
    bundled = BUNDLED_DIR / str(name_or_path)
    if (bundled / "config.json").is_file():
        return bundled
    names = ", ".join(bundled_names()) or "none bundled yet"
    raise PolicyError(f"no policy named or at {str(name_or_path)!r} (bundled: {names})")


def load_policy(name_or_path: str | Path, backend: str = "onnx") -> Policy:
    """Load a bundled policy by name, or a checkpoint folder by path, on ``backend`` (``onnx`` or ``torch``)."""
    if backend not in BACKENDS:
        raise PolicyError(f"backend must be one of {BACKENDS}, got {backend!r}")
    path = resolve(name_or_path)
    try:
        config = json.loads((path / "config.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PolicyError(f"{path / 'config.json'} is not a readable policy config: {exc}") from None
    if not isinstance(config, dict) or "kind" not in config:
        raise PolicyError(f"{path / 'config.json'} has no 'kind' field")
    _import_loaders()
    loader = _LOADERS.get(config["kind"])
    if loader is None:
        raise PolicyError(f"{path}: unknown policy kind {config['kind']!r} (known: {sorted(_LOADERS)})")
    return loader(path, config, backend=backend)
