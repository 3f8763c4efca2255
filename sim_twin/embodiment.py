"""The embodiment e = (torso, front tibia, hind tibia): a named, validated type.

Units are metres on the EAT paper's scale:

* ``torso``: the paper's torso length.  The stock Mini Cheetah is 0.30.  It maps to the
  hip-to-hip distance (abad pivot to abad pivot, stock 0.38 m) through the torso mapping
  (:class:`TorsoMapping`, data ``sim_twin/data/torso_mapping.json``), because that is the
  physical meaning the torso spacers change.
* ``front_tibia`` / ``hind_tibia``: knee axis to foot-sphere centre of the front (FR, FL)
  and hind (HR, HL) shanks.  The stock shank is 0.195 m.

The field order (torso, front_tibia, hind_tibia) is :data:`FIELDS` (``Embodiment.FIELDS``), and
the one range test is :class:`EmbodimentBox`: everything else reads them.

See docs/embodiment.md for the full definition and the validity rules.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from typing import ClassVar

import numpy as np

from sim_twin import robot
from sim_twin.text import shown

#: THE field order of an embodiment: the policy's e vector, datasets, checkpoints, configs.
FIELDS = ("torso", "front_tibia", "hind_tibia")
#: physically meaningful ranges [m]; outside them the model is refused.
TORSO_RANGE = (0.15, 0.45)
TIBIA_RANGE = (0.10, 0.35)
#: slack of a range test [m]: a range stored as float32 (a checkpoint's) still holds its own ends
RANGE_TOL = 1e-6
TORSO_MAPPING_FILE = Path(str(resources.files("sim_twin") / "data" / "torso_mapping.json"))
#: minimum clearance between front- and hind-leg segments in the worst gait pose [m].
MIN_LEG_CLEARANCE = 0.04
#: hip swing from the default pose used for the clearance check [rad].
GAIT_SWING = 0.3


class EmbodimentError(ValueError):
    """An embodiment that cannot be built or simulated."""


@dataclass(frozen=True)
class TorsoMapping:
    """Linear map from the paper-scale torso value to the hip-to-hip distance [m].

    A property of the hardware (how much length the torso spacers add), kept as data
    (``sim_twin/data/torso_mapping.json``) so that a lab that measures otherwise edits a file.
    """

    torso_reference_m: float
    hip_to_hip_at_reference_m: float
    hip_to_hip_per_torso: float

    def hip_to_hip(self, torso: float) -> float:
        return self.hip_to_hip_at_reference_m + self.hip_to_hip_per_torso * (torso - self.torso_reference_m)

    def torso(self, hip_to_hip: float) -> float:
        return self.torso_reference_m + (hip_to_hip - self.hip_to_hip_at_reference_m) / self.hip_to_hip_per_torso


@cache
def load_torso_mapping(path: Path | None = None) -> TorsoMapping:
    """Read ``torso_mapping.json`` (or another file of the same schema)."""
    raw = json.loads((path or TORSO_MAPPING_FILE).read_text())
    return TorsoMapping(
        torso_reference_m=float(raw["torso_reference_m"]),
        hip_to_hip_at_reference_m=float(raw["hip_to_hip_at_reference_m"]),
        hip_to_hip_per_torso=float(raw["hip_to_hip_per_torso"]),
    )


@dataclass(frozen=True)
class EmbodimentBox:
    """A box of shapes: one [low, high] per field, in :data:`FIELDS` order [m].

    THE range test of the project: the physical range, a policy's training range, the shapes a
    run may default to.
    """

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    @classmethod
    def of(cls, low: Sequence[float], high: Sequence[float]) -> EmbodimentBox:
        """A box from two length-3 sequences (e.g. a policy's ``embodiment_range()``)."""
        lo, hi = (tuple(float(v) for v in np.asarray(x, dtype=np.float64).reshape(len(FIELDS))) for x in (low, high))
        return cls(lo, hi)

    def outside(self, e, tol: float = RANGE_TOL) -> list[tuple[str, float, float, float]]:
        """(field, value, low, high) of every field of ``e`` outside the box; empty when inside."""
        return [
            (name, v, lo, hi)
            for name, lo, hi in zip(FIELDS, self.low, self.high, strict=True)
            if not lo - tol <= (v := float(getattr(e, name))) <= hi + tol
        ]

    def contains(self, e, tol: float = RANGE_TOL) -> bool:
        return not self.outside(e, tol)

    def clip(self, values: np.ndarray) -> np.ndarray:
        """``values`` (..., 3) clipped into the box (a policy presents an outside shape as the nearest inside)."""
        return np.clip(values, np.asarray(self.low, dtype=values.dtype), np.asarray(self.high, dtype=values.dtype))

    def centre(self) -> tuple[float, float, float]:
        return tuple((lo + hi) / 2 for lo, hi in zip(self.low, self.high, strict=True))


#: the physical range; outside it the model is refused.
PHYSICAL = EmbodimentBox((TORSO_RANGE[0], TIBIA_RANGE[0], TIBIA_RANGE[0]),
                         (TORSO_RANGE[1], TIBIA_RANGE[1], TIBIA_RANGE[1]))


@dataclass(frozen=True, order=True)
class Embodiment:
    """Mini Cheetah body shape, paper scale, metres (see module docstring)."""

    #: the field order (:data:`FIELDS`)
    FIELDS: ClassVar[tuple[str, str, str]] = FIELDS

    torso: float
    front_tibia: float
    hind_tibia: float

    def __post_init__(self) -> None:
        for name in FIELDS:
            value = getattr(self, name)
            if not np.isfinite(value):
                raise EmbodimentError(f"{name} must be a finite length in metres, got {value!r}")
        outside = PHYSICAL.outside(self, tol=0.0)
        if outside:
            name, value, lo, hi = outside[0]
            raise EmbodimentError(f"{name} = {shown(value)} m is outside the physical range [{lo:.2f}, {hi:.2f}] m")
        clearance = leg_clearance(self)
        if clearance < MIN_LEG_CLEARANCE:
            raise EmbodimentError(
                f"front and hind legs would collide for {self}: clearance {clearance:.3f} m "
                f"< {MIN_LEG_CLEARANCE:.3f} m (lengthen the torso or shorten the tibias)"
            )

    # --- construction -----------------------------------------------------------------
    @classmethod
    def parse(cls, text: str) -> Embodiment:
        """Parse ``"T,F,H"`` (metres), e.g. ``"0.30,0.195,0.195"``."""
        parts = [p.strip() for p in str(text).split(",")]
        if len(parts) != 3:
            raise EmbodimentError(f"embodiment must be 'TORSO,FRONT_TIBIA,HIND_TIBIA' in metres, got {text!r}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise EmbodimentError(f"embodiment values must be numbers in metres, got {text!r}") from None
        return cls(*values)

    @classmethod
    def from_sequence(cls, values: Sequence[float]) -> Embodiment:
        if len(values) != 3:
            raise EmbodimentError(f"embodiment needs 3 values (torso, front tibia, hind tibia), got {values!r}")
        return cls(*(float(v) for v in values))

    # --- views --------------------------------------------------------------------------
    def values(self) -> tuple[float, float, float]:
        """The values in :data:`FIELDS` order."""
        return tuple(getattr(self, name) for name in FIELDS)

    def as_array(self) -> np.ndarray:
        """The values in :data:`FIELDS` order as float32, the policy's e vector."""
        return np.array(self.values(), dtype=np.float32)

    def to_list(self) -> list[float]:
        return [round(v, 6) for v in self.values()]

    def within(self, low: Sequence[float], high: Sequence[float], tol: float = RANGE_TOL) -> bool:
        """Inside the box [low, high] (per field, :class:`EmbodimentBox`)."""
        return EmbodimentBox.of(low, high).contains(self, tol)

    @property
    def hip_to_hip(self) -> float:
        """Front-to-hind abad pivot distance [m], through the torso mapping."""
        return load_torso_mapping().hip_to_hip(self.torso)

    @property
    def shanks(self) -> np.ndarray:
        """Per-leg shank length in leg order FR, FL, HR, HL [m]."""
        f, h = self.front_tibia, self.hind_tibia
        return np.array([f, f, h, h])

    def hip_positions(self) -> np.ndarray:
        """(4, 3) abad pivot positions in the trunk frame [m]."""
        half = self.hip_to_hip / 2
        return np.stack([robot.FRONT_SIGN * half, robot.SIDE_SIGN * robot.HIP_Y, np.zeros(4)], axis=1)

    def __str__(self) -> str:
        return ",".join(f"{v:g}" for v in self.values())


def leg_clearance(e: Embodiment) -> float:
    """Smallest distance between front and hind leg segments in a side view [m].

    Checked in the worst sagittal gait pose: front hip swung 0.3 rad back, hind hip 0.3 rad
    forward, knees at the default bend.  Legs of one side share the sagittal plane, so a
    crossing here is a collision on the robot.
    """
    half = load_torso_mapping().hip_to_hip(e.torso) / 2
    knee = robot.DEFAULT_POSE[2]

    def segments(x0: float, hip: float, shank: float) -> list[tuple[np.ndarray, np.ndarray]]:
        hip_pt = np.array([x0, 0.0])
        knee_pt = hip_pt + robot.THIGH_LINK * np.array([np.sin(hip), -np.cos(hip)])
        foot_pt = knee_pt + shank * np.array([np.sin(hip + knee), -np.cos(hip + knee)])
        return [(hip_pt, knee_pt), (knee_pt, foot_pt)]

    front = segments(half, robot.DEFAULT_POSE[1] - GAIT_SWING, e.front_tibia)
    hind = segments(-half, robot.DEFAULT_POSE[1] + GAIT_SWING, e.hind_tibia)
    return min(_segment_distance(*a, *b) for a in front for b in hind)


def _segment_distance(p0, p1, q0, q1) -> float:
    """Minimum distance between 2-D segments p0-p1 and q0-q1 (sampled, exact enough for a check)."""
    t = np.linspace(0.0, 1.0, 41)[:, None]
    a = p0 + t * (p1 - p0)
    b = q0 + t * (q1 - q0)
    return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)))


