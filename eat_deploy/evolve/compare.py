"""``eat-deploy evolve compare``: the same optimiser with several policies (twin, unattended).

One resumable twin session per policy and seed under ``OUT/<policy>/seed<S>/``; the result is
one curve per policy (best so far against the trial number), ``compare.json``, ``compare.md``,
and optionally the same table and plot inside a markdown file, between its own markers.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

#: marker tag of the block `evolve compare --results-md` owns (inside the Evolution section when there is one)
COMPARE_TAG = "evolution-compare"


def run_compare(policies: list[str], out: Path, *, seeds: list[int], iterations: int, initial_points: int,
                step_height: float, step_distance: float, max_seconds: float, repeats: int,
                catalogue: Path | None, console) -> dict:
    """Run (or resume) every session of the study; the summary (``compare.json``'s content)."""
    from eat_deploy.evolve import report
    from eat_deploy.evolve.resume import open_session
    from eat_deploy.evolve.runners import check_fingerprint, twin_runner
    from eat_deploy.evolve.wizard import Wizard

    summary: dict = {"iterations": iterations, "seeds": seeds, "step_height": step_height, "repeats": repeats,
                     "step_distance": step_distance, "policies": {}}
    for name in policies:
        runs = []
        for sd in seeds:
            d = out / Path(name).name / f"seed{sd}"
            s = open_session(d, twin=True, policy=name, seed=sd, iterations=iterations,
                             initial_points=initial_points, catalogue=catalogue, step_height=step_height,
                             step_distance=step_distance, max_seconds=max_seconds, repeats=repeats)
            Wizard(s, console, twin_runner=twin_runner(name, s.config.trial), auto=True, quiet=True,
                   trial_extra={"policy": check_fingerprint(s, console)}).run()
            st = s.status()
            runs.append({"seed": sd, "session": str(d), "best": st["best"], "curve": report.best_so_far(st),
                         "trials_to_cap": st["trials_to_cap"]})
        summary["policies"][Path(name).name] = runs
    return summary


def write_compare(summary: dict, out: Path, plot: Path | None, results_md: Path | None) -> str:
    """The plot, ``compare.json``, ``compare.md`` (and the ``--results-md`` block); the markdown."""
    from eat_deploy.evolve import report

    out.mkdir(parents=True, exist_ok=True)
    curves = {label: [r["curve"] for r in runs] for label, runs in summary["policies"].items()}
    repeats = summary.get("repeats", 1)
    png = report.plot_compare(curves, plot or out / "compare.png",
                              title=f"Evolution on a {summary['step_height'] * 100:g} cm step"
                              + (f" (mean of {repeats} episodes per trial)" if repeats > 1 else ""))
    md = compare_markdown(summary, png, results_md)
    (out / "compare.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "compare.md").write_text(md)
    if results_md is not None:
        has_section = results_md.exists() and "<!-- evolution:begin" in results_md.read_text()
        update_results_section(results_md, md if has_section else "## Evolution\n\n" + md, tag=COMPARE_TAG)
    return md


def compare_markdown(summary: dict, png: Path, results_md: Path | None) -> str:
    """The study's table and plot as markdown (the plot linked relative to ``results_md``)."""
    rel = os.path.relpath(png, results_md.parent) if results_md is not None else png.name
    lines = ["### Policies under the same optimiser (`eat-deploy evolve compare`)", "",
             f"Twin rehearsal of the morphology evolution (`eat-deploy evolve compare`): step down "
             f"{summary['step_height'] * 100:g} cm, {summary['iterations']} trials per session, optimiser seeds "
             f"{', '.join(map(str, summary['seeds']))}; score = distance past the edge, capped at 1.5 m"
             + (f", mean of {summary['repeats']} episodes per trial" if summary.get("repeats", 1) > 1 else "")
             + " (docs/evolution.md).", "",
             "| policy | seed | best (m) | best embodiment (T, F, H) | trials to reach the cap |",
             "|---|---|---|---|---|"]
    for name, runs in summary["policies"].items():
        for r in runs:
            b = r["best"]
            best = f"{b['result_m']:.2f}" if b else "-"
            emb = ", ".join(f"{v:.2f}" for v in b["embodiment"]) if b else "-"
            lines.append(f"| {name} | {r['seed']} | {best} | {emb} | {r['trials_to_cap'] or 'not reached'} |")
    lines += ["", f"![evolution curves]({rel})", ""]
    return "\n".join(lines)


def update_results_section(path: Path, section: str, tag: str = "evolution") -> None:
    """Write ``section`` between the ``tag`` markers in ``path``; nothing outside them changes.

    Without those markers, a ``evolution-compare`` block goes at the end of the Evolution section
    (before its end marker) when there is one, anything else is appended to the file.
    """
    text = path.read_text() if path.exists() else ""
    note = " (written by eat-deploy evolve compare --results-md)" if tag == COMPARE_TAG else ""
    block = f"<!-- {tag}:begin{note} -->\n{section.rstrip()}\n<!-- {tag}:end -->\n"
    found = re.search(rf"<!-- {re.escape(tag)}:begin[^>]*-->.*?<!-- {re.escape(tag)}:end -->\n?", text, re.S)
    outer = "<!-- evolution:end -->"
    if found:
        text = text[:found.start()] + block + text[found.end():]
    elif tag != "evolution" and outer in text:
        i = text.index(outer)
        text = text[:i] + "\n" + block + text[i:]
    else:
        text = text + ("\n" if text and not text.endswith("\n") else "") + ("\n" if text else "") + block
    path.write_text(text)
