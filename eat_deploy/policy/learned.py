"""The learned kinds (``eat``, ``transformer``, ``eabc``): their loader (the policies share :mod:`.learned_policy`).

Two backends run the same checkpoint (:func:`eat_deploy.policy.base.load_policy`'s ``backend``):

``onnx`` (default)  ``model.onnx`` in ONNX Runtime with numpy around it
                    (:mod:`eat_deploy.policy.onnx_policy`): torch is never imported, so the robot's
                    install runs every bundled policy.  A windowed GPT has no one-step export and
                    runs in torch (:mod:`eat_deploy.policy.sequence`), which then must be installed.
``torch``           the torch modules (:mod:`eat_deploy.policy.sequence`): training, batched
                    evaluation, benchmarks and the reference the ONNX graphs are tested against.

Both check ``model.safetensors`` against ``model_sha256`` and, when present, ``model.onnx`` against
``onnx_sha256``; the ONNX backend refuses a checkpoint without ``model.onnx`` and names the command
that exports it: nothing is exported behind the user's back.
"""

from __future__ import annotations

from pathlib import Path

from eat_deploy.policy.base import PolicyError, register_loader
from eat_deploy.policy.checkpoint import (
    EXPORT_COMMAND,
    KINDS,
    has_onnx_export,
    require_torch,
    validate_config,
    verify_file,
)


def load_learned(path: Path, config: dict, backend: str = "onnx"):
    """Loader registered for the learned kinds: the ONNX policy, or the torch one when asked or needed."""
    path = Path(path)
    validate_config(path, config)
    if (path / "model.onnx").exists():
        verify_file(path, config, "model.onnx", "onnx_sha256")
    exported = has_onnx_export(config["kind"], config["architecture"])
    if backend == "onnx" and exported:
        verify_file(path, config, "model.safetensors", "model_sha256")
        if not (path / "model.onnx").is_file():
            raise PolicyError(f"{path}: no model.onnx; export it with `{EXPORT_COMMAND} {path}` (needs torch)")
        from eat_deploy.policy.onnx_policy import load_onnx_policy

        return load_onnx_policy(path, config)
    require_torch(f"{path}: the torch backend" if backend == "torch" else
                  f"{path}: a windowed {config['kind']} (no ONNX step exists for it)")
    from eat_deploy.policy.sequence import load_torch_policy

    return load_torch_policy(path, config)


for _kind in KINDS:
    register_loader(_kind, load_learned)
