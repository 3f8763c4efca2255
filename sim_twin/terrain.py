"""Terrain presets: flat ground, a step down ahead of the robot, rough ground, or a sill across the path.

``rough`` and ``sill`` are flat ground with relief on it; their geometry is :func:`add_relief` (the one
place it is built), which :func:`sim_twin.model.build_spec` adds after the floor.  Every ground geom has
the contact settings of :func:`ground_contact`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TERRAIN_KINDS = ("flat", "step", "rough", "sill")
#: kinds that are flat ground plus relief geoms (:func:`add_relief`)
RELIEF_KINDS = ("rough", "sill")
#: the rough patch: square tiles of this side [m], from this far ahead of the start to this far, this wide
ROUGH_TILE = 0.2
ROUGH_START = 0.4
ROUGH_END = 12.0
ROUGH_HALF_WIDTH = 1.0
#: the sill's depth along the path [m] and its half width
SILL_DEPTH = 0.05
SILL_HALF_WIDTH = 2.0


@dataclass(frozen=True)
class Terrain:
    """Ground the robot stands on.

    ``step``: the robot starts at x = 0 on a platform whose edge is ``step_distance`` ahead
    (+x); beyond the edge the ground is ``step_height`` lower.  ``friction`` is the sliding
    friction of the ground, which is what MuJoCo uses at the feet (the ground geom has
    priority).

    ``rough``: flat ground with a patch of ``ROUGH_TILE`` square tiles from ``ROUGH_START`` to
    ``ROUGH_END`` ahead of the start, each raised by U(0, ``rough_height``) (drawn from ``seed``).
    ``sill``: flat ground with a bar ``sill_height`` high and ``SILL_DEPTH`` deep across the path,
    its near face ``sill_distance`` ahead of the start (a door sill).
    """

    kind: str = "flat"
    step_height: float = 0.10
    step_distance: float = 0.5
    friction: float = 1.0
    rough_height: float = 0.02
    sill_height: float = 0.04
    sill_distance: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        check_kind(self.kind)
        if not 0.0 <= self.step_height <= 0.5:
            raise ValueError(f"step height must be in [0, 0.5] m, got {self.step_height}")
        if not 0.0 < self.step_distance <= 20.0:
            raise ValueError(f"step distance must be in (0, 20] m, got {self.step_distance}")
        if not 0.0 < self.friction <= 5.0:
            raise ValueError(f"friction must be in (0, 5], got {self.friction}")
        if not 0.0 <= self.rough_height <= 0.2:
            raise ValueError(f"rough height must be in [0, 0.2] m, got {self.rough_height}")
        if not 0.0 <= self.sill_height <= 0.3:
            raise ValueError(f"sill height must be in [0, 0.3] m, got {self.sill_height}")
        if not 0.3 <= self.sill_distance <= 20.0:
            raise ValueError(f"sill distance must be in [0.3, 20] m (clear of the feet at the start), "
                             f"got {self.sill_distance}")

    @property
    def ground_z_start(self) -> float:
        """Height of the ground under the start position."""
        return 0.0


    def ground(self) -> Terrain:
        """This terrain without its relief (flat ground for ``rough`` and ``sill``): the model built on it plus
        :func:`add_relief` is the model of this terrain."""
        return Terrain("flat", friction=self.friction) if self.kind in RELIEF_KINDS else self

    def relief_boxes(self) -> list[tuple[str, list[float], list[float]]]:
        """(name, centre, half sizes) of each relief box, world frame [m]; none for flat and step."""
        if self.kind == "sill" and self.sill_height > 0:
            h = self.sill_height
            centre = [self.sill_distance + SILL_DEPTH / 2, 0.0, h / 2]
            return [("sill", centre, [SILL_DEPTH / 2, SILL_HALF_WIDTH, h / 2])]
        if self.kind != "rough" or self.rough_height <= 0:
            return []
        rng = np.random.default_rng(self.seed)
        nx = int(round((ROUGH_END - ROUGH_START) / ROUGH_TILE))
        ny = int(round(2 * ROUGH_HALF_WIDTH / ROUGH_TILE))
        heights = rng.uniform(0.0, self.rough_height, (nx, ny))
        half = ROUGH_TILE / 2
        boxes = []
        for i in range(nx):
            for j in range(ny):
                h = float(heights[i, j])
                if h < 1e-4:
                    continue
                x = ROUGH_START + (i + 0.5) * ROUGH_TILE
                y = -ROUGH_HALF_WIDTH + (j + 0.5) * ROUGH_TILE
                boxes.append((f"rough_{i}_{j}", [x, y, h / 2], [half, half, h / 2]))
        return boxes


def check_kind(kind: str) -> str:
    """``kind`` if it is one of :data:`TERRAIN_KINDS`, else a ValueError that lists them."""
    if kind not in TERRAIN_KINDS:
        raise ValueError(f"terrain must be one of {', '.join(TERRAIN_KINDS)}, got {kind!r}")
    return kind


def ground_contact(friction: float) -> dict:
    """The contact settings of every ground geom (floor, platform, relief): it touches the robot's feet and
    trunk but not itself, and its priority makes the contact take the ground's ``friction`` (sliding,
    torsional, rolling)."""
    return dict(contype=1, conaffinity=0, priority=1, friction=[friction, 0.005, 0.0001])


def add_relief(spec, terrain: Terrain) -> list[str]:
    """Add the relief of ``terrain`` (static boxes with :func:`ground_contact`) to an MjSpec; the names of the
    geoms added (they count as ground).  None for flat and step."""
    import mujoco

    ground = ground_contact(terrain.friction)
    names = []
    for name, pos, size in terrain.relief_boxes():
        spec.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size,
                                rgba=[0.6, 0.55, 0.5, 1], **ground)
        names.append(name)
    return names


FLAT = Terrain()
