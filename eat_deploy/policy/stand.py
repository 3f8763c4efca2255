"""The ``stand`` policy: action zero, i.e. hold the default pose (``--policy stand``).

A policy like the others: ``load_policy("stand")`` reads the bundled ``policies/stand/config.json``
(``kind: stand``, no weights) and this module's loader builds it.  Bring-up (stand the robot up
and hold it), the control-loop benchmark and the controller tests use it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eat_deploy.policy.base import register_loader
from sim_twin.embodiment import Embodiment
from sim_twin.policy_io import ACT_DIM, layout_metadata

KIND = "stand"


class StandPolicy:
    """Zero action for every robot, whatever it observes; ignores the embodiment."""

    name = "stand"

    def __init__(self, config: dict | None = None) -> None:
        self.config = config or {"kind": KIND, "obs": layout_metadata()}

    def reset(self, embodiments: list[Embodiment]) -> None:
        """Stateless: nothing to reset."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((np.shape(obs)[0], ACT_DIM), dtype=np.float32)

    def embodiment_range(self) -> None:
        return None


def load_stand(path: Path, config: dict, backend: str = "onnx") -> StandPolicy:
    """Loader registered for ``kind: stand`` (any backend: there is nothing to run)."""
    return StandPolicy(config)


register_loader(KIND, load_stand)
