"""``eat-deploy report``: evaluate every method and ablation clean and noisy, write docs/results.md.

Methods are found by name: a training run ``RUNS/<name>/`` (config.json + model.safetensors)
wins over the bundled policy of the same name; a method with neither is listed as missing.
Every evaluation is cached in ``RUNS/../report/<condition>/<name>.json`` (keyed by protocol and
weights' SHA-256): ``--only`` evaluates just the named methods (when not cached), ``--force``
re-evaluates instead of using the cache.
"""

from __future__ import annotations

import json
import shlex
import time
from pathlib import Path

#: (name, label, role) in the paper's table order; role "method" rows compete for best-per-cell
METHODS = [
    ("eat", "EAT", "method"),
    ("transformer", "Transformer", "method"),
    ("eabc", "EABC", "method"),
    ("ppo-single", "PPO (single, stock shape)", "method"),
    ("eat-banded", "EAT, banded mask + rolling cache, H=20, 24-min run", "ablation"),
    ("eat-windowed", "EAT, windowed (paper / DT), H=20, 16-min run", "ablation"),
    ("eat-h1", "EAT, H=1 (no history)", "ablation"),
    ("eat-ld", "EAT trained on LD (8 shapes)", "ablation"),
    ("eat-ld5k", "EAT trained on LD-5k (8 shapes, 5x data)", "ablation"),
    ("eat-ld10k", "EAT trained on LD-10k (8 shapes, 10x data)", "ablation"),
    ("eat-large", "EAT before the cut: width 128, 3 blocks, 4x MLP (eat is cut from it)", "ablation"),
    ("eat-small-a", "EAT cut to 2 blocks and a 2x MLP (the other cut tried)", "ablation"),
    ("transformer-large", "Transformer before the cut: 3 blocks (transformer is cut from it)", "ablation"),
    ("eat-no-jitter", "EAT without embodiment jitter (the paper's recipe)", "ablation"),
    ("eat-raw-e", "EAT with e not clamped to the trained range (extrapolates)", "ablation"),
    ("eabc-clamped-e", "EABC with e clamped to the trained range", "ablation"),
    ("eabc-jitter", "EABC trained with embodiment jitter (σ 3 / 2 / 2 cm), not in the paper", "ablation"),
    ("study-full", "Same-recipe study: EAT, 12 min with jitter", "ablation"),
    ("study-h1", "Same-recipe study: H = 1, 12 min with jitter", "ablation"),
    ("study-ld5k", "Same-recipe study: LD-5k, 12 min with jitter", "ablation"),
]
#: (ablation, reference) pairs the targets compare: the paper's ablations against the bundled EAT, and the
#: same-recipe study's against its own full-data run
ABLATION_PAIRS = [("eat-h1", "eat"), ("eat-ld", "eat"), ("eat-ld5k", "eat"), ("eat-ld10k", "eat"),
                  ("study-h1", "study-full"), ("study-ld5k", "study-full")]
#: rows that evaluate another method's weights with e presented the other way: name -> (method, embodiment_input)
VARIANTS = {"eat-raw-e": ("eat", "raw"), "eabc-clamped-e": ("eabc", "clamp")}
CONDITIONS = ("clean", "noisy")
#: methods whose evaluation is too costly for the full protocol on 2 cores: at most this many trials
#: (windowed H=20 re-encodes 60 tokens per robot and step: ~20x the banded step's cost)
MAX_TRIALS = {"eat-windowed": 1}


def find(name: str, runs: Path) -> str | None:
    from eat_deploy.policy.base import BUNDLED_DIR

    if name in VARIANTS:
        return find(VARIANTS[name][0], runs)
    if (runs / name / "config.json").is_file() and (runs / name / "model.safetensors").is_file():
        return str(runs / name)
    if (BUNDLED_DIR / name / "config.json").is_file():
        return name
    return None


