"""The measured envelope: the box computation, ``eat-deploy policy envelope``, and what run/demo do with the box."""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from eat_deploy.learning.envelope import TARGET_FALL_RATE, largest_box, product_grid, write_envelope
from eat_deploy.policy.base import BUNDLED_DIR
from sim_twin.embodiment import STOCK, Embodiment, EmbodimentBox

EAT_DEPLOY = str(Path(sys.executable).parent / "eat-deploy")
AXES = ((0.2, 0.3, 0.4), (0.15, 0.195, 0.25), (0.15, 0.195, 0.25))


def _rates(fail: dict | None = None) -> dict:
    """Every cell of AXES at 0 falls, except ``fail`` (shape -> rate)."""
    rates = {p: 0.0 for p in itertools.product(*AXES)}
    rates.update(fail or {})
    return rates


def test_every_cell_passing_gives_the_whole_grid():
    assert largest_box(_rates()) == EmbodimentBox((0.2, 0.15, 0.15), (0.4, 0.25, 0.25))


def test_a_failing_cell_is_left_out_and_the_stock_shape_kept():
    box = largest_box(_rates({(0.4, 0.25, 0.25): 0.25}))
    assert box.contains(STOCK) and not box.contains(Embodiment(0.4, 0.25, 0.25))
    # the largest of the boxes without that corner: one axis cut short by one step (2/3 of the volume)
    assert box in {EmbodimentBox((0.2, 0.15, 0.15), (0.3, 0.25, 0.25)),
                   EmbodimentBox((0.2, 0.15, 0.15), (0.4, 0.195, 0.25)),
                   EmbodimentBox((0.2, 0.15, 0.15), (0.4, 0.25, 0.195))}
    # exactly at the target passes, just above fails
    assert largest_box(_rates({(0.4, 0.25, 0.25): TARGET_FALL_RATE})) == largest_box(_rates())
    assert largest_box(_rates({(0.4, 0.25, 0.25): TARGET_FALL_RATE + 1e-3})) == box


def test_a_failing_stock_shape_gives_the_largest_box_elsewhere():
    stock = (0.3, 0.195, 0.195)
    box = largest_box(_rates({stock: 1.0}))
    assert box is not None and not box.contains(STOCK)
    # every box around the centre holds it, so the best is a whole face of the grid: 3 x 3 cells, one value thick
    assert sum(box.contains(Embodiment(*p)) for p in itertools.product(*AXES)) == 9


def test_nothing_passing_gives_no_box_and_one_passing_cell_a_point():
    assert largest_box({p: 0.5 for p in itertools.product(*AXES)}) is None
    one = {p: 0.5 for p in itertools.product(*AXES)} | {(0.3, 0.195, 0.195): 0.0}
    assert largest_box(one) == EmbodimentBox((0.3, 0.195, 0.195), (0.3, 0.195, 0.195))


def test_an_unmeasured_cell_fails_unless_no_robot_has_that_shape():
    rates = _rates()
    del rates[(0.2, 0.25, 0.25)]
    assert not largest_box(rates).contains(Embodiment(0.2, 0.25, 0.25))
    assert largest_box(rates, buildable=lambda p: p != (0.2, 0.25, 0.25)) == largest_box(_rates())


def test_the_product_grid_skips_shapes_whose_legs_collide():
    shapes = product_grid((0.15, 0.3), (0.2, 0.3), (0.3,))
    assert Embodiment(0.3, 0.3, 0.3) in shapes and len(shapes) == 2  # torso 0.15 with 0.3 m hind tibias collides


def test_write_envelope_keeps_the_file_and_its_indent(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"kind": "x", "embodiment": [0.3, 0.2, 0.2]}, indent=2) + "\n")
    write_envelope(path, {"box": [[0.3, 0.2, 0.2], [0.3, 0.2, 0.2]]})
    text = path.read_text()
    assert text.startswith('{\n  "kind": "x"') and text.endswith("}\n")
    assert json.loads(text) == {"kind": "x", "embodiment": [0.3, 0.2, 0.2],
                                "envelope": {"box": [[0.3, 0.2, 0.2], [0.3, 0.2, 0.2]]}}


