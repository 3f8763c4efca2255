"""``eat-deploy train | eval | report`` and ``eat-deploy bench policy``: the EAT learning pipeline."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from eat_deploy.cli_common import DEFAULT_SEED, DEFAULT_THREADS, Command, Json, Seed, Threads, parse_command, resumable
from eat_deploy.errors import UserError
from eat_deploy.paths import check_writable
from eat_deploy.resume import resume_command


def _threads(n: int) -> None:
    """torch's thread count (0 leaves torch's own default)."""
    import torch

    if n:
        torch.set_num_threads(n)


def _positive_ints(text: str, option: str, what: str, count: int | None = None) -> list[int]:
    """A comma-separated list of positive integers (``count`` of them when given), or a one-line UserError."""
    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        vals = None
    if vals is None or (count is not None and len(vals) != count) or any(v < 1 for v in vals):
        raise UserError(f"{option} must be {what} (positive integers), got {text!r}")
    return vals


def _emb_noise(text: str) -> float | list[float]:
    """``--emb-noise``: one sigma for all of e, or three (torso, front tibia, hind tibia), in metres."""
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (1, 3) or any(not 0.0 <= v < 0.1 for v in vals):
        raise UserError(f"--emb-noise must be one sigma or torso,front,hind sigmas in [0, 0.1) m, got {text!r}")
    return vals[0] if len(vals) == 1 else vals


def _gap_eval(policies: list[str], perturb: list[str] | None, suite: str | None, embodiment: str, *, trials: int,
              seconds: float, seed: int, allow_extrapolation: bool, command, out: Path | None, as_json: bool) -> None:
    """``eval --perturb / --suite``: the reality-gap evaluation in the twin (eat_deploy.learning.gap)."""
    from eat_deploy.control.setup import parse_embodiment
    from eat_deploy.learning.gap import evaluate_gap, perturbations, write_gap_outputs

    perts = perturbations(perturb, suite)  # parsed before anything runs: a bad key is one line, exit 2
    e = parse_embodiment(embodiment)
    res = evaluate_gap(policies, perts, e, trials=trials, seconds=seconds, seed=seed,
                       allow_extrapolation=allow_extrapolation, command=command, suite=suite,
                       progress=sys.stderr.isatty(), log=lambda m: print(m, file=sys.stderr, flush=True))
    if out is not None:
        res["outputs"] = write_gap_outputs(res, out)
        print(f"wrote {res['outputs']['json']} and {res['outputs']['png']}", file=sys.stderr)
    if as_json:
        print(json.dumps(res))
        return
    for name, p in res["policies"].items():
        for label, c in p["cells"].items():
            share = f"{100 * c['of_nominal']:4.0f} %" if c.get("of_nominal") is not None else "      "
            verdict = "" if "pass" not in c else ("  ok" if c["pass"] else "  MISS")
            print(f"{name:12s} {label:32s} dist {c['distance_m']:5.2f} m {share}  falls {c['fall_rate']:.2f}{verdict}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    @app.command("train")
    def train_cmd(
        model: str = typer.Option("eat", help="eat | transformer | eabc"),
        data: Path = typer.Option(..., "--data", help="expert dataset (.h5, from eat-deploy collect)"),
        out: Path = typer.Option(..., "--out", help="checkpoint folder (config.json + model.safetensors)"),
        horizon: int = typer.Option(20, help="H: timesteps of context (sequence models)"),
        mode: str = typer.Option("banded", help="banded (exact rolling cache) | windowed (re-encode last H)"),
        context: int = typer.Option(0, help="steps per training window (0: H windowed, 2H banded)"),
        steps: int = typer.Option(3000, help="gradient steps"),
        minutes: float = typer.Option(0.0, help="wall-clock budget; stops and saves when reached (0: none)"),
        batch_size: int = typer.Option(64, help="windows per step and rank (EABC: x32 single steps)"),
        lr: float = typer.Option(3e-4),
        warmup: int = typer.Option(200),
        d_model: int = typer.Option(128, "--width", help="embedding width"),
        layers: int = typer.Option(3),
        heads: int = typer.Option(1),
        mlp_ratio: int = typer.Option(4, help="MLP width of a block, in units of --width"),
        init_from: str = typer.Option("", help="warm start: a trained checkpoint (name or path) of the same kind, "
                                      "cut down to --layers / --mlp-ratio, then fine-tuned"),
        dropout: float = typer.Option(0.0),
        hidden: str = typer.Option("512,512,256", help="EABC hidden layers"),
        shapes: str = typer.Option("", help="train only on these shapes of the dataset (ld8, 'T,F,H;...')"),
        max_trajectories: int = typer.Option(0, help="use at most this many trajectories per shape"),
        seed: Seed = DEFAULT_SEED,
        emb_noise: str = typer.Option("0", help="embodiment jitter in metres added to e per window: one sigma, "
                                      "or torso,front,hind (0: off)"),
        save_every: int = typer.Option(250),
        threads: int = typer.Option(0, "--threads", min=0, help="torch threads per process (0: torch's own "
                                    "default, which follows OMP_NUM_THREADS: torchrun sets it per rank, so DDP "
                                    "ranks do not oversubscribe the cores; else one thread per core)"),
        device: str = typer.Option("auto", help="auto (CUDA when present) | cpu | cuda"),
        resume: bool = typer.Option(False, help="continue from the checkpoint in --out"),
        overwrite: bool = typer.Option(False, help="start over even if --out holds a checkpoint"),
        as_json: Json = False,
    ) -> None:
        """Train EAT, the vanilla Transformer or EABC on an expert dataset (torchrun for DDP)."""
        from eat_deploy.learning.train import TrainConfig, train

        check_writable(out, "checkpoint folder", folder=True)
        if (out / "train_state.json").exists() and not (resume or overwrite):
            raise UserError(f"{out} already holds a training run: pass --resume to continue or --overwrite")
        if overwrite and out.exists():
            for f in ("config.json", "model.safetensors", "model.onnx", "train_state.json",
                      "train_state.safetensors", "log.jsonl"):
                (out / f).unlink(missing_ok=True)
        hid = _positive_ints(hidden, "--hidden", "comma-separated layer widths")
        noise = _emb_noise(emb_noise)
        cfg = TrainConfig(model=model, horizon=horizon, mode=mode, context=context, d_model=d_model, n_layer=layers,
                          n_head=heads, mlp_ratio=mlp_ratio, dropout=dropout, hidden=hid, batch_size=batch_size,
                          steps=steps, minutes=minutes, lr=lr, warmup=warmup, seed=seed, shapes=shapes,
                          max_trajectories=max_trajectories, save_every=save_every, threads=threads,
                          device=device, emb_noise=noise, init_from=init_from)
        try:
            from eat_deploy.policy.gpt import GPTConfig

            if model != "eabc":
                GPTConfig(horizon=horizon, mode=mode, d_model=d_model, n_layer=layers, n_head=heads,
                          mlp_ratio=mlp_ratio)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        res = train(cfg, data, out, resume=resume, progress=sys.stderr.isatty(),
                    log=lambda m: print(m, file=sys.stderr, flush=True))
        if res["rank"] == 0:
            print(json.dumps(res) if as_json else f"saved {res['out']} after {res['steps']} steps "
                  f"({res['wall_s']} s), loss {res['first_loss']:.4f} -> {res['final_loss']:.4f}")

    @app.command("eval")
    def eval_cmd(
        policy: list[str] = typer.Option(..., "--policy", help="bundled name or checkpoint path (repeatable)"),
        grid: str = typer.Option("paper80", help="paper80 | paper27 | ld8 | val16 | 'T,F,H;T,F,H'"),
        trials: int = typer.Option(3),
        agents: int = typer.Option(4, help="robots per cell and trial"),
        noisy: bool = typer.Option(False, help="double the friction / mass / push randomisation"),
        seconds: float = typer.Option(None, help="episode length (s); default 20 on the grid (1000 steps at "
                                      "50 Hz), 10 in the twin"),
        seed: Seed = DEFAULT_SEED,
        threads: Threads = DEFAULT_THREADS,
        embodiment_input: str = typer.Option(None, help="clamp | raw: how e-conditioned policies see e outside "
                                             "their trained range (default: what each checkpoint says, clamp)"),
        as_json: Json = False,
        out: Path = typer.Option(None, "--out", help="folder for eval.json and heatmap.png (gap.json and gap.png "
                                 "in the twin)"),
        command: Command = None,
        perturb: list[str] = typer.Option(None, "--perturb", help="KEY=VALUE[,KEY=VALUE...]: evaluate in the twin "
                                          "under this perturbation and the nominal twin (repeatable; keys: "
                                          "docs/gap.md)"),
        suite: str = typer.Option(None, "--suite", help="gap: evaluate in the twin under the fixed gap suite "
                                  "(docs/gap.md)"),
        embodiment: str = typer.Option("0.30,0.195,0.195", "--embodiment", help="T,F,H of the twin's robot "
                                       "(with --perturb / --suite)"),
        allow_extrapolation: bool = typer.Option(False, "--allow-extrapolation", help="in the twin, run shapes "
                                                 "outside a policy's embodiment range"),
    ) -> None:
        """Batched rollouts of policies over an embodiment grid: per-cell returns, heatmap, best per cell.

        With --perturb or --suite: the reality-gap evaluation instead, in the twin behind the robot's own
        controller (distance and fall rate per policy and perturbation)."""
        if out is not None:
            check_writable(out, "evaluation folder", folder=True)
        if seconds is not None and seconds <= 0:
            raise UserError("--seconds must be positive")
        _threads(threads)
        if perturb or suite:
            if noisy:
                raise UserError("--noisy is the training env's setting; in the twin give --perturb or --suite only")
            _gap_eval(policy, perturb, suite, embodiment, trials=trials, seconds=seconds or 10.0, seed=seed,
                      allow_extrapolation=allow_extrapolation, command=parse_command(command), out=out,
                      as_json=as_json)
            return
        from eat_deploy.learning.evaluate import evaluate, write_outputs

        seconds = seconds or 20.0
        with resumable(f"eval keeps no partial results; start it again with {resume_command()}"):
            res = evaluate(policy, grid, trials=trials, agents=agents, noisy=noisy, seconds=seconds, seed=seed,
                           nthread=threads, progress=sys.stderr.isatty(), log=lambda m: print(m, file=sys.stderr),
                           embodiment_input=embodiment_input, command=parse_command(command))
        if out is not None:
            res["outputs"] = write_outputs(res, out)
        if as_json:
            print(json.dumps(res))
        else:
            for name, p in res["policies"].items():
                print(f"{name:14s} {p['mean']:7.2f} ± {p['std']:5.2f}  cells>10 {p['cells_above_10']:3d}/"
                      f"{len(res['shapes'])}  best {p.get('best_cells', 0):3d}  dist {p['distance_m']:5.2f} m  "
                      f"falls {p['fall_rate']:.2f}")

    @app.command("report")
    def report_cmd(
        runs: Path = typer.Option(Path("runs/train"), help="folder of training runs (one checkpoint per folder)"),
        out: Path = typer.Option(Path("docs/results.md"), help="results page to write"),
        grid: str = typer.Option("paper80"),
        trials: int = typer.Option(3),
        agents: int = typer.Option(1, help="robots per cell and trial"),
        seconds: float = typer.Option(20.0, help="episode length (s)"),
        threads: Threads = DEFAULT_THREADS,
        only: str = typer.Option("", help="comma-separated method names to evaluate (others: cache only)"),
        force: bool = typer.Option(False, help="re-evaluate even where a cached evaluation matches"),
        as_json: Json = False,
    ) -> None:
        """Evaluate every method and ablation clean and noisy; write docs/results.md with heatmaps."""
        from eat_deploy.learning.report import report

        check_writable(out, "results page")
        _threads(threads)
        res = report(runs, out, grid=grid, trials=trials, agents=agents, seconds=seconds, nthread=threads,
                     only=[s for s in only.split(",") if s], force=force,
                     log=lambda m: print(m, file=sys.stderr, flush=True))
        summary = {"out": str(out), "figures": str(Path(out).parent / "figures"), "methods": list(res["methods"]),
                   "wall_s": res["wall_s"]}
        if as_json:
            print(json.dumps(summary))
        else:
            print(f"wrote {out} ({len(summary['methods'])} methods: {', '.join(summary['methods'])}; figures in "
                  f"{summary['figures']}) in {res['wall_s']} s")

    @bench_app.command("policy")
    def bench_policy_cmd(
        policy: str = typer.Option("eat", help="bundled name or checkpoint path (a banded EAT)"),
        steps: int = typer.Option(1000, help="timed control steps"),
        horizon: int = typer.Option(20, help="H of the untrained stand-in when the policy is missing"),
        architecture: str = typer.Option("", help="WIDTH,LAYERS,MLP_RATIO: time an untrained banded EAT of this "
                                         "size instead of --policy (to size a model for a computer before training)"),
        as_json: Json = False,
    ) -> None:
        """One robot, one thread: ONNX Runtime cached step vs eager re-encoding of the window."""
        from eat_deploy.learning.bench import bench_policy

        arch = None
        if architecture:
            arch = tuple(_positive_ints(architecture, "--architecture", "WIDTH,LAYERS,MLP_RATIO", count=3))
        res = bench_policy(policy, steps=steps, horizon=horizon, architecture=arch)
        print(json.dumps(res) if as_json else "\n".join(f"{k}: {v}" for k, v in res.items()))
