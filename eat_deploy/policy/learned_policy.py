"""What the learned kinds' policies share (``eat``, ``transformer``, ``eabc``), under either backend.

:class:`LearnedPolicy` keeps e per robot (clamped to the trained range unless the checkpoint says ``raw``)
and checks the observations; the ONNX policies (:mod:`eat_deploy.policy.onnx_policy`) and the torch ones
(:mod:`eat_deploy.policy.sequence`) build on it, and :mod:`eat_deploy.policy.learned` loads either.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eat_deploy.policy.base import PolicyError
from eat_deploy.policy.checkpoint import embodiment_input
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


__all__ = ["LearnedPolicy"]
