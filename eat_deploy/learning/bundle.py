"""Copy a training run into ``eat_deploy/policies/<name>/`` (the loadable files only).

``python -m eat_deploy.learning.bundle RUN_DIR NAME``: copies ``config.json``,
``model.safetensors`` and ``model.onnx`` (if present), after checking that the run loads as a policy.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

FILES = ("config.json", "model.safetensors", "model.onnx")


def bundle(run: Path, name: str) -> Path:
    from eat_deploy.policy.base import BUNDLED_DIR, load_policy

    run = Path(run)
    load_policy(run)  # refuse anything that does not load
    dst = BUNDLED_DIR / name
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for f in FILES:
        if (run / f).is_file():
            shutil.copy2(run / f, dst / f)
    load_policy(name)
    return dst


if __name__ == "__main__":
    print(bundle(Path(sys.argv[1]), sys.argv[2]))