def _e_input(name: str, spec: str) -> str | None:
    """How the row's policy sees e (``clamp``/``raw``), None when it has no trained range or ignores e."""
    from eat_deploy.learning.evaluate import embodiment_input_of
    from eat_deploy.policy.base import load_policy

    return embodiment_input_of(load_policy(spec, backend="torch"), VARIANTS.get(name, (None, None))[1])


def _model_sha(spec: str) -> str | None:
    from eat_deploy.policy.base import resolve
    from eat_deploy.policy.sequence import _sha256

    f = resolve(spec) / "model.safetensors"
    return _sha256(f) if f.is_file() else None


def train_command(cfg_json: dict) -> str:
    t = cfg_json.get("training", {})
    c = t.get("config", {})
    if not c:
        return "(no training record)"
    if t.get("lineage"):  # a run resumed in stages with different settings: every stage's command
        return "; then ".join(f"{s['command']} (steps {s['steps'][0]}-{s['steps'][1]})" for s in t["lineage"])
    parts = [f"eat-deploy train --model {c['model']} --data {shlex.quote(str(t.get('data')))}"]
    if c["model"] != "eabc":
        parts.append(f"--horizon {c['horizon']} --mode {c['mode']} --width {c['d_model']} --layers {c['n_layer']} "
                     f"--heads {c['n_head']}")
        if c.get("mlp_ratio", 4) != 4:
            parts.append(f"--mlp-ratio {c['mlp_ratio']}")
        if c.get("init_from"):
            parts.append(f"--init-from {shlex.quote(c['init_from'])}")
    else:
        parts.append(f"--hidden {','.join(map(str, c['hidden']))}")
    parts.append(f"--steps {c['steps']} --batch-size {c['batch_size']} --lr {c['lr']} --seed {c['seed']}")
    if c.get("minutes"):
        parts.append(f"--minutes {c['minutes']}")
    if c.get("threads"):
        parts.append(f"--threads {c['threads']}")
    if c.get("context"):
        parts.append(f"--context {c['context']}")
    if c.get("warmup") != 200:
        parts.append(f"--warmup {c['warmup']}")
    if c.get("shapes"):
        parts.append(f"--shapes {shlex.quote(c['shapes'])}")
    if c.get("max_trajectories"):
        parts.append(f"--max-trajectories {c['max_trajectories']}")
    if c.get("emb_noise"):
        noise = c["emb_noise"]
        parts.append(f"--emb-noise {','.join(map(str, noise)) if isinstance(noise, list) else noise}")
    if t.get("world_size", 1) > 1:
        parts.insert(0, f"torchrun --nproc_per_node {t['world_size']} -m eat_deploy.cli")
        parts[1] = parts[1].replace("eat-deploy ", "")
    return " ".join(parts) + " --out DIR"


