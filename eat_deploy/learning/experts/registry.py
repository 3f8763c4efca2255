"""The expert registry: shape names, ``manifest.json``, and export of trained actors.

A registry is a folder with ``manifest.json`` (one record per expert: name, shape, training cost,
parent, gate result, checkpoint folder) and one ``<shape-name>/`` folder per expert
(``config.json`` + ``model.safetensors``, kind ``expert-mlp``, :mod:`eat_deploy.policy.expert`).
The manifest is rewritten atomically, so an interrupted training leaves a readable registry.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from eat_deploy.errors import UserError
from eat_deploy.paths import read_text

PACKAGE_DIR = Path(__file__).resolve().parents[2]
#: the bundled registry and stock expert: read-only defaults (training writes eat_deploy.paths.EXPERTS_REGISTRY)
EXPERTS_DIR = PACKAGE_DIR / "policies" / "experts"
SINGLE_DIR = PACKAGE_DIR / "policies" / "ppo-single"
MANIFEST_VERSION = 1
#: the observation layout every expert of a registry takes, per training task (sim_twin.policy_io.LAYOUTS)
OBS_LAYOUT = "sim_twin.policy_io v1"
OBS_LAYOUTS = {"v1": OBS_LAYOUT, "v2": "sim_twin.policy_io v2", "v3": "sim_twin.policy_io v1+command, own velocity"}


def shape_name(shape) -> str:
    """An expert's folder name: ``(0.3, 0.2, 0.25)`` -> ``t0300_f0200_h0250``."""
    t, f, h = (float(v) for v in shape)
    return f"t{t:.3f}_f{f:.3f}_h{h:.3f}".replace("0.", "0")


def relative(path) -> str:
    """A path relative to the working directory when it lies below it (registries stay portable)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def empty_manifest() -> dict:
    return {"version": MANIFEST_VERSION, "experts": []}


def load_manifest(out_dir: Path) -> dict:
    """The registry's manifest, or an empty one where there is none; a damaged one is a UserError."""
    path = Path(out_dir) / "manifest.json"
    if path.is_file():
        try:
            return json.loads(read_text(path, "expert registry manifest"))
        except json.JSONDecodeError as exc:
            raise UserError(f"{path} is not valid JSON ({exc}); delete it to start over") from None
    return empty_manifest()


def write_manifest(out_dir: Path, manifest: dict) -> None:
    """Write ``manifest.json`` atomically (a temporary file, then a rename)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp.replace(out_dir / "manifest.json")


def copy_expert(src: Path, dst: Path) -> None:
    """Replace ``dst`` by a copy of the expert folder ``src`` (the bundled ppo-single policy)."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)


def checkpoint_layers(state: dict) -> list:
    """(W, b) of the actor's Linear layers, in order, from an rsl-rl checkpoint's ``actor_state_dict``."""
    sd = state["actor_state_dict"]
    idx = sorted({int(k.split(".")[1]) for k in sd if k.startswith("mlp.") and k.endswith(".weight")})
    return [(sd[f"mlp.{i}.weight"].numpy(), sd[f"mlp.{i}.bias"].numpy()) for i in idx]


def training_record(settings: dict, cfg, rand, **fields) -> dict:
    """The ``training`` block of an expert's config.json: algorithm, PPO settings, env, cost."""
    return {"algorithm": "rsl-rl-lib PPO", "ppo": settings, "dt": cfg.dt, "decimation": cfg.decimation,
            "kp": cfg.kp, "kd": cfg.kd, **fields, "env": cfg.to_dict(), "randomization": rand.__dict__}


def obs_record(cfg) -> dict:
    """What an expert's config records about its observations: the task's layout and the velocity source its
    estimator gives (``config["obs"]``)."""
    from sim_twin.policy_io import ESTIMATOR_SOURCE, layout_metadata

    return layout_metadata(cfg.obs_layout, ESTIMATOR_SOURCE[cfg.estimator])


def export_checkpoint(run: Path, out: Path, res: dict, settings: dict) -> None:
    """Export a run's checkpoint actor as an expert (the root race trains without exporting)."""
    import torch

    from eat_deploy.learning.experts.settings import env_config
    from eat_deploy.policy.expert import export_actor
    from sim_twin.embodiment import Embodiment

    task = res.get("task", "v1")
    cfg, rand = env_config(task)
    layers = checkpoint_layers(torch.load(Path(run) / "ckpt.pt", weights_only=True))
    training = training_record(settings, cfg, rand, steps=res["steps"], wall_s=res["wall_s"],
                               parent=res.get("parent"), task=task)
    extra = {"training": training, "gate": res["gate"], "obs": obs_record(cfg)}
    if res.get("gate") and not res["gate"].get("pass"):
        extra["note"] = "did not pass the gate within max_steps"
    export_actor(out, layers, embodiment=Embodiment.from_sequence(res["shape"]), extra=extra)


def expert_task(config: dict) -> str:
    """The task an exported expert was trained on (``training.task``; experts from before v2: ``"v1"``)."""
    return (config.get("training") or {}).get("task", "v1")


def record_gate(out: Path, gate: dict) -> None:
    """Store a gate result in an exported expert's config.json."""
    cfg = json.loads((Path(out) / "config.json").read_text())
    cfg["gate"] = gate
    (Path(out) / "config.json").write_text(json.dumps(cfg, indent=2) + "\n")


def checkpoint_steps(run: Path) -> int:
    """Environment steps in a run's checkpoint (0 without one)."""
    import torch

    ckpt = Path(run) / "ckpt.pt"
    return int(torch.load(ckpt, weights_only=True)["steps"]) if ckpt.is_file() else 0
