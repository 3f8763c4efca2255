"""``eat-deploy policy export`` and ``eat-deploy policy envelope``.

``export`` writes a checkpoint's ``model.onnx``, the file the torch-free runtime runs.  Loading never
exports: a learned checkpoint without ``model.onnx`` is refused with this command's name, so the export
happens once, on a machine with torch (the ``[train]`` extra), and its hash is recorded in ``config.json``
for every later load to check.

``envelope`` measures where a policy walks over an embodiment grid and (``--write``) stores the box in its
``config.json``: the shapes ``run`` and ``demo`` accept (eat_deploy/learning/envelope.py, docs/embodiment.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from eat_deploy.cli_common import DEFAULT_SEED, Json, Seed
from eat_deploy.errors import UserError
from eat_deploy.paths import check_writable


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    policy_app = typer.Typer(help="Policy checkpoints: the ONNX export the robot runs, the measured envelope.",
                             no_args_is_help=True)
    app.add_typer(policy_app, name="policy")

    @policy_app.callback()
    def _group() -> None:
        """Policy checkpoints: the ONNX export the robot runs, the measured envelope."""

    @policy_app.command("export")
    def export_cmd(
        path: Path = typer.Argument(..., help="checkpoint folder (or a bundled policy's name)"),
        as_json: Json = False,
    ) -> None:
        """(Re)write PATH/model.onnx from its hash-checked weights, check it against torch, record its SHA-256."""
        from eat_deploy.control.setup import check_policy_files
        from eat_deploy.policy.sequence import export_checkpoint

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

    @policy_app.command("envelope")
    def envelope_cmd(
        policy: str = typer.Option(..., "--policy", help="bundled name or checkpoint folder"),
        torsos: str = typer.Option(None, help="torso values of the grid (m); default 0.175,0.2,0.25,0.3,0.35,0.4,"
                                   "0.425: paper80's and one step outside at each end"),
        tibias: str = typer.Option(None, help="tibia values of the grid, front and hind (m); default 0.15,0.175,"
                                   "0.195,0.2,0.25,0.3: paper80's, the off-grid 0.175 and the stock 0.195"),
        fronts: str = typer.Option(None, help="front tibia values instead of --tibias (m)"),
        hinds: str = typer.Option(None, help="hind tibia values instead of --tibias (m)"),
        setting: str = typer.Option("nominal", help="nominal (the twin run and demo face) or clean (eval's, with "
                                    "the training randomisation)"),
        agents: int = typer.Option(4, min=1, help="robots per cell and trial"),
        trials: int = typer.Option(1, min=1),
        seconds: float = typer.Option(10.0, help="episode length (s)"),
        seed: Seed = DEFAULT_SEED,
        threads: int = typer.Option(1, "--threads", min=1, help="physics threads (torch runs on one)"),
        contain: str = typer.Option("0.30,0.195,0.195", help="T,F,H the box must contain when it can (m)"),
        write: bool = typer.Option(False, "--write", help="store the box in the policy's config.json"),
        out: Path = typer.Option(None, "--out", help="folder for envelope.json and envelope.png"),
        as_json: Json = False,
    ) -> None:
        """Measure the fall rate per cell of a grid; print the largest passing box (--write: into config.json)."""
        import shlex
        import sys

        import torch

        from eat_deploy.control.setup import check_policy_files, parse_embodiment
        from eat_deploy.learning import envelope as env
        from eat_deploy.learning.evaluate import write_result

        folder = check_policy_files(policy)
        if write:
            check_writable(folder / "config.json", "policy config")
        if out is not None:
            check_writable(out, "envelope folder", folder=True)
        keep = parse_embodiment(contain)
        tib = _parse_floats(tibias, "--tibias") if tibias else env.TIBIAS
        shapes = env.product_grid(_parse_floats(torsos, "--torsos") if torsos else env.TORSOS,
                                  _parse_floats(fronts, "--fronts") if fronts else tib,
                                  _parse_floats(hinds, "--hinds") if hinds else tib)
        torch.set_num_threads(1)  # a batch of robots per call: more threads only contend for the cores
        res = env.measure(policy, shapes, setting=setting, agents=agents, trials=trials, seconds=seconds,
                          seed=seed, nthread=threads)
        box = env.largest_box(env.rates_of(res), contain=keep)
        command = "eat-deploy " + " ".join(shlex.quote(a) for a in _measuring_args(sys.argv[1:]))
        record = env.envelope_record(res, box, command)
        res["envelope"] = record
        if out is not None:
            res["png"] = write_result(res, out, "envelope", lambda r: env.plot(r, box, out / "envelope.png"))["png"]
        if write:
            env.write_envelope(folder / "config.json", record)
        if as_json:
            print(json.dumps(res))
            return
        print(env.table(res, box))
        where = "no cell passes" if box is None else f"box {list(box.low)} - {list(box.high)}"
        print(f"{res['policy']}: {record['cells_passing']}/{record['cells']} cells at or below "
              f"{env.TARGET_FALL_RATE:.0%} falls ({setting}, {res['protocol']['episodes_per_cell']} episodes x "
              f"{seconds:g} s); {where}; {res['wall_s']:.0f} s"
              + (f"; written to {folder / 'config.json'}" if write else ""))


def _parse_floats(text: str, option: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values:
        raise UserError(f"{option} must be comma-separated lengths in metres, got {text!r}")
    return values


def _measuring_args(argv: list[str]) -> list[str]:
    """The arguments that decide the measurement: ``--out DIR`` and ``--json`` only say where it goes."""
    keep, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--out":
            skip = True
        elif not (a.startswith("--out=") or a == "--json"):
            keep.append(a)
    return keep
