"""The parts catalogue: which tibia tubes and torso spacers an operator can fit.

``calibration/data/parts_catalogue.json`` (format in docs/evolution.md) lists the tibia tubes
(id, nominal and measured length, how many exist), the torso spacers (id, thickness, how many
exist), how spacers stack (torso = ``torso_without_spacers`` + the stack's total thickness,
at most ``max_pieces`` pieces) and how a tube maps to the embodiment's tibia value
(tube length + ``offset_m``).  ``search_ranges`` restricts what the evolution searches.

:func:`load_catalogue` validates everything and raises :class:`CatalogueError` (a
``ValueError``) with the file and the JSON path of the first problem, e.g.
``parts_catalogue.json: tibia_tubes[3].measured_m: must be a positive number in metres, got "0.2"``.
"""

from __future__ import annotations

import itertools
import json
import re
from dataclasses import dataclass
from pathlib import Path

from calibration import DATA_DIR, read_json
from sim_twin.embodiment import FIELDS

DEFAULT_CATALOGUE = DATA_DIR / "parts_catalogue.json"
FORMAT = "eat-deploy parts catalogue"
VERSION = 1
#: a measured length further than this from nominal is almost certainly a typo (or another part): refused [m]
MAX_MEASURED_DEVIATION = 0.01
#: a measured length further than this from the catalogue's ``measured_m`` is reported [m]
WARN_MEASURED_DEVIATION = 0.005
#: lengths are compared at this resolution [m] (0.1 mm)
RESOLUTION = 1e-4
SEARCH_KEYS = FIELDS
_TOP_KEYS = {"format", "version", "description", "tibia_tubes", "torso_spacers", "spacer_stacking",
             "tibia_mapping", "search_ranges"}


class CatalogueError(ValueError):
    """A parts catalogue that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Tube:
    """A tibia tube type; ``count`` physical tubes of it exist (two are fitted per leg pair)."""

    id: str
    nominal_m: float
    measured_m: float
    count: int


@dataclass(frozen=True)
class Spacer:
    """A torso spacer type (3D printed); ``count`` pieces exist."""

    id: str
    thickness_m: float
    count: int


@dataclass(frozen=True)
class TorsoOption:
    """One buildable torso setting: the spacer stack and the torso value it gives."""

    spacers: tuple[str, ...]
    thickness_m: float
    torso: float

    @property
    def label(self) -> str:
        return "+".join(self.spacers) if self.spacers else "none"


@dataclass(frozen=True)
class Catalogue:
    tubes: tuple[Tube, ...]
    spacers: tuple[Spacer, ...]
    torso_without_spacers: float
    max_pieces: int
    tibia_offset_m: float
    search_ranges: dict[str, tuple[float, float]]
    source: str = "<memory>"

    # --- lookups ----------------------------------------------------------------------------
    def tube(self, tube_id: str) -> Tube:
        for t in self.tubes:
            if t.id.lower() == str(tube_id).strip().lower():
                return t
        raise CatalogueError(f"no tibia tube {tube_id!r} in the catalogue (have {', '.join(t.id for t in self.tubes)})")

    def spacer(self, spacer_id: str) -> Spacer:
        for s in self.spacers:
            if s.id.lower() == str(spacer_id).strip().lower():
                return s
        raise CatalogueError(f"no torso spacer {spacer_id!r} in the catalogue "
                             f"(have {', '.join(s.id for s in self.spacers)})")

    def tibia_value(self, tube_length_m: float) -> float:
        """Embodiment tibia [m] of a tube of this length."""
        return round(tube_length_m + self.tibia_offset_m, 6)

    def torso_value(self, stack_thickness_m: float) -> float:
        return round(self.torso_without_spacers + stack_thickness_m, 6)

    def stack(self, spacer_ids: list[str] | tuple[str, ...]) -> TorsoOption:
        """The torso option of an explicit stack (validated against counts and max_pieces)."""
        ids = [self.spacer(s).id for s in spacer_ids]
        if len(ids) > self.max_pieces:
            raise CatalogueError(f"a stack of {len(ids)} spacers is more than max_pieces = {self.max_pieces}")
        for s in self.spacers:
            if ids.count(s.id) > s.count:
                raise CatalogueError(f"the stack uses {ids.count(s.id)} x {s.id} but only {s.count} exist")
        ids = sorted(ids, key=lambda i: (-self.spacer(i).thickness_m, i))
        thickness = round(sum(self.spacer(i).thickness_m for i in ids), 6)
        return TorsoOption(tuple(ids), thickness, self.torso_value(thickness))

    def torso_options(self) -> list[TorsoOption]:
        """Every distinct buildable torso value, each with its stack of fewest pieces."""
        best: dict[int, TorsoOption] = {}
        ranges = [range(s.count + 1) for s in self.spacers]
        for counts in itertools.product(*ranges):
            if sum(counts) > self.max_pieces:
                continue
            ids = [s.id for s, c in zip(self.spacers, counts, strict=True) for _ in range(c)]
            opt = self.stack(ids)
            key = round(opt.thickness_m / RESOLUTION)
            old = best.get(key)
            if old is None or (len(opt.spacers), opt.spacers) < (len(old.spacers), old.spacers):
                best[key] = opt
        return [best[k] for k in sorted(best)]

    def in_range(self, key: str, value: float) -> bool:
        lo, hi = self.search_ranges[key]
        return lo - RESOLUTION / 2 <= value <= hi + RESOLUTION / 2


# --- what the operator types (evolve's wizard and calibrate morphology: one syntax, one set of limits) ---
def parse_spacers(text: str) -> list[str]:
    """Spacer ids as the build sheet writes them (``S40+S10``), or ``S40 S10``, ``S40,S10``; ``none``/empty: []."""
    raw = str(text).strip()
    if raw.lower() in ("", "none", "-", "0"):
        return []
    return [p for p in re.split(r"[+,\s]+", raw) if p]


def check_measured(tube: Tube, length_m: float, side: str = "") -> str | None:
    """Refuse a measured tube length more than 10 mm from its nominal (:class:`CatalogueError`); a warning
    (else None) when it is more than 5 mm from the catalogue's ``measured_m``."""
    where = f"{side} tube {tube.id}" if side else f"tube {tube.id}"
    v = float(length_m)
    if not v == v or abs(v - tube.nominal_m) > MAX_MEASURED_DEVIATION:
        raise CatalogueError(f"{where}: {v:g} m is more than {MAX_MEASURED_DEVIATION * 1000:.0f} mm from its nominal "
                             f"{tube.nominal_m:.3f} m: wrong tube, or not metres?")
    if abs(v - tube.measured_m) > WARN_MEASURED_DEVIATION:
        return f"{where}: measured {v:.4f} m, the catalogue lists {tube.measured_m:.4f} m"
    return None


