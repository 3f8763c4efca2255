"""An expert's model card (``card.md`` beside its ``config.json``): what it is, what it observes, its gate.

Written from the expert's own ``config.json`` by ``eat-deploy experts card``, so a bundled expert carries its
figures with it and a reader needs no training log.
"""

from __future__ import annotations

import json
from pathlib import Path

from eat_deploy.learning.experts.registry import load_manifest

#: the gate's figures, in the card's order: (key, label, unit)
_FIGURES = (("distance_m", "distance in 20 s", "m"), ("fall_rate_clean", "falls, clean", ""),
            ("fall_rate_noisy", "falls, noisy", ""), ("swing_apex_median_m", "median swing apex", "m"),
            ("stance_fraction", "stance fraction FR FL HR HL", ""), ("vx_tracking_error_mps", "vx error", "m/s"),
            ("yaw_tracking_error_radps", "yaw-rate error", "rad/s"), ("stand_drift_mps", "stand drift", "m/s"))


def _value(v) -> str:
    return " ".join(f"{x:.2f}" for x in v) if isinstance(v, list) else f"{v:g}"


def card_text(config: dict, name: str) -> str:
    """The card of one expert from its config (task, observation, training, gate)."""
    t, obs, gate = config.get("training", {}), config.get("obs", {}), config.get("gate", {})
    shape = config.get("embodiment")
    seed = t.get("seed") if t.get("seed") is not None else "-"
    origin = Path(t["parent"]).name if t.get("parent") else "its initial policy"
    lines = [f"# Expert {name}", "",
             f"A PPO expert for the embodiment (torso, front tibia, hind tibia) = {tuple(shape)} m, task "
             f"{t.get('task', 'v1')}.", "",
             "| | |", "| --- | --- |",
             f"| observation | layout `{obs.get('layout')}`, {obs.get('obs_dim')}-D; base velocity from "
             f"`{obs.get('velocity_source')}` |",
             f"| actions | 12 joint targets, robot order (FR, FL, HR, HL; abad, hip, knee), PD kp {t.get('kp')} "
             f"kd {t.get('kd')} |",
             f"| network | MLP {config.get('architecture', {}).get('hidden_dims')} (ELU), deterministic mean |",
             f"| training | rsl-rl PPO, {t.get('steps', 0):,} steps, {t.get('wall_s', 0):.0f} s wall-clock, seed "
             f"{seed}; started from {origin} |",
             f"| weights | `model.safetensors`, sha256 `{config.get('model_sha256', '')[:16]}…` |", "",
             f"## Gate ({'passed' if gate.get('pass') else 'failed'})", "",
             f"{gate.get('episodes')} episodes of {gate.get('seconds')} s per condition, through the deployed clamp, "
             f"the policy observing its velocity source (`{gate.get('velocity_source')}`).", "",
             "| figure | value |", "| --- | --- |"]
    lines += [f"| {label} | {_value(gate[k])}{' ' + unit if unit else ''} |"
              for k, label, unit in _FIGURES if k in gate]
    if gate.get("fail_reasons"):
        lines += ["", "Fails: " + "; ".join(gate["fail_reasons"])]
    lines += ["", "Checked again independently with `eat-deploy experts check --experts <registry>`.", ""]
    return "\n".join(lines)


def write_cards(experts_dir: Path) -> list[Path]:
    """``card.md`` for every expert of a registry; the paths written."""
    experts_dir = Path(experts_dir)
    out = []
    for r in load_manifest(experts_dir)["experts"]:
        folder = experts_dir / r["checkpoint"]
        config = json.loads((folder / "config.json").read_text())
        path = folder / "card.md"
        path.write_text(card_text(config, r["name"]))
        out.append(path)
    return out


__all__ = ["card_text", "write_cards"]
