"""The search space over what can be built, and the scikit-optimize GP optimiser on it.

Dimensions are ``Integer`` indices into the catalogue options that lie inside the search ranges
(torso spacer stacks, front tubes, hind tubes), never continuous lengths snapped afterwards
(docs/evolution.md).  The optimiser minimises ``-distance``.  It is told the *as-built*
indices.  Persistence: a pickle for exact continuation, rebuilt from the journal when absent or
stale (see :mod:`eat_deploy.evolve.session`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from calibration.parts import Catalogue, CatalogueError, TorsoOption, Tube
from sim_twin.embodiment import Embodiment, EmbodimentError

DIM_NAMES = Embodiment.FIELDS
#: random trials before the GP takes over
DEFAULT_INITIAL_POINTS = 5
#: feasibility of a catalogue's index grid (checking ~1000 embodiments takes ~0.2 s)
_FEASIBLE_CACHE: dict[str, Feasible] = {}


@dataclass(frozen=True)
class Build:
    """One physical configuration: the parts fitted and the embodiment they give (as built)."""

    x: tuple[int, int, int]
    torso: TorsoOption
    front: Tube
    hind: Tube
    front_measured_m: float
    hind_measured_m: float
    embodiment: Embodiment

    def parts(self) -> dict:
        """JSON view: which tube on which leg, which spacer stack, and the lengths."""
        return {
            "FR": self.front.id, "FL": self.front.id, "HR": self.hind.id, "HL": self.hind.id,
            "spacers": list(self.torso.spacers),
            "spacer_thickness_m": round(self.torso.thickness_m, 6),
            "front_tube_measured_m": round(self.front_measured_m, 6),
            "hind_tube_measured_m": round(self.hind_measured_m, 6),
        }


class Feasible:
    """Picklable ``space_constraint``: the index triples that make a valid embodiment."""

    def __init__(self, points: frozenset[tuple[int, int, int]]) -> None:
        self.points = points

    def __call__(self, x) -> bool:
        return tuple(int(v) for v in x) in self.points


@dataclass
class SearchSpace:
    """Catalogue options inside the search ranges, as index lists (one per dimension)."""

    catalogue: Catalogue
    torsos: list[TorsoOption] = field(init=False)
    fronts: list[Tube] = field(init=False)
    hinds: list[Tube] = field(init=False)

    def __post_init__(self) -> None:
        c = self.catalogue
        self.torsos = [o for o in c.torso_options() if c.in_range("torso", o.torso)]
        by_len = sorted(c.tubes, key=lambda t: (t.nominal_m, t.id))
        self.fronts = [t for t in by_len if c.in_range("front_tibia", c.tibia_value(t.nominal_m))]
        self.hinds = [t for t in by_len if c.in_range("hind_tibia", c.tibia_value(t.nominal_m))]
        key = repr((c.tubes, c.spacers, c.torso_without_spacers, c.max_pieces, c.tibia_offset_m,
                    sorted(c.search_ranges.items())))
        cached = _FEASIBLE_CACHE.get(key)
        if cached is not None:
            self.feasible = cached
            return
        feasible = set()
        for i, _ in enumerate(self.torsos):
            for j, f in enumerate(self.fronts):
                for k, h in enumerate(self.hinds):
                    if f.id == h.id and f.count < 4:
                        continue  # not enough tubes of this type for both pairs
                    try:
                        self.build((i, j, k))
                    except EmbodimentError:
                        continue
                    feasible.add((i, j, k))
        if not feasible:
            raise CatalogueError(f"{c.source}: no buildable combination inside the search ranges is a valid embodiment")
        self.feasible = Feasible(frozenset(feasible))
        _FEASIBLE_CACHE[key] = self.feasible

    @property
    def sizes(self) -> tuple[int, int, int]:
        return (len(self.torsos), len(self.fronts), len(self.hinds))

    @property
    def n_points(self) -> int:
        return len(self.feasible.points)

    def sample(self, n: int, seed: int = 0) -> list[Build]:
        """``n`` distinct buildable bodies drawn uniformly (seeded): what "random bodies in the box" means."""
        import random

        points = sorted(self.feasible.points)
        if not 1 <= n <= len(points):
            raise CatalogueError(f"--random must be in 1..{len(points)} (the buildable bodies in the search box)")
        return [self.build(x) for x in random.Random(seed).sample(points, n)]

    def dimensions(self):
        from skopt.space import Integer

        return [Integer(0, n - 1, name=name) for n, name in zip(self.sizes, DIM_NAMES, strict=True)]

    def build(self, x, front_measured_m: float | None = None, hind_measured_m: float | None = None) -> Build:
        """The configuration at catalogue indices ``x``; measured lengths default to the catalogue's."""
        i, j, k = (int(v) for v in x)
        for v, n, name in zip((i, j, k), self.sizes, DIM_NAMES, strict=True):
            if not 0 <= v < n:
                raise CatalogueError(f"{name} index {v} is outside the search space (0..{n - 1})")
        torso, front, hind = self.torsos[i], self.fronts[j], self.hinds[k]
        fm = front.measured_m if front_measured_m is None else float(front_measured_m)
        hm = hind.measured_m if hind_measured_m is None else float(hind_measured_m)
        c = self.catalogue
        e = Embodiment(torso.torso, c.tibia_value(fm), c.tibia_value(hm))
        return Build((i, j, k), torso, front, hind, fm, hm, e)

    def index_of(self, front_id: str, hind_id: str, spacer_ids: list[str]) -> tuple[int, int, int]:
        """Indices of an as-built configuration given by part ids (CatalogueError if outside the space)."""
        c = self.catalogue
        front, hind = c.tube(front_id), c.tube(hind_id)
        torso = c.stack(spacer_ids)
        try:
            j = [t.id for t in self.fronts].index(front.id)
        except ValueError:
            raise CatalogueError(f"tube {front.id} is outside the front tibia search range "
                                 f"{list(c.search_ranges['front_tibia'])}") from None
        try:
            k = [t.id for t in self.hinds].index(hind.id)
        except ValueError:
            raise CatalogueError(f"tube {hind.id} is outside the hind tibia search range "
                                 f"{list(c.search_ranges['hind_tibia'])}") from None
        match = [n for n, o in enumerate(self.torsos) if abs(o.thickness_m - torso.thickness_m) < 1e-6]
        if not match:
            raise CatalogueError(f"spacer stack {torso.label} gives torso {torso.torso:g}, outside the search range "
                                 f"{list(c.search_ranges['torso'])}")
        x = (match[0], j, k)
        if x not in self.feasible.points:
            raise CatalogueError(f"{front.id} front with {hind.id} hind and spacers {torso.label} is not buildable "
                                 "(not enough tubes, or the legs would collide)")
        return x

    def as_built(self, x, spacer_ids: list[str] | None = None, **measured) -> Build:
        """Like :meth:`build`, keeping the operator's exact spacer stack when it differs but is equivalent."""
        b = self.build(x, **measured)
        if spacer_ids is not None:
            stack = self.catalogue.stack(spacer_ids)
            b = Build(b.x, stack, b.front, b.hind, b.front_measured_m, b.hind_measured_m, b.embodiment)
        return b


def make_optimizer(space: SearchSpace, seed: int, n_initial_points: int = DEFAULT_INITIAL_POINTS):
    """A fresh GP optimiser over the catalogue indices (``avoid_duplicates``, seeded)."""
    from skopt import Optimizer

    constraint = space.feasible if space.n_points < _product(space.sizes) else None
    return Optimizer(
        space.dimensions(),
        base_estimator="GP",
        n_initial_points=n_initial_points,
        initial_point_generator="random",
        acq_func="gp_hedge",
        random_state=int(seed),
        space_constraint=constraint,
        avoid_duplicates=True,
    )


def _product(sizes) -> int:
    n = 1
    for s in sizes:
        n *= s
    return n


def to_point(x) -> tuple[int, int, int]:
    """skopt returns numpy scalars: plain ints for JSON and comparisons."""
    return tuple(int(v) for v in x)  # type: ignore[return-value]
