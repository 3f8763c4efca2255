"""The minimal reader of a morphology record (``--morphology FILE``).

A morphology record is a JSON object describing one physical build of the robot.  The
controller needs one key from it::

    {"embodiment": [0.30, 0.20, 0.20], ...}

``embodiment`` is (torso, front tibia, hind tibia) in metres on the paper's scale
(:class:`sim_twin.embodiment.Embodiment`); every other key is kept as metadata and ignored
here (records written under ``calibration/`` carry parts, offsets and dates).
"""

from __future__ import annotations

import json
from pathlib import Path

from eat_deploy.errors import UserError
from sim_twin.embodiment import Embodiment, EmbodimentError


def load_morphology(path: str | Path) -> tuple[Embodiment, dict]:
    """(embodiment, the whole record) from a JSON morphology record; UserError when unusable."""
    path = Path(path)
    try:
        record = json.loads(path.read_text())
    except OSError as exc:
        raise UserError(f"cannot read morphology record {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(record, dict) or "embodiment" not in record:
        raise UserError(f'{path}: a morphology record needs an "embodiment": [T, F, H] key (metres)')
    values = record["embodiment"]
    if not isinstance(values, list | tuple) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in values
    ):
        raise UserError(f'{path}: "embodiment" must be a list of 3 numbers in metres, got {values!r}')
    try:
        return Embodiment.from_sequence(values), record
    except EmbodimentError as exc:
        raise UserError(f"{path}: {exc}") from None
