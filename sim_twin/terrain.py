"""Terrain presets: flat ground, or a step down ahead of the robot."""

from __future__ import annotations

from dataclasses import dataclass

TERRAIN_KINDS = ("flat", "step")


@dataclass(frozen=True)
class Terrain:
    """Ground the robot stands on.

    ``step``: the robot starts at x = 0 on a platform whose edge is ``step_distance`` ahead
    (+x); beyond the edge the ground is ``step_height`` lower.  ``friction`` is the sliding
    friction of the ground, which is what MuJoCo uses at the feet (the ground geom has
    priority).
    """

    kind: str = "flat"
    step_height: float = 0.10
    step_distance: float = 0.5
    friction: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in TERRAIN_KINDS:
            raise ValueError(f"terrain must be one of {TERRAIN_KINDS}, got {self.kind!r}")
        if not 0.0 <= self.step_height <= 0.5:
            raise ValueError(f"step height must be in [0, 0.5] m, got {self.step_height}")
        if not 0.0 < self.step_distance <= 20.0:
            raise ValueError(f"step distance must be in (0, 20] m, got {self.step_distance}")
        if not 0.0 < self.friction <= 5.0:
            raise ValueError(f"friction must be in (0, 5], got {self.friction}")

    @property
    def ground_z_start(self) -> float:
        """Height of the ground under the start position."""
        return 0.0


FLAT = Terrain()
