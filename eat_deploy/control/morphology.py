"""``--morphology FILE`` for the controller: the record format lives in :mod:`calibration.morphology`;
here its errors become user errors (one clear line, no traceback)."""

from __future__ import annotations

from pathlib import Path

from calibration.morphology import MorphologyError, read_record
from eat_deploy.errors import UserError
from sim_twin.embodiment import Embodiment


def load_morphology(path: str | Path) -> tuple[Embodiment, dict]:
    """(embodiment, the whole record); UserError when the record is unusable."""
    try:
        return read_record(path)
    except MorphologyError as exc:
        raise UserError(str(exc)) from None