STOCK = Embodiment(0.30, robot.STOCK_SHANK, robot.STOCK_SHANK)
#: the paper's "original Mini Cheetah shape" on its own grid.
PAPER_STOCK = Embodiment(0.30, 0.20, 0.20)


def _product(torsos: Iterable[float], tibias: Iterable[float]) -> list[Embodiment]:
    tibias = list(tibias)
    return [Embodiment(t, f, h) for t, f, h in itertools.product(torsos, tibias, tibias)]


#: held-out shapes for choosing checkpoints, on neither paper grid: torso between the training rows x
#: four tibia pairs (both short, short front, short hind, between the training columns)
_VAL_TIBIAS = ((0.175, 0.175), (0.16, 0.24), (0.28, 0.16), (0.225, 0.275))

#: named grids: the paper's, and ``val16`` (checkpoint selection, never for reported scores)
GRIDS = {
    "paper27": lambda: _product((0.2, 0.3, 0.4), (0.2, 0.25, 0.3)),
    "paper80": lambda: _product((0.2, 0.25, 0.3, 0.35, 0.4), (0.15, 0.2, 0.25, 0.3)),
    "ld8": lambda: _product((0.2, 0.4), (0.2, 0.3)),
    "val16": lambda: [Embodiment(t, f, h) for t in (0.225, 0.275, 0.325, 0.375) for f, h in _VAL_TIBIAS],
}


def parse_grid(spec: str) -> list[Embodiment]:
    """A named grid (``paper27``, ``paper80``, ``ld8``, ``val16``) or shapes ``"T,F,H;T,F,H"``."""
    if spec in GRIDS:
        return GRIDS[spec]()
    shapes = [s for s in spec.replace(" ", "").split(";") if s]
    if not shapes:
        raise EmbodimentError(f"grid must be one of {sorted(GRIDS)} or 'T,F,H;T,F,H', got {spec!r}")
    return [Embodiment.parse(s) for s in shapes]
