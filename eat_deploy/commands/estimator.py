"""``eat-deploy bench estimator``: the own velocity estimate against the twin's ground truth, row by row.

Library: :mod:`eat_deploy.bench.estimator`.  Exit codes: USAGE (2), ERROR (1: a row measured nothing, in one
line), else OK (0, also when a target is missed: the JSON's ``targets_met`` and ``missed`` say which).
"""

from __future__ import annotations

import json
import sys
from typing import Annotated

import typer

from eat_deploy.cli_common import Json, Seed
from eat_deploy.errors import UserError
from eat_deploy.exit_codes import ExitCode


def bench_estimator(
    json_out: Json = False,
    rows: Annotated[str | None, typer.Option(
        "--rows", help="Comma-separated rows to run (default: all): standing, walk-eat, walk-v2-0.3, walk-v2-0.5, "
        "walk-v2-1, turning, pushed, gap:KEY=VALUE (the gap suite's perturbations; they bring walk-eat along).")]
    = None,
    seconds: Annotated[float, typer.Option(help="Seconds under the policy per row (s); the first 0.5 s are left "
                                           "out.")] = 6.0,
    seed: Seed = 0,
) -> None:
    """The own velocity estimate against the twin's ground truth, row by row (memq://, never the network).

    Per row (standing, walking, turning, pushed, the gap suite's perturbations): the error of vx and vy, the
    trusted-foot agreement and the cost per update, each against the targets of issue 22 (docs/performance.md).
    """
    from eat_deploy.bench.estimator import ROW_NAMES, measure, measured_nothing

    if not (seconds > 0.5):
        raise UserError("--seconds must be above 0.5 (the first 0.5 s under the policy are left out)")
    names = _split_rows(rows, ROW_NAMES) if rows is not None else None
    progress = None if json_out else (lambda name: print(f"row {name} ...", file=sys.stderr, flush=True))
    result = measure(names, seconds=seconds, seed=seed, progress=progress)
    for row in result["rows"]:
        why = measured_nothing(row)
        if why is not None:
            raise UserError(f"bench estimator measured nothing in row {row['row']}: {why}", ExitCode.ERROR)
    if json_out:
        print(json.dumps(result), flush=True)
        return
    _print_table(result)


def _split_rows(text: str, known: tuple[str, ...]) -> list[str]:
    """``--rows`` names; a gap row's own commas (``gap:payload_kg=1,payload_x_m=0.1``) stay in it."""
    out: list[str] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        if out and out[-1].startswith("gap:") and "=" in part and not part.startswith("gap:") and part not in known:
            out[-1] += "," + part
        else:
            out.append(part)
    if not out:
        raise UserError("--rows: give at least one row name")
    return out


def _print_table(result: dict) -> None:
    cols = ("vx_mean", "vx_rms", "vx_p99_abs", "vy_mean", "vy_rms", "trusted_agreement", "contact_agreement",
            "cost_p50_us", "cost_p99_us")
    heads = ("vx mean", "vx rms", "vx p99", "vy mean", "vy rms", "trusted", "contact", "µs p50", "µs p99")
    print(f"{'row':36} " + " ".join(f"{h:>8}" for h in heads) + "  pass")
    for r in result["rows"]:
        cells = " ".join(f"{r[c]:>8.3f}" if isinstance(r.get(c), float) else f"{'-':>8}" for c in cols)
        missed = [k for k, v in r.get("targets", {}).items() if not v["met"]]
        print(f"{r['row']:36} {cells}  {'yes' if r.get('pass') else 'no: ' + ', '.join(missed)}")
    print(f"targets met: {'yes' if result['targets_met'] else 'no'} ({result['wall_s']} s, {result['machine']})")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    bench_app.command("estimator")(bench_estimator)