# --- loading and validation --------------------------------------------------------------------
def load_catalogue(path: str | Path | None = None) -> Catalogue:
    """Read and validate a parts catalogue (default ``calibration/data/parts_catalogue.json``)."""
    path = Path(path) if path is not None else DEFAULT_CATALOGUE
    return parse_catalogue(read_json(path, "parts catalogue", CatalogueError), source=str(path))


def parse_catalogue(raw: object, source: str = "<memory>") -> Catalogue:
    """Validate a catalogue already parsed from JSON; see :func:`load_catalogue`."""
    name = Path(source).name

    def fail(where: str, msg: str) -> CatalogueError:
        return CatalogueError(f"{name}: {where}: {msg}" if where else f"{name}: {msg}")

    def number(obj: dict, key: str, where: str, positive: bool = True) -> float:
        if key not in obj:
            raise fail(where, f"missing {key!r}")
        v = obj[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or v != v or v in (float("inf"), float("-inf")):
            raise fail(f"{where}.{key}", f"must be a number in metres, got {json.dumps(v)}")
        if positive and v <= 0:
            raise fail(f"{where}.{key}", f"must be a positive number in metres, got {json.dumps(v)}")
        return float(v)

    def count(obj: dict, where: str) -> int:
        v = obj.get("count", 1)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise fail(f"{where}.count", f"must be a whole number >= 1, got {json.dumps(v)}")
        return v

    def ident(obj: dict, where: str, seen: set[str]) -> str:
        v = obj.get("id")
        if not isinstance(v, str) or not v.strip() or any(c in v for c in " +,"):
            raise fail(f"{where}.id", f"must be a non-empty name without spaces, '+' or ',', got {json.dumps(v)}")
        if v.lower() in seen:
            raise fail(f"{where}.id", f"duplicate id {v!r}")
        seen.add(v.lower())
        return v

    if not isinstance(raw, dict):
        raise fail("", "the catalogue must be a JSON object")
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise fail("", f"unknown key(s) {', '.join(map(repr, unknown))} (known: {', '.join(sorted(_TOP_KEYS))})")
    if raw.get("format", FORMAT) != FORMAT:
        raise fail("format", f"expected {FORMAT!r}, got {json.dumps(raw.get('format'))}")
    if raw.get("version", VERSION) != VERSION:
        raise fail("version", f"this eat-deploy reads version {VERSION}, got {json.dumps(raw.get('version'))}")

    seen: set[str] = set()
    tubes_raw = raw.get("tibia_tubes")
    if not isinstance(tubes_raw, list) or not tubes_raw:
        raise fail("tibia_tubes", "must be a non-empty list of tubes")
    tubes = []
    for i, t in enumerate(tubes_raw):
        where = f"tibia_tubes[{i}]"
        if not isinstance(t, dict):
            raise fail(where, "must be an object with id, nominal_m, measured_m, count")
        tid = ident(t, where, seen)
        nominal = number(t, "nominal_m", where)
        measured = number(t, "measured_m", where) if t.get("measured_m") is not None else nominal
        if abs(measured - nominal) > MAX_MEASURED_DEVIATION:
            raise fail(f"{where}.measured_m", f"{measured} m is more than {MAX_MEASURED_DEVIATION * 1000:.0f} mm "
                       f"from nominal {nominal} m (a typo? lengths are in metres)")
        tubes.append(Tube(tid, nominal, measured, count(t, where)))

    spacers_raw = raw.get("torso_spacers", [])
    if not isinstance(spacers_raw, list):
        raise fail("torso_spacers", "must be a list of spacers")
    spacers = []
    for i, s in enumerate(spacers_raw):
        where = f"torso_spacers[{i}]"
        if not isinstance(s, dict):
            raise fail(where, "must be an object with id, thickness_m, count")
        spacers.append(Spacer(ident(s, where, seen), number(s, "thickness_m", where), count(s, where)))

    stacking = raw.get("spacer_stacking")
    if not isinstance(stacking, dict):
        raise fail("spacer_stacking", "must be an object with torso_without_spacers and max_pieces")
    base = number(stacking, "torso_without_spacers", "spacer_stacking")
    max_pieces = stacking.get("max_pieces", sum(s.count for s in spacers))
    if isinstance(max_pieces, bool) or not isinstance(max_pieces, int) or max_pieces < 0:
        raise fail("spacer_stacking.max_pieces", f"must be a whole number >= 0, got {json.dumps(max_pieces)}")

    mapping = raw.get("tibia_mapping", {"offset_m": 0.0})
    if not isinstance(mapping, dict):
        raise fail("tibia_mapping", "must be an object with offset_m")
    offset = number(mapping, "offset_m", "tibia_mapping", positive=False) if "offset_m" in mapping else 0.0

    ranges_raw = raw.get("search_ranges")
    if not isinstance(ranges_raw, dict):
        raise fail("search_ranges", f"must be an object with {', '.join(SEARCH_KEYS)}: [low, high] in metres")
    extra = sorted(set(ranges_raw) - set(SEARCH_KEYS))
    if extra:
        raise fail("search_ranges", f"unknown key(s) {', '.join(map(repr, extra))} (known: {', '.join(SEARCH_KEYS)})")
    ranges: dict[str, tuple[float, float]] = {}
    for key in SEARCH_KEYS:
        r = ranges_raw.get(key)
        ok = (isinstance(r, list) and len(r) == 2
              and all(isinstance(v, int | float) and not isinstance(v, bool) for v in r))
        if not ok:
            raise fail(f"search_ranges.{key}", f"must be [low, high] in metres, got {json.dumps(r)}")
        if r[0] > r[1]:
            raise fail(f"search_ranges.{key}", f"low {r[0]} is above high {r[1]}")
        ranges[key] = (float(r[0]), float(r[1]))

    cat = Catalogue(tuple(tubes), tuple(spacers), base, max_pieces, offset, ranges, source)
    # something must be buildable inside every range
    torsos = [o for o in cat.torso_options() if cat.in_range("torso", o.torso)]
    if not torsos:
        have = ", ".join(f"{o.torso:g}" for o in cat.torso_options())
        raise fail("search_ranges.torso",
                   f"no spacer stack gives a torso in {list(ranges['torso'])} (buildable: {have})")
    for key in SEARCH_KEYS[1:]:  # the two tibias
        if not any(cat.in_range(key, cat.tibia_value(t.nominal_m)) for t in tubes):
            have = ", ".join(f"{cat.tibia_value(t.nominal_m):g}" for t in tubes)
            raise fail(f"search_ranges.{key}", f"no tube gives a tibia in {list(ranges[key])} (tubes: {have})")
    for t in tubes:
        if t.count < 2:
            raise fail("tibia_tubes", f"tube {t.id} has count {t.count}: a leg pair needs 2")
    return cat
