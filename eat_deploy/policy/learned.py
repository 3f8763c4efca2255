"""The learned kinds (``eat``, ``transformer``, ``eabc``): what their policies share, and their loader.

Two backends run the same checkpoint (:func:`eat_deploy.policy.base.load_policy`'s ``backend``):

``onnx`` (default)  ``model.onnx`` in ONNX Runtime with numpy around it
                    (:mod:`eat_deploy.policy.onnx_policy`): torch is never imported, so the robot's
                    install runs every bundled policy.  A windowed GPT has no one-step export and
                    runs in torch (:mod:`eat_deploy.policy.sequence`), which then must be installed.
``torch``           the torch modules (:mod:`eat_deploy.policy.sequence`): training, batched
                    evaluation, benchmarks and the reference the ONNX graphs are tested against.

Both check ``model.safetensors`` against ``model_sha256`` and, when present, ``model.onnx`` against
``onnx_sha256``; the ONNX backend refuses a checkpoint without ``model.onnx`` and names the command
that exports it: nothing is exported behind the user's back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eat_deploy.policy.base import PolicyError, register_loader
from eat_deploy.policy.checkpoint import (
    EXPORT_COMMAND,
    KINDS,
    embodiment_input,
    has_onnx_export,
    require_torch,
    validate_config,
    verify_file,
)
from sim_twin.embodiment import Embodiment, EmbodimentBox


class LearnedPolicy:
    """e per robot (clamped to the trained range unless the checkpoint says ``raw``) and observation checks."""

    def __init__(self, config: dict, name: str, path: Path | None = None) -> None:
        self.config = config
        self.name = name
        self.path = path
        self.kind = config["kind"]
        self.uses_embodiment = self.kind != "transformer"
        self.embodiment_input = embodiment_input(config, name)
        self._e: np.ndarray | None = None

    def embodiment_range(self) -> tuple[np.ndarray, np.ndarray] | None:
        r = self.config.get("embodiment_range")
        if r is None or not self.uses_embodiment:
            return None
        return np.asarray(r[0], dtype=np.float32), np.asarray(r[1], dtype=np.float32)

    def _set_embodiments(self, embodiments: list[Embodiment]) -> int:
        """Store e per robot, clamped to the trained range unless the checkpoint says ``raw``.

        Clamping: a body outside the range is presented as the nearest trained one, so the network
        never sees an e it was not trained on (docs/results-notes.md measures both ways).
        """
        if not embodiments:
            raise PolicyError(f"{self.name}: reset needs at least one embodiment")
        e = np.stack([e.as_array() for e in embodiments]).astype(np.float32)
        rng = self.embodiment_range()
        if rng is not None and self.embodiment_input == "clamp":
            e = EmbodimentBox.of(*rng).clip(e)
        self._e = e
        return len(embodiments)

    def _check_obs(self, obs: np.ndarray) -> np.ndarray:
        if self._e is None:
            raise PolicyError(f"{self.name}: call reset(embodiments) before act()")
        dim = self.config["architecture"]["obs_dim"]
        x = np.asarray(obs, dtype=np.float32)
        if x.shape[-1] != dim:
            raise PolicyError(f"{self.name}: observation has {x.shape[-1]} dims, the policy expects {dim}")
        x = np.ascontiguousarray(x.reshape(-1, dim))
        if x.shape[0] != self._e.shape[0]:
            raise PolicyError(f"{self.name}: {x.shape[0]} observations for {self._e.shape[0]} robots")
        return x


def load_learned(path: Path, config: dict, backend: str = "onnx"):
    """Loader registered for the learned kinds: the ONNX policy, or the torch one when asked or needed."""
    path = Path(path)
    validate_config(path, config)
    if (path / "model.onnx").exists():
        verify_file(path, config, "model.onnx", "onnx_sha256")
    exported = has_onnx_export(config["kind"], config["architecture"])
    if backend == "onnx" and exported:
        verify_file(path, config, "model.safetensors", "model_sha256")
        if not (path / "model.onnx").is_file():
            raise PolicyError(f"{path}: no model.onnx; export it with `{EXPORT_COMMAND} {path}` (needs torch)")
        from eat_deploy.policy.onnx_policy import load_onnx_policy

        return load_onnx_policy(path, config)
    require_torch(f"{path}: the torch backend" if backend == "torch" else
                  f"{path}: a windowed {config['kind']} (no ONNX step exists for it)")
    from eat_deploy.policy.sequence import load_torch_policy

    return load_torch_policy(path, config)


for _kind in KINDS:
    register_loader(_kind, load_learned)