def report(runs: Path, out: Path, *, grid: str = "paper80", trials: int = 3, agents: int = 2, seconds: float = 20.0,
           nthread: int = 2, only: list[str] | None = None, force: bool = False, log=print) -> dict:
    from eat_deploy.learning.evaluate import evaluate, heatmap, mark_best

    t_start = time.time()
    runs = Path(runs)
    cache = runs.parent / "report"
    out = Path(out)
    fig_dir = out.parent / "figures"
    found = {name: find(name, runs) for name, _, _ in METHODS}
    sha = {name: _model_sha(spec) for name, spec in found.items() if spec}
    e_in = {name: _e_input(name, spec) for name, spec in found.items() if spec}
    # evaluate runs before the bundled copies of them, so a bundled copy reuses its run's result
    order = sorted(METHODS, key=lambda m: found[m[0]] is not None and not Path(found[m[0]]).is_absolute()
                   and "/" not in found[m[0]])
    results: dict[str, dict] = {c: {} for c in CONDITIONS}
    for cond in CONDITIONS:
        (cache / cond).mkdir(parents=True, exist_ok=True)
        for name, _, _ in order:
            spec = found[name]
            if spec is None:
                continue
            f = cache / cond / f"{name}.json"
            n_trials = min(trials, MAX_TRIALS.get(name, trials))
            fresh = force and (not only or name in only)
            key = (grid, n_trials, agents, seconds)
            twin = next((o for o, r in results[cond].items() if sha.get(o) == sha[name] and sha[name]
                         and e_in[o] == e_in[name]
                         and (r["grid"], r["trials"], r["agents"], r["seconds"]) == key), None)
            if twin is not None and not fresh:
                results[cond][name] = {**results[cond][twin], "spec": spec, "same_as": twin}
                f.write_text(json.dumps(results[cond][name]) + "\n")
                continue
            if f.is_file() and not fresh:
                r = json.loads(f.read_text())
                if (r.get("grid"), r.get("trials"), r.get("agents"), r.get("seconds"), r.get("spec")) == (
                        *key, spec) and r.get("sha") == sha[name] and r["policy"].get("embodiment_input") == e_in[name]:
                    results[cond][name] = r
                    continue
            if only and name not in only:
                continue
            log(f"[{cond}] evaluating {name} ({spec}) on {grid}: {n_trials} trial(s) x {agents} agents")
            r = evaluate([spec], grid, trials=n_trials, agents=agents, noisy=cond == "noisy", seconds=seconds,
                         nthread=nthread, log=log, embodiment_input=VARIANTS.get(name, (None, None))[1])
            p = next(iter(r["policies"].values()))
            rec = {"grid": grid, "trials": n_trials, "agents": agents, "seconds": seconds, "spec": spec,
                   "sha": sha[name], "shapes": r["shapes"], "policy": p}
            f.write_text(json.dumps(rec) + "\n")
            results[cond][name] = rec
    # combined views: best per cell among the four methods
    combined = {}
    for cond in CONDITIONS:
        main = {n: results[cond][n]["policy"] for n, _, role in METHODS if role == "method" and n in results[cond]}
        if not main:
            continue
        shapes = next(iter(results[cond].values()))["shapes"]
        comb = {"grid": grid, "shapes": shapes, "trials": trials, "agents": agents, "noisy": cond == "noisy",
                "policies": {n: dict(p) for n, p in main.items()}}
        mark_best(comb)
        combined[cond] = comb
        heatmap(comb, fig_dir / f"results_{cond}.png")
        abl = {n: results[cond][n]["policy"] for n, _, role in METHODS if role == "ablation" and n in results[cond]}
        if abl:
            ab = {"grid": grid, "shapes": shapes, "trials": trials, "agents": agents, "noisy": cond == "noisy",
                  "policies": {n: dict(p) for n, p in abl.items()}}
            mark_best(ab)
            heatmap(ab, fig_dir / f"ablations_{cond}.png")
    wall = time.time() - t_start
    write_markdown(out, runs, found, results, combined, grid=grid, trials=trials, agents=agents, seconds=seconds,
                   wall=wall)
    return {"methods": [n for n in found if found[n]], "wall_s": round(wall, 1), "results": results}


def _fmt(p: dict | None) -> str:
    return "n/a" if p is None else f"{p['mean']:.2f} ± {p['std']:.2f}"


