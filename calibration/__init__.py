"""Hardware data and procedures: how the embodiment maps onto the physical robot.

The data files live in ``calibration/data``.  This package holds the *physical* side of
the embodiment (spacers, tubes, offsets, twin identification); the simulation side only
reads the mappings through :func:`load_torso_mapping`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

DATA_DIR = Path(str(resources.files("calibration") / "data"))


@dataclass(frozen=True)
class TorsoMapping:
    """Linear map from the paper-scale torso value to the hip-to-hip distance [m]."""

    torso_reference_m: float
    hip_to_hip_at_reference_m: float
    hip_to_hip_per_torso: float

    def hip_to_hip(self, torso: float) -> float:
        return self.hip_to_hip_at_reference_m + self.hip_to_hip_per_torso * (torso - self.torso_reference_m)

    def torso(self, hip_to_hip: float) -> float:
        return self.torso_reference_m + (hip_to_hip - self.hip_to_hip_at_reference_m) / self.hip_to_hip_per_torso


def read_json(path: Path, what: str, error: type[ValueError]) -> object:
    """Parsed JSON of a calibration file; an unreadable or malformed file raises ``error`` with one
    line naming the file (the CLI shows it without a traceback)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None


@cache
def load_torso_mapping(path: Path | None = None) -> TorsoMapping:
    """Read ``torso_mapping.json`` (or another file of the same schema)."""
    raw = json.loads((path or DATA_DIR / "torso_mapping.json").read_text())
    return TorsoMapping(
        torso_reference_m=float(raw["torso_reference_m"]),
        hip_to_hip_at_reference_m=float(raw["hip_to_hip_at_reference_m"]),
        hip_to_hip_per_torso=float(raw["hip_to_hip_per_torso"]),
    )
