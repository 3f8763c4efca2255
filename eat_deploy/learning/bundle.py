"""Copy a training run into ``eat_deploy/policies/<name>/`` (the loadable files only).

``python -m eat_deploy.learning.bundle RUN_DIR NAME``: copies ``config.json``,
``model.safetensors`` and ``model.onnx`` (if present), after checking that the run loads as a policy.
A banded sequence model without ``model.onnx`` (a mid-run checkpoint) gets it exported here, so the
bundled policy never has to export at start-up.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

FILES = ("config.json", "model.safetensors", "model.onnx")


def bundle(run: Path, name: str, root: Path | None = None) -> Path:
    """Copy ``run`` to ``root/name`` (default: the package's bundled policies) and check it loads."""
    from eat_deploy.policy.base import BUNDLED_DIR, load_policy

    run = Path(run)
    load_policy(run)  # refuse anything that does not load
    dst = Path(root or BUNDLED_DIR) / name
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for f in FILES:
        if (run / f).is_file():
            shutil.copy2(run / f, dst / f)
    _export_onnx_if_missing(dst)
    load_policy(dst)
    return dst


def _export_onnx_if_missing(dst: Path) -> None:
    from eat_deploy.policy.sequence import has_onnx_step, load_model, write_onnx_step

    cfg = json.loads((dst / "config.json").read_text())
    if (dst / "model.onnx").is_file() or not has_onnx_step(cfg["kind"], cfg.get("architecture", {})):
        return
    write_onnx_step(load_model(dst, cfg), dst, cfg)
    (dst / "config.json").write_text(json.dumps(cfg, indent=1) + "\n")


if __name__ == "__main__":
    print(bundle(Path(sys.argv[1]), sys.argv[2]))
