"""``eat-deploy policy export``: write a checkpoint's ``model.onnx``, the file the torch-free runtime runs.

Loading never exports: a learned checkpoint without ``model.onnx`` is refused with this command's
name, so the export happens once, on a machine with torch (the ``[train]`` extra), and its hash
is recorded in ``config.json`` for every later load to check.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from eat_deploy.cli_common import Json
from eat_deploy.paths import check_writable


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    policy_app = typer.Typer(help="Policy checkpoints: the ONNX export the robot runs.", no_args_is_help=True)
    app.add_typer(policy_app, name="policy")

    @policy_app.callback()
    def _group() -> None:
        """Policy checkpoints: the ONNX export the robot runs."""

    @policy_app.command("export")
    def export_cmd(
        path: Path = typer.Argument(..., help="checkpoint folder (or a bundled policy's name)"),
        as_json: Json = False,
    ) -> None:
        """(Re)write PATH/model.onnx from its hash-checked weights, check it against torch, record its SHA-256."""
        from eat_deploy.control.setup import check_policy_files
        from eat_deploy.policy.export import export_checkpoint

        folder = check_policy_files(path)
        check_writable(folder / "model.onnx", "ONNX export")
        check_writable(folder / "config.json", "policy config")
        res = export_checkpoint(path)
        if as_json:
            print(json.dumps(res))
        else:
            state = "unchanged" if res["unchanged"] else ("replaced" if res["replaced"] else "written")
            print(f"{res['path']}/model.onnx {state} (sha256 {res['onnx_sha256'][:12]}..., max abs diff to torch "
                  f"{res['max_abs_diff']:.1e})")
