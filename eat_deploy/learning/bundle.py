"""Copy a training run into ``eat_deploy/policies/<name>/`` (the loadable files only).

``python -m eat_deploy.learning.bundle RUN_DIR NAME``: copies ``config.json``,
``model.safetensors`` and ``model.onnx`` (if present), after checking that the run loads as a policy
(torch backend: hashes and tensors).  A checkpoint without ``model.onnx`` (a mid-run one) gets it
exported here (needs torch), so the bundled policy loads torch-free.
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
    load_policy(run, backend="torch")  # refuse anything that does not load
    dst = Path(root or BUNDLED_DIR) / name
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for f in FILES:
        if (run / f).is_file():
            shutil.copy2(run / f, dst / f)
    _export_onnx_if_missing(dst)
    load_policy(dst)  # and torch-free
    return dst


def _export_onnx_if_missing(dst: Path) -> None:
    from eat_deploy.policy.checkpoint import has_onnx_export
    from eat_deploy.policy.sequence import export_checkpoint

    cfg = json.loads((dst / "config.json").read_text())
    if cfg.get("kind") == "expert-mlp" or (dst / "model.onnx").is_file():
        return
    if has_onnx_export(cfg["kind"], cfg.get("architecture", {})):
        export_checkpoint(dst)


if __name__ == "__main__":
    print(bundle(Path(sys.argv[1]), sys.argv[2]))
