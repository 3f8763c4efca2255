"""Morphology records: what is physically installed on the robot, and the embodiment it gives.

``eat-deploy calibrate morphology`` asks which parts are fitted (from the parts catalogue,
``calibration/data/parts_catalogue.json``, via :mod:`calibration.parts`) and the measured
lengths, and writes a JSON record that ``eat-deploy run --morphology`` and ``evolve --morphology``
read (they use the key ``embodiment``)::

    {"format": "eat-deploy morphology record", "version": 1,
     "embodiment": [T, F, H],                       # metres, paper scale (sim_twin.embodiment)
     "parts": {"torso_spacers": ["S10", "S10"], "front_tube": "T20", "hind_tube": "T20"},
     "measured": {"hip_to_hip_m": 0.40, "front_tibia_m": 0.2003, "hind_tibia_m": 0.1998},
     "nominal": {"torso": 0.29, "front_tibia": 0.20, "hind_tibia": 0.20},
     "sources": {"torso": "measured hip-to-hip" | "spacer stack", ...},
     "date": ISO-8601, "operator": NAME, "notes": TEXT, "catalogue": PATH | null}

Rules: the torso value comes from the measured hip-to-hip distance through the torso mapping
(``sim_twin/data/torso_mapping.json``) when it was measured, else from the spacer stack
(``torso_without_spacers`` + the stack's thickness); a tibia value is the measured tube length
(knee axis to foot-sphere centre; default: the catalogue's ``measured_m``) plus the catalogue's
``tibia_mapping.offset_m``; a measured tube more than 10 mm off its nominal is refused, more than
5 mm off its listed ``measured_m`` reported (:func:`calibration.parts.check_measured`, the limits the
evolution wizard applies too).  Without a catalogue every length is entered directly.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from calibration import WORK_DIR, read_json
from calibration.parts import WARN_MEASURED_DEVIATION, check_measured
from sim_twin.embodiment import Embodiment, EmbodimentError, load_torso_mapping

FORMAT = "eat-deploy morphology record"
VERSION = 1
#: where records go by default, below the working directory (never the package)
DEFAULT_DIR = WORK_DIR / "morphology"
#: a measurement this far from what the installed parts give is reported [m] (one limit: calibration.parts)
WARN_DEVIATION_M = WARN_MEASURED_DEVIATION


def load_catalogue_or_none(path: str | Path | None = None):
    """The parts catalogue, or None when calibration.parts or the file is not there."""
    try:
        from calibration.parts import load_catalogue
    except ImportError:
        return None
    if path is None:
        from calibration.parts import DEFAULT_CATALOGUE

        if not Path(DEFAULT_CATALOGUE).exists():
            return None
    return load_catalogue(path)


def build_record(*, catalogue=None, spacers: list[str] | None = None, front_tube: str | None = None,
                 hind_tube: str | None = None, hip_to_hip_m: float | None = None, torso: float | None = None,
                 front_tibia_m: float | None = None, hind_tibia_m: float | None = None, operator: str = "",
                 notes: str = "") -> dict:
    """A validated morphology record (raises ValueError with a clear message when unusable)."""
    from sim_twin.embodiment import Embodiment

    warnings: list[str] = []
    parts: dict = {}
    measured: dict = {}
    nominal: dict = {}
    sources: dict = {}
    mapping = load_torso_mapping()
    # torso
    stack_torso = None
    if catalogue is not None and spacers is not None:
        opt = catalogue.stack(list(spacers))
        parts["torso_spacers"] = list(opt.spacers)
        stack_torso = opt.torso
        nominal["torso"] = stack_torso
    if hip_to_hip_m is not None:
        measured["hip_to_hip_m"] = float(hip_to_hip_m)
        torso_value = round(mapping.torso(float(hip_to_hip_m)), 6)
        sources["torso"] = "measured hip-to-hip"
        if stack_torso is not None and abs(torso_value - stack_torso) > WARN_DEVIATION_M:
            warnings.append(f"measured hip-to-hip {hip_to_hip_m:.4f} m gives torso {torso_value:.4f}, the spacer "
                            f"stack {'+'.join(parts['torso_spacers']) or 'none'} should give {stack_torso:.4f}")
    elif torso is not None:
        torso_value = float(torso)
        sources["torso"] = "entered torso value"
    elif stack_torso is not None:
        torso_value = stack_torso
        sources["torso"] = "spacer stack"
    else:
        raise ValueError("the torso is unknown: give the spacer stack or the measured hip-to-hip distance")
    # tibias
    values = {}
    for side, tube_id, length in (("front", front_tube, front_tibia_m), ("hind", hind_tube, hind_tibia_m)):
        offset = catalogue.tibia_value(0.0) if catalogue is not None else 0.0
        if catalogue is not None and tube_id is not None:
            tube = catalogue.tube(tube_id)
            parts[f"{side}_tube"] = tube.id
            nominal[f"{side}_tibia"] = catalogue.tibia_value(tube.nominal_m)
            if length is None:
                length = tube.measured_m
                sources[f"{side}_tibia"] = "catalogue measured_m"
            else:
                sources[f"{side}_tibia"] = "measured"
                warning = check_measured(tube, length, side)  # more than 10 mm off its nominal: refused
                if warning:
                    warnings.append(warning)
        elif length is None:
            raise ValueError(f"the {side} tibia is unknown: give the tube id or the measured length")
        else:
            sources[f"{side}_tibia"] = "measured"
        measured[f"{side}_tibia_m"] = float(length)
        values[side] = round(float(length) + offset, 6)
    e = Embodiment(torso_value, values["front"], values["hind"])  # validates ranges and leg clearance
    return {
        "format": FORMAT,
        "version": VERSION,
        "embodiment": e.to_list(),
        "parts": parts,
        "measured": measured,
        "nominal": nominal,
        "sources": sources,
        "warnings": warnings,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "operator": operator,
        "notes": notes,
        "catalogue": getattr(catalogue, "source", None) if catalogue is not None else None,
    }


def default_path() -> Path:
    return DEFAULT_DIR / f"morphology-{time.strftime('%Y%m%d-%H%M%S')}.json"


def write_record(record: dict, path: str | Path | None = None) -> Path:
    path = Path(path) if path is not None else default_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2) + "\n")
    return path


class MorphologyError(ValueError):
    """A morphology record that cannot be used."""


def read_record(path: str | Path) -> tuple[Embodiment, dict]:
    """(embodiment, the whole record) from a JSON morphology record (``run/evolve --morphology``).

    Only ``"embodiment": [T, F, H]`` (metres, paper scale) is required; the other keys (parts,
    measured lengths, date, operator) are kept as metadata.
    """
    path = Path(path)
    record = read_json(path, "morphology record", MorphologyError)
    if not isinstance(record, dict) or "embodiment" not in record:
        raise MorphologyError(f'{path}: a morphology record needs an "embodiment": [T, F, H] key (metres)')
    values = record["embodiment"]
    if not isinstance(values, list | tuple) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in values
    ):
        raise MorphologyError(f'{path}: "embodiment" must be a list of 3 numbers in metres, got {values!r}')
    try:
        return Embodiment.from_sequence(values), record
    except EmbodimentError as exc:
        raise MorphologyError(f"{path}: {exc}") from None