def write_markdown(out: Path, runs: Path, found: dict, results: dict, combined: dict, *, grid: str, trials: int,
                   agents: int, seconds: float, wall: float) -> None:
    from eat_deploy.policy.base import resolve

    n_cells = len(next(iter(results["clean"].values()))["shapes"]) if results["clean"] else 0
    lines = [
        "# Results: EAT and baselines in the MuJoCo twin",
        "",
        "Written by `eat-deploy report` "
        f"(`--grid {grid} --trials {trials} --agents {agents}`) on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}."
        " Every number below was measured by that command (for the committed file: on a 2-core x86_64 VM, "
        "24 GiB, no GPU, Python 3.11); nothing is copied from the paper.",
        "",
        f"Protocol: {grid} ({n_cells} embodiments), {trials} trial(s) x {agents} agent(s) per embodiment, "
        f"first episode of each agent, {seconds:g} s ({int(seconds / 0.02)} policy steps at 50 Hz). "
        "Return = the legged_gym reward of `sim_twin.env` summed over the episode "
        "(same scale as the paper's Fig. 4, whose best cells are ~20). "
        "**clean** = the training distribution of the datasets (legged_gym friction, added mass and push "
        "randomisation, observation noise); **noisy** = those amplitudes doubled (the paper's noisy setting). "
        "± is the standard deviation over trials of the grid average (over agents when there is one trial).",
        "",
        "## Table (the paper's Table I layout)",
        "",
        "| method | clean | noisy | cells > 10 (clean / noisy) | best cells among the 4 methods (clean / noisy) "
        "| distance [m] (clean) | fall rate (clean / noisy) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, label, role in METHODS:
        pc = results["clean"].get(name, {}).get("policy")
        pn = results["noisy"].get(name, {}).get("policy")
        if pc is None and pn is None:
            lines.append(f"| {label} (`{name}`) | not available | not available | | | | |")
            continue
        best_c = combined.get("clean", {}).get("policies", {}).get(name, {}).get("best_cells", "")
        best_n = combined.get("noisy", {}).get("policies", {}).get(name, {}).get("best_cells", "")
        best = f"{best_c} / {best_n}" if role == "method" else "(ablation)"
        lines.append(f"| {label} (`{name}`) | {_fmt(pc)} | {_fmt(pn)} | "
                     f"{pc['cells_above_10'] if pc else '-'} / {pn['cells_above_10'] if pn else '-'} | {best} | "
                     f"{pc['distance_m'] if pc else '-'} | {pc['fall_rate'] if pc else '-'} / "
                     f"{pn['fall_rate'] if pn else '-'} |")
    lines += ["", "Paper (Isaac Gym, 1000 agents x 3 trials, their experts): EAT 18.87 ± 0.52 / 18.61 ± 0.13, "
              "EABC 3.8 ± 0.9 / 2.18 ± 1.32, Transformer 13.32 ± 1.37 / 13.49 ± 1.38, PPO 16.53 ± 0.57 / "
              "14.26 ± 1.01, H=1 15.06 ± 0.53, LD 13.54, LD-5k 14.19, LD-10k 15.32. Our twin, experts and "
              "datasets differ, so only the ordering is comparable.", ""]
    # targets
    eat_c = results["clean"].get("eat", {}).get("policy")
    eat_n = results["noisy"].get("eat", {}).get("policy")
    lines += ["## Targets", ""]
    if eat_c:
        for cond, pe in (("clean", eat_c), ("noisy", eat_n)):
            if pe is None:
                continue
            others = {n: results[cond][n]["policy"]["mean"] for n, _, r in METHODS
                      if r == "method" and n != "eat" and n in results[cond]}
            beaten = [n for n, m in others.items() if pe["mean"] > m]
            lost = [n for n, m in others.items() if pe["mean"] <= m]
            lines.append(f"- {cond}: EAT {pe['mean']:.2f} beats {', '.join(beaten) or 'none'}"
                         + (f"; does **not** beat {', '.join(lost)}" if lost else "") + ".")
        lines.append(f"- EAT return > 10 in {eat_c['cells_above_10']} / {n_cells} cells (target >= 70 of 80)"
                     + (" — met." if eat_c["cells_above_10"] >= 70 else " — **not met**."))
        for cond in CONDITIONS:
            best = {n: p.get("best_cells", 0) for n, p in combined.get(cond, {}).get("policies", {}).items()}
            if "eat" not in best:
                continue
            rival = max((n for n in best if n != "eat"), key=best.get, default=None)
            verdict = ("a majority" if best["eat"] > n_cells / 2 else
                       "the most of any method, not a majority" if rival is None or best["eat"] > best[rival] else
                       f"**not the most** ({rival}: {best[rival]})")
            lines.append(f"- {cond}: EAT best in {best['eat']} / {n_cells} cells among the four methods: {verdict}.")
        for ab, ref in ABLATION_PAIRS:
            pa, pn = (results[c].get(ab, {}).get("policy") for c in CONDITIONS)
            ra, rn = (results[c].get(ref, {}).get("policy") for c in CONDITIONS)
            if pa and ra:
                below = pa["mean"] < ra["mean"] and (pn is None or rn is None or pn["mean"] < rn["mean"])
                noisy = f", noisy {pn['mean']:.2f} vs {rn['mean']:.2f}" if pn and rn else ""
                lines.append(f"- {ab}: {pa['mean']:.2f} vs {ref} {ra['mean']:.2f} (clean){noisy}: "
                             + (f"below {ref}, as in the paper." if below else f"**not** below {ref}."))
    else:
        lines.append("- EAT was not available: no target can be checked.")
    lines += ["", "## Heatmaps", "",
              "Rows: torso length; columns: front / hind tibia; colour and number: mean return; yellow frame: "
              "the best of the four methods in that cell.", ""]
    for cond in CONDITIONS:
        if cond in combined:
            lines.append(f"![{cond}](figures/results_{cond}.png)")
            lines.append("")
    for cond in CONDITIONS:
        if (out.parent / "figures" / f"ablations_{cond}.png").is_file():
            lines.append(f"Ablations, {cond}: ![ablations {cond}](figures/ablations_{cond}.png)")
            lines.append("")
    lines += ["## How each policy was made", "",
              "| method | source | training command | steps | train wall-clock [s] | data | val loss |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, _, _ in METHODS:
        spec = found.get(name)
        if spec is None:
            lines.append(f"| `{name}` | not trained | | | | | |")
            continue
        cfg = json.loads((resolve(spec) / "config.json").read_text())
        t = cfg.get("training", {})
        if name in VARIANTS:
            lines.append(f"| `{name}` | `{spec}` | the weights of `{VARIANTS[name][0]}`, evaluated with "
                         f"`--embodiment-input {VARIANTS[name][1]}` | | | | |")
            continue
        if cfg.get("kind") == "expert-mlp":
            lines.append(f"| `{name}` | `{spec}` | PPO expert on the stock shape (experts pipeline, see "
                         "docs/experts.md) | | | | |")
            continue
        data = f"{t.get('data_trajectories')} traj / {t.get('data_steps')} steps / {len(t.get('shapes', []))} shapes"
        lines.append(f"| `{name}` | `{spec}` | `{train_command(cfg)}` | {t.get('step')} | {t.get('wall_s')} | {data} "
                     f"| {t.get('val_loss')} |")
    lines += ["", "## Evaluation commands and wall-clock", ""]
    for cond in CONDITIONS:
        for name, _, _ in METHODS:
            r = results[cond].get(name)
            if r:
                noisy = " --noisy" if cond == "noisy" else ""
                noisy += f" --embodiment-input {VARIANTS[name][1]}" if name in VARIANTS else ""
                same = f" (same weights as `{r['same_as']}`, not re-run)" if r.get("same_as") else ""
                lines.append(f"- `eat-deploy eval --policy {r['spec']} --grid {shlex.quote(grid)} --trials "
                             f"{r['trials']} --agents {agents}{noisy} --json`: {r['policy']['wall_s']} s{same}")
    lines += ["", f"Whole report run: {wall:.0f} s (cached evaluations are not re-run).", ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    extra = out.parent / "results-notes.md"
    if extra.is_file():
        lines += ["## Notes", "", extra.read_text().strip(), ""]
    out.write_text("\n".join(lines) + "\n" + _kept_sections(out))


def _kept_sections(out) -> str:
    """Sections other commands own in the same file (``evolve compare`` writes the Evolution one
    between ``<!-- evolution:begin -->`` / ``<!-- evolution:end -->``): carried over verbatim."""
    import re

    if not out.is_file():
        return ""
    text = out.read_text()
    kept = [m.group(0) for m in re.finditer(r"<!-- (\w+):begin -->.*?<!-- \1:end -->", text, re.S)]
    return "".join("\n" + block + "\n" for block in kept)
