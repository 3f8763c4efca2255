"""Hardware data and procedures: how the embodiment maps onto the physical robot.

The data files live in ``calibration/data``.  This package holds the *physical* side of
the embodiment (spacers, tubes, offsets, twin identification).  It builds on sim_twin (the
torso mapping lives with the embodiment, :mod:`sim_twin.embodiment`) and never imports
eat_deploy.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

#: the bundled, read-only defaults (installed with the package; nothing writes here)
DATA_DIR = Path(str(resources.files("calibration") / "data"))
#: where ``eat-deploy calibrate`` writes, relative to the working directory, and where a calibration is
#: looked for before DATA_DIR (the rule of eat_deploy.paths: ./runs/<command>/)
WORK_DIR = Path("runs") / "calibrate"


def find_calibration(name: str) -> Path | None:
    """The calibration file ``name`` to read: the user's (``./runs/calibrate/NAME``), else the bundled
    one (``calibration/data/NAME``), else None."""
    for path in (WORK_DIR / name, DATA_DIR / name):
        if path.is_file():
            return path
    return None


def read_json(path: Path, what: str, error: type[ValueError]) -> object:
    """Parsed JSON of a calibration file; an unreadable or malformed file raises ``error`` with one
    line naming the file (the CLI shows it without a traceback)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise error(f"{path} is not UTF-8 text (byte offset {exc.start}); expected {what}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except RecursionError:
        raise error(f"{path}: the {what} is nested too deeply") from None