# --- end to end: a copy of the small ppo-single MLP (nothing bundled is changed) ------------------------------
@pytest.fixture
def ppo_copy(tmp_path) -> Path:
    folder = tmp_path / "ppo"
    shutil.copytree(BUNDLED_DIR / "ppo-single", folder)
    config = json.loads((folder / "config.json").read_text())
    config.pop("envelope", None)
    (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    return folder


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([EAT_DEPLOY, *args], capture_output=True, text=True, timeout=240)


def test_the_envelope_command_measures_and_writes_the_box(ppo_copy):
    res = _cli("policy", "envelope", "--policy", str(ppo_copy), "--torsos", "0.3", "--tibias", "0.195,0.2",
               "--agents", "1", "--seconds", "0.4", "--contain", "0.3,0.2,0.2", "--write", "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert [c["shape"] for c in out["cells"]] == [[0.3, f, h] for f in (0.195, 0.2) for h in (0.195, 0.2)]
    assert all(c["episodes"] == 1 for c in out["cells"])
    rates = {tuple(c["shape"]): c["fall_rate"] for c in out["cells"]}
    box = largest_box(rates, contain=Embodiment(0.3, 0.2, 0.2))
    record = json.loads((ppo_copy / "config.json").read_text())["envelope"]
    assert record == out["envelope"] and record["box"] == (None if box is None else [list(box.low), list(box.high)])
    assert record["protocol"]["setting"] == "nominal" and record["protocol"]["target_fall_rate"] == TARGET_FALL_RATE
    assert record["measured"]["command"].startswith("eat-deploy policy envelope --policy ")
    assert "--json" not in record["measured"]["command"]


def _set_envelope(folder: Path, low, high) -> None:
    config = json.loads((folder / "config.json").read_text())
    config["envelope"] = {"box": [list(low), list(high)]}
    (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")


def _lines(stderr: str, needle: str) -> list[str]:
    return [line for line in stderr.splitlines() if needle in line]


def test_demo_runs_inside_the_envelope_says_so_once_and_refuses_outside(ppo_copy):
    _set_envelope(ppo_copy, (0.25, 0.175, 0.175), (0.35, 0.25, 0.25))
    base = ("demo", "--policy", str(ppo_copy), "--seconds", "0.2", "--quiet")
    inside = _cli(*base, "--embodiment", "0.30,0.195,0.195")
    assert inside.returncode == 0, inside.stderr
    note = _lines(inside.stderr, "outside the policy's training shape")
    assert len(note) == 1 and "inside its measured envelope" in note[0]
    assert not _lines(inside.stderr, "was trained on")  # the run's single-shape warning does not repeat it
    outside = _cli(*base, "--embodiment", "0.30,0.30,0.20")
    assert outside.returncode == 3
    refusal = _lines(outside.stderr, "outside the policy's measured envelope")
    assert len(refusal) == 1 and "front_tibia 0.300 not in [0.175, 0.250]" in refusal[0]
    assert "--allow-extrapolation" in refusal[0] and "Traceback" not in outside.stderr
    forced = _cli(*base, "--embodiment", "0.30,0.30,0.20", "--allow-extrapolation", "--json")
    assert forced.returncode != 3 and json.loads(forced.stdout)["extrapolating"] is True
    assert len(_lines(forced.stderr, "running anyway (--allow-extrapolation)")) == 1


def test_the_stock_robot_runs_by_default_with_eat():
    """The bundled eat's measured envelope holds the stock Mini Cheetah: demo with no options walks it."""
    res = _cli("demo", "--seconds", "0.2", "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["policy"] == "eat" and out["embodiment"] == STOCK.to_list() and out["extrapolating"] is False
    assert len(_lines(res.stderr, "inside its measured envelope")) == 1
