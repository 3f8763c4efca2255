"""The parts catalogue: the default follows the paper, bad files give clear errors."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import pytest

from calibration.parts import (
    DEFAULT_CATALOGUE,
    CatalogueError,
    check_measured,
    load_catalogue,
    parse_catalogue,
    parse_spacers,
)
from eat_deploy.evolve.optimizer import SearchSpace


@pytest.fixture(scope="module")
def raw() -> dict:
    return json.loads(DEFAULT_CATALOGUE.read_text())


def test_default_catalogue_is_the_papers_grid():
    cat = load_catalogue()
    space = SearchSpace(cat)
    assert [o.torso for o in space.torsos] == pytest.approx([0.27 + 0.01 * i for i in range(9)])
    assert [t.nominal_m for t in space.fronts] == pytest.approx([0.15 + 0.01 * i for i in range(11)])
    assert space.sizes == (9, 11, 11)
    assert space.n_points == 9 * 11 * 11  # every combination is buildable and a valid embodiment
    # fewest pieces: 4 cm is the one S40, not four S10
    four = next(o for o in space.torsos if abs(o.thickness_m - 0.04) < 1e-9)
    assert four.spacers == ("S40",)
    assert next(o for o in space.torsos if abs(o.torso - 0.35) < 1e-9).spacers == ("S40", "S10", "S10", "S10", "S10")
    # the paper's stock shape is buildable
    x = space.index_of("T20", "T20", ["S10", "S10", "S10"])
    assert space.build(x).embodiment.to_list() == [0.3, 0.2, 0.2]


def test_measured_lengths_reach_the_embodiment(raw):
    r = copy.deepcopy(raw)
    r["tibia_tubes"][5]["measured_m"] = 0.2013  # T20
    space = SearchSpace(parse_catalogue(r))
    b = space.build(space.index_of("T20", "T15", []))
    assert b.embodiment.front_tibia == pytest.approx(0.2013)
    assert b.parts()["FR"] == "T20" and b.parts()["HL"] == "T15"


def _bad(raw, edit):
    r = copy.deepcopy(raw)
    edit(r)
    return r


BAD = [
    (lambda r: r.pop("tibia_tubes"), "tibia_tubes: must be a non-empty list"),
    (lambda r: r["tibia_tubes"][3].update(measured_m="0.18"), 'tibia_tubes[3].measured_m: must be a number in metres'),
    (lambda r: r["tibia_tubes"][3].update(measured_m=1.8), "more than 10 mm from nominal"),
    (lambda r: r["tibia_tubes"][3].update(id="T15"), "tibia_tubes[3].id: duplicate id 'T15'"),
    (lambda r: r["tibia_tubes"][0].update(nominal_m=-0.15), "tibia_tubes[0].nominal_m: must be a positive number"),
    (lambda r: r["tibia_tubes"][0].update(count=1), "a leg pair needs 2"),
    (lambda r: r["torso_spacers"][0].update(thickness_m=0), "torso_spacers[0].thickness_m: must be a positive"),
    (lambda r: r["torso_spacers"][1].update(count=2.5), "torso_spacers[1].count: must be a whole number"),
    (lambda r: r.update(tibia_tube=[]), "unknown key(s) 'tibia_tube'"),
    (lambda r: r["search_ranges"].update(torso=[0.35, 0.27]), "search_ranges.torso: low 0.35 is above high 0.27"),
    (lambda r: r["search_ranges"].update(torso=[0.40, 0.45]), "no spacer stack gives a torso in [0.4, 0.45]"),
    (lambda r: r["search_ranges"].update(front_tibia=[0.30, 0.32]), "no tube gives a tibia in [0.3, 0.32]"),
    (lambda r: r["search_ranges"].pop("hind_tibia"), "search_ranges.hind_tibia: must be [low, high]"),
    (lambda r: r.update(version=2), "reads version 1"),
    (lambda r: r["spacer_stacking"].pop("torso_without_spacers"), "missing 'torso_without_spacers'"),
]


@pytest.mark.parametrize("edit,message", BAD)
def test_bad_catalogues_are_refused_with_the_field(raw, edit, message):
    with pytest.raises(CatalogueError) as exc:
        parse_catalogue(_bad(raw, edit), source="/x/parts_catalogue.json")
    assert message in str(exc.value)
    assert str(exc.value).startswith("parts_catalogue.json: ")


def test_unreadable_files(tmp_path):
    with pytest.raises(CatalogueError, match="cannot read parts catalogue"):
        load_catalogue(tmp_path / "missing.json")
    p = tmp_path / "broken.json"
    p.write_text('{"tibia_tubes": [,]}')
    with pytest.raises(CatalogueError, match=r"broken.json: not valid JSON \(line 1, column 18"):
        load_catalogue(p)


def test_stacks_respect_counts(raw):
    cat = parse_catalogue(raw)
    with pytest.raises(CatalogueError, match="only 1 exist"):
        cat.stack(["S40", "S40"])
    with pytest.raises(CatalogueError, match="no torso spacer 'S99'"):
        cat.stack(["S99"])
    space = SearchSpace(cat)
    with pytest.raises(CatalogueError, match="outside the front tibia search range"):
        r = _bad(raw, lambda r: r["search_ranges"].update(front_tibia=[0.15, 0.20]))
        SearchSpace(parse_catalogue(r)).index_of("T25", "T20", [])
    with pytest.raises(CatalogueError, match="no tibia tube 'T99'"):
        space.index_of("T99", "T20", [])


def test_cli_reports_a_bad_catalogue_in_one_line(tmp_path, raw):
    bad = tmp_path / "cat.json"
    bad.write_text(json.dumps(_bad(raw, lambda r: r["tibia_tubes"][2].update(measured_m=17))))
    p = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "evolve", "--session", str(tmp_path / "s"),
                        "--catalogue", str(bad)], capture_output=True, text=True, timeout=120,
                       env={"TERM": "dumb", "PATH": "/usr/bin:/bin", "COLUMNS": "200"})
    assert p.returncode == 2, p.stderr
    assert "cat.json: tibia_tubes[2].measured_m: 17.0 m is more than 10 mm from nominal" in p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "s").exists()


def test_the_operators_notation_and_limits():
    """One parser for a spacer stack (the build sheet's S40+S10 and the usual separators) and one 10 mm rule."""
    for text in ("S40+S10", "S40 S10", "S40,S10", " S40 + S10 "):
        assert parse_spacers(text) == ["S40", "S10"]
    assert parse_spacers("none") == [] and parse_spacers("") == []
    cat = load_catalogue()
    assert cat.stack(parse_spacers("S10+S10+S10")).torso == 0.3
    tube = cat.tube("T22")
    assert check_measured(tube, 0.2203) is None
    assert "catalogue lists 0.2200" in check_measured(tube, 0.2265, "front")
    for bad in (0.2301, 0.2099, 220.0, float("nan")):
        with pytest.raises(CatalogueError, match="more than 10 mm"):
            check_measured(tube, bad)
