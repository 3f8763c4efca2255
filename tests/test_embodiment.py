"""One embodiment field order (Embodiment.FIELDS), one range test (EmbodimentBox), and the torso
mapping next to the embodiment."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from eat_deploy.control import safety
from eat_deploy.control.setup import resolve_embodiment
from sim_twin.embodiment import (
    PAPER_STOCK,
    PHYSICAL,
    STOCK,
    TORSO_MAPPING_FILE,
    Embodiment,
    EmbodimentBox,
    EmbodimentError,
    load_torso_mapping,
)


def test_the_field_order_is_the_dataclass_order_and_every_view_follows_it():
    assert Embodiment.FIELDS == tuple(f.name for f in dataclasses.fields(Embodiment))
    e = Embodiment(0.35, 0.22, 0.27)
    assert e.values() == (0.35, 0.22, 0.27)
    np.testing.assert_array_equal(e.as_array(), np.array([0.35, 0.22, 0.27], dtype=np.float32))
    assert e.to_list() == [0.35, 0.22, 0.27]
    assert Embodiment.parse(str(e)) == e == Embodiment.from_sequence(e.to_list())
    assert Embodiment(**dict(zip(Embodiment.FIELDS, e.values(), strict=True))) == e


def test_box_reports_each_field_outside():
    box = EmbodimentBox.of([0.2, 0.2, 0.2], [0.4, 0.3, 0.3])
    assert box.contains(Embodiment(0.3, 0.25, 0.25))
    assert box.contains(Embodiment(0.2, 0.3, 0.2))  # the ends belong to the box
    assert box.outside(Embodiment(0.45, 0.25, 0.15)) == [("torso", 0.45, 0.2, 0.4), ("hind_tibia", 0.15, 0.2, 0.3)]
    assert not Embodiment(0.3, 0.31, 0.25).within([0.2, 0.2, 0.2], [0.4, 0.3, 0.3])
    assert Embodiment(0.3, 0.31, 0.25).within([0.2, 0.2, 0.2], [0.4, 0.3, 0.3], tol=0.02)
    np.testing.assert_allclose(box.clip(np.array([[0.1, 0.25, 0.5]])), [[0.2, 0.25, 0.3]])
    assert box.centre() == pytest.approx((0.3, 0.25, 0.25))


def test_a_float32_range_holds_its_own_ends():
    """A checkpoint stores its training range as float32; the shapes at its ends are still inside."""
    lo, hi = np.float32([0.2, 0.2, 0.2]), np.float32([0.4, 0.3, 0.3])
    box = EmbodimentBox.of(lo, hi)
    assert box.contains(Embodiment(0.2, 0.2, 0.2)) and box.contains(Embodiment(0.4, 0.3, 0.3))
    assert not box.contains(Embodiment(0.4 + 1e-4, 0.3, 0.3))
    assert safety.check_embodiment(Embodiment(0.4, 0.3, 0.2), (lo, hi)) is None
    assert "torso 0.401 not in [0.200, 0.400]" in safety.check_embodiment(Embodiment(0.401, 0.3, 0.2), (lo, hi))


def test_the_physical_range_is_a_box_without_slack():
    lo_torso, hi_torso = PHYSICAL.low[0], PHYSICAL.high[0]
    assert Embodiment(hi_torso, 0.2, 0.2).torso == hi_torso
    with pytest.raises(EmbodimentError, match="torso = 0.451 m is outside the physical range"):
        Embodiment(hi_torso + 0.001, 0.2, 0.2)
    with pytest.raises(EmbodimentError, match="hind_tibia"):
        Embodiment(0.3, 0.2, PHYSICAL.high[2] + 1e-9)
    assert lo_torso < STOCK.torso < hi_torso


class _Ranged:
    """A policy with a training range and no shape of its own."""

    def __init__(self, lo, hi):
        self.config = {}
        self._range = (np.float32(lo), np.float32(hi))

    def embodiment_range(self):
        return self._range


def test_a_run_defaults_to_a_stock_shape_inside_the_range_else_its_centre():
    assert resolve_embodiment(None, None, _Ranged([0.2, 0.15, 0.15], [0.4, 0.3, 0.3]), False) == STOCK
    assert resolve_embodiment(None, None, _Ranged([0.2, 0.2, 0.2], [0.4, 0.3, 0.3]), False) == PAPER_STOCK
    e = resolve_embodiment(None, None, _Ranged([0.35, 0.25, 0.25], [0.45, 0.3, 0.3]), False)
    assert e.values() == pytest.approx((0.4, 0.275, 0.275))


def test_the_torso_mapping_lives_with_the_embodiment():
    assert TORSO_MAPPING_FILE.parent.parent.name == "sim_twin" and TORSO_MAPPING_FILE.is_file()
    m = load_torso_mapping()
    raw = json.loads(TORSO_MAPPING_FILE.read_text())
    assert m.hip_to_hip(raw["torso_reference_m"]) == raw["hip_to_hip_at_reference_m"]
    assert STOCK.hip_to_hip == pytest.approx(0.38)
    assert m.torso(m.hip_to_hip(0.37)) == pytest.approx(0.37)
    assert Embodiment(0.4, 0.2, 0.2).hip_to_hip - STOCK.hip_to_hip == pytest.approx(0.1 * raw["hip_to_hip_per_torso"])
