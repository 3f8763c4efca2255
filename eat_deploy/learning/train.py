"""Supervised training of EAT, the vanilla Transformer and EABC on expert datasets.

MSE on the expert actions (in units of the dataset's per-joint action std), AdamW, linear
warm-up then cosine decay, gradient clipping, everything seeded.  Sequence models see windows
ending at a uniformly drawn step of a length-weighted trajectory, left-padded at the episode
start (so the windows look exactly like the first steps of a rollout); banded models see
windows of ``context`` >= H steps so that the band, not the window edge, limits attention.

Checkpoints: ``DIR/config.json`` + ``DIR/model.safetensors`` are a loadable policy at every
save; ``DIR/train_state.safetensors`` + ``DIR/train_state.json`` hold the optimiser, the step
and the RNG states, and ``--resume`` continues from them.  Multi-process: under ``torchrun``
(``WORLD_SIZE`` > 1) the model is wrapped in DDP (gloo on CPU, NCCL on CUDA), every rank draws
its own batches and rank 0 writes checkpoints and logs.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from eat_deploy.errors import UserError

MODELS = ("eat", "transformer", "eabc")


@dataclass
class TrainConfig:
    model: str = "eat"
    horizon: int = 20
    mode: str = "banded"  # banded | windowed (sequence models)
    context: int = 0  # steps per training window; 0: H (windowed) or 2 H (banded)
    d_model: int = 128
    n_layer: int = 3
    n_head: int = 1
    mlp_ratio: int = 4  # MLP width of a block, in units of d_model
    dropout: float = 0.0
    hidden: list = field(default_factory=lambda: [512, 512, 256])  # EABC
    batch_size: int = 64  # windows (sequence models) or steps (EABC: x 32) per rank
    steps: int = 3000
    minutes: float = 0.0  # wall-clock budget; 0: none
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: int = 200
    min_lr_frac: float = 0.1
    grad_clip: float = 0.25
    #: embodiment jitter [m]: Gaussian noise added to e per training window (0: off, the paper), so that
    #: nearby bodies must mean nearby actions (EAT otherwise interpolates poorly between training shapes;
    #: the bundled EAT used it, docs/model-card.md); one sigma for all of e, or three (torso, front, hind)
    emb_noise: float | list = 0.0
    seed: int = 0
    shapes: str = ""  # keep only these shapes of the dataset (grid name or 'T,F,H;...')
    max_trajectories: int = 0  # per shape; 0: all
    val_fraction: float = 0.05
    save_every: int = 250
    log_every: int = 25
    threads: int = 0  # torch threads; 0: leave torch's default
    device: str = "auto"
    export_onnx: bool = True  # ship model.onnx (what the torch-free runtime runs) with a final checkpoint
    #: warm start: a trained checkpoint (name or path) of the same kind, cut down to this architecture
    #: (fewer blocks, narrower MLP: eat_deploy.learning.shrink); its normalisation is kept
    init_from: str = ""

    def context_len(self) -> int:
        if self.context:
            return max(self.context, self.horizon if self.mode == "windowed" else 1)
        return self.horizon if self.mode == "windowed" else 2 * self.horizon

    def eabc_batch(self) -> int:
        return self.batch_size * 32


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------
class WindowData:
    """A dataset in memory, split by trajectory into train / validation, with window sampling."""

    def __init__(self, path: Path, cfg: TrainConfig) -> None:
        from eat_deploy.data.dataset import open_dataset
        from sim_twin.embodiment import parse_grid

        with open_dataset(path) as ds:
            arrays = {k: ds[k][...] for k in ("observations", "actions", "embodiment")}
            starts, lengths, sids = (ds[k][...] for k in ("traj_start", "traj_length", "traj_shape_id"))
            self.attrs = ds.attrs
            shapes = [tuple(round(x, 4) for x in s) for s in ds.shapes]
        keep = np.ones(len(starts), dtype=bool)
        if cfg.shapes:
            want = {tuple(round(x, 4) for x in e.to_list()) for e in parse_grid(cfg.shapes)}
            have = {i for i, s in enumerate(shapes) if s in want}
            missing = want - set(shapes)
            if missing:
                raise UserError(f"{path}: shapes {sorted(missing)} are not in the dataset")
            keep &= np.isin(sids, sorted(have))
        if cfg.max_trajectories:
            seen: dict[int, int] = {}
            for i, s in enumerate(sids):
                if keep[i]:
                    seen[s] = seen.get(s, 0) + 1
                    keep[i] = seen[s] <= cfg.max_trajectories
        if not keep.any():
            raise UserError(f"{path}: no trajectories left to train on")
        starts, lengths, sids = starts[keep], lengths[keep], sids[keep]
        self.obs = arrays["observations"].astype(np.float32)
        self.act = arrays["actions"].astype(np.float32)
        self.emb = arrays["embodiment"].astype(np.float32)
        rng = np.random.default_rng(12345)
        n_val = int(round(cfg.val_fraction * len(starts))) if len(starts) >= 4 else 0
        order = rng.permutation(len(starts))
        val, tr = order[:n_val], order[n_val:]
        self.train = (starts[tr], lengths[tr])
        self.val = (starts[val], lengths[val]) if n_val else None
        used = np.concatenate([np.arange(s, s + n) for s, n in zip(*self.train, strict=True)])
        self.used_shapes = sorted({shapes[s] for s in sids})
        self.num_steps = int(lengths[tr].sum())
        self.num_trajectories = len(tr)
        o, a = self.obs[used], self.act[used]
        e = np.asarray(self.used_shapes, dtype=np.float32)
        self.norm = {
            "obs_mean": o.mean(0), "obs_std": np.maximum(o.std(0), 1e-2),
            "act_mean": a.mean(0), "act_std": np.maximum(a.std(0), 1e-2),
            "emb_mean": e.mean(0), "emb_std": np.maximum(e.std(0), 1e-2),
        }
        self.emb_range = (e.min(0), e.max(0))

    def sample(self, rng: np.random.Generator, batch: int, length: int, split: str = "train"):
        """(obs, act, emb, timesteps, valid) arrays of ``batch`` windows of ``length`` steps."""
        starts, lengths = self.train if split == "train" else self.val
        p = lengths / lengths.sum()
        j = rng.choice(len(starts), size=batch, p=p)
        end = (rng.random(batch) * lengths[j]).astype(np.int64)  # uniform step of the trajectory
        local = end[:, None] - length + 1 + np.arange(length)[None, :]
        valid = local >= 0
        idx = starts[j][:, None] + np.maximum(local, 0)
        return (self.obs[idx], self.act[idx], self.emb[idx], np.maximum(local, 0), valid)

    def sample_steps(self, rng: np.random.Generator, batch: int, split: str = "train"):
        starts, lengths = self.train if split == "train" else self.val
        p = lengths / lengths.sum()
        j = rng.choice(len(starts), size=batch, p=p)
        idx = starts[j] + (rng.random(batch) * lengths[j]).astype(np.int64)
        return self.obs[idx], self.act[idx], self.emb[idx]


# --------------------------------------------------------------------------------------------
# model + loss
# --------------------------------------------------------------------------------------------
def architecture(cfg: TrainConfig, obs_dim: int) -> dict:
    from sim_twin.policy_io import ACT_DIM

    if cfg.model == "eabc":
        return {"type": "mlp", "obs_dim": obs_dim, "act_dim": ACT_DIM, "emb_dim": 3, "hidden": list(cfg.hidden),
                "activation": "relu", "dropout": cfg.dropout}
    return {"type": "gpt", "obs_dim": obs_dim, "act_dim": ACT_DIM, "emb_dim": 3 if cfg.model == "eat" else 0,
            "horizon": cfg.horizon, "mode": cfg.mode, "d_model": cfg.d_model, "n_layer": cfg.n_layer,
            "n_head": cfg.n_head, "dropout": cfg.dropout, "max_timestep": 1024, "mlp_ratio": cfg.mlp_ratio}


def batch_loss(model, cfg: TrainConfig, data: WindowData, rng, device, split: str = "train"):
    import torch

    raw = model.module if hasattr(model, "module") else model
    if cfg.model == "eabc":
        o, a, e = data.sample_steps(rng, cfg.eabc_batch(), split)
        o, a, e = (torch.from_numpy(x).to(device) for x in (o, a, _jitter(e, cfg, rng, split)))
        pred = model(o, e)
        return (((pred - a) / raw.act_std) ** 2).mean()
    o, a, e, t, v = data.sample(rng, cfg.batch_size, cfg.context_len(), split)
    o, a, e, t, v = window_tensors((o, a, _jitter(e, cfg, rng, split), t, v), cfg, device)
    pred = model(o, a, e, t, v)
    err = (((pred - a) / raw.act_std) ** 2).mean(-1)
    w = v.float()
    return (err * w).sum() / w.sum().clamp(min=1.0)


def window_tensors(window: tuple, cfg: TrainConfig, device="cpu") -> tuple:
    """A sampled window (obs, act, emb, timesteps, valid) as the sequence model's inputs (e only for EAT)."""
    import torch

    o, a, e, t, v = (torch.from_numpy(x).to(device) for x in window)
    return o, a, e if cfg.model == "eat" else None, t, v


def _jitter(e: np.ndarray, cfg: TrainConfig, rng: np.random.Generator, split: str) -> np.ndarray:
    """e plus ``cfg.emb_noise`` Gaussian noise, one draw per window (e is fixed within an episode)."""
    sigma = np.broadcast_to(np.asarray(cfg.emb_noise, dtype=np.float64), (e.shape[-1],))
    if not sigma.any() or split != "train":
        return e
    shape = (e.shape[0], *([1] * (e.ndim - 2)), e.shape[-1])
    return (e + rng.normal(0.0, 1.0, shape) * sigma).astype(np.float32)


def warm_start(cfg: TrainConfig, arch: dict, data: WindowData) -> tuple[object, dict, dict]:
    """``--init-from``: the source checkpoint cut down to ``arch`` (model, its normalisation, a record)."""
    import torch

    from eat_deploy.learning.shrink import check_compatible, shrink
    from eat_deploy.policy.base import PolicyError, resolve
    from eat_deploy.policy.sequence import load_model

    try:
        path = resolve(cfg.init_from)
        src_cfg = json.loads((path / "config.json").read_text())
        source = load_model(path, src_cfg)
    except (PolicyError, OSError, json.JSONDecodeError) as exc:
        raise UserError(f"--init-from: {exc}") from None
    check_compatible(src_cfg.get("kind"), src_cfg.get("architecture", {}), cfg.model, arch, cfg.init_from)
    split = "val" if data.val is not None else "train"

    rng = np.random.default_rng(cfg.seed)
    batches = [window_tensors(data.sample(rng, cfg.batch_size, cfg.context_len()), cfg) for _ in range(8)]

    def loss_of(model) -> float:
        r = np.random.default_rng(999)
        with torch.no_grad():
            return float(np.mean([batch_loss(model, cfg, data, r, "cpu", split).item() for _ in range(16)]))

    model, record = shrink(source, arch, batches, loss_of)
    norm = {k: np.asarray(v, np.float32) for k, v in src_cfg["normalization"].items()}
    record = {"from": cfg.init_from, "from_model_sha256": src_cfg.get("model_sha256"), **record}
    return model, norm, record


def lr_at(cfg: TrainConfig, progress: float, step: int) -> float:
    warm = min(1.0, (step + 1) / max(cfg.warmup, 1))
    cos = cfg.min_lr_frac + (1 - cfg.min_lr_frac) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return cfg.lr * warm * cos


# --------------------------------------------------------------------------------------------
# checkpoint state
# --------------------------------------------------------------------------------------------
def save_train_state(out: Path, opt, state: dict) -> None:
    from safetensors.torch import save_file

    sd = opt.state_dict()
    tensors = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"state.{pid}.{k}"] = v.detach().cpu().contiguous().reshape(v.shape)
    tmp = out / "train_state.safetensors.tmp"
    save_file(tensors, str(tmp))
    tmp.replace(out / "train_state.safetensors")
    js = {**state, "param_groups": sd["param_groups"]}
    tmpj = out / "train_state.json.tmp"
    tmpj.write_text(json.dumps(js, indent=1))
    tmpj.replace(out / "train_state.json")


def load_train_state(out: Path, opt) -> dict:
    from safetensors.torch import load_file

    js = json.loads((out / "train_state.json").read_text())
    tensors = load_file(str(out / "train_state.safetensors"))
    state: dict = {}
    for key, v in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": js.pop("param_groups")})
    return js


# --------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------
def _dist_env() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def train(cfg: TrainConfig, data_path: Path, out: Path, *, resume: bool = False, progress: bool = True,
          log=print) -> dict:
    """Train, checkpointing to ``out``; returns a summary dict (rank 0 writes files)."""
    import torch

    from eat_deploy.policy.sequence import build_model, save_checkpoint

    if cfg.model not in MODELS:
        raise UserError(f"--model must be one of {', '.join(MODELS)}, got {cfg.model!r}")
    if cfg.mode not in ("banded", "windowed"):
        raise UserError(f"--mode must be banded or windowed, got {cfg.mode!r}")
    rank, world, local = _dist_env()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.device == "auto":
        device = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(cfg.device)
    if world > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    out = Path(out)
    data = WindowData(Path(data_path), cfg)
    arch = architecture(cfg, data.obs.shape[1])
    torch.manual_seed(cfg.seed)
    model = build_model(cfg.model, arch)
    norm = dict(data.norm)
    if cfg.model == "transformer":  # no embodiment input
        norm["emb_mean"], norm["emb_std"] = np.zeros(1, np.float32), np.ones(1, np.float32)
    model.set_normalization({k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in norm.items()})
    model.to(device)
    rng = np.random.default_rng([cfg.seed, rank])
    step, elapsed, history = 0, 0.0, []
    resuming = resume and (out / "train_state.json").is_file()
    init = None
    if cfg.init_from and not resuming:
        model, norm, init = warm_start(cfg, arch, data)
        model.to(device)
        if rank == 0:
            log(f"warm start from {init['from']}: {init['source_params']:,} -> {init['params']:,} params, "
                f"validation loss {init['source_val_loss']} -> {init['val_loss']} before training")
    decay = [p for n, p in model.named_parameters() if p.dim() >= 2 and "embed_t" not in n]
    no_decay = [p for n, p in model.named_parameters() if not (p.dim() >= 2 and "embed_t" not in n)]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.95))
    if resuming:
        from eat_deploy.policy.sequence import load_model

        prev_cfg = json.loads((out / "config.json").read_text())
        if prev_cfg.get("kind") != cfg.model or prev_cfg.get("architecture") != arch:
            raise UserError(f"{out}: cannot resume, its checkpoint is a different model or architecture")
        model.load_state_dict(load_model(out, prev_cfg).state_dict())
        init = prev_cfg.get("training", {}).get("init")
        if init is not None:  # a warm-started run keeps its source's normalisation
            norm = {k: np.asarray(v, np.float32) for k, v in prev_cfg["normalization"].items()}
        st = load_train_state(out, opt)
        step, elapsed, history = st["step"], st["elapsed_s"], st.get("history", [])
        rngs = st.get("rng", {})
        if str(rank) in rngs:
            rng.bit_generator.state = rngs[str(rank)]
        if "torch_rng" in st:
            torch.manual_seed(int(st["torch_rng"]) + step)
        if rank == 0:
            log(f"resumed {out} at step {step}")
    ddp = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        ddp = DistributedDataParallel(model, device_ids=[local] if device.type == "cuda" else None)
    budget = cfg.minutes * 60.0

    def val_loss() -> float | None:
        if data.val is None:
            return None
        model.eval()
        with torch.no_grad():
            r = np.random.default_rng(999)
            v = float(np.mean([batch_loss(model, cfg, data, r, device, "val").item() for _ in range(4)]))
        model.train()
        return round(v, 5)

    def save(final: bool = False) -> None:
        if rank != 0:
            return
        out.mkdir(parents=True, exist_ok=True)
        training = {
            "data": str(data_path), "data_steps": data.num_steps, "data_trajectories": data.num_trajectories,
            "shapes": [list(s) for s in data.used_shapes], "shape_filter": cfg.shapes or None,
            "config": asdict(cfg), "step": step, "wall_s": round(elapsed, 1), "world_size": world,
            "device": str(device), "final_train_loss": history[-1]["loss"] if history else None,
            "val_loss": history[-1].get("val") if history else None, "complete": final,
            "context_steps": cfg.context_len() if cfg.model != "eabc" else 1,
            "params": model.num_params(),
        }
        if init is not None:
            training["init"] = init
        save_checkpoint(out, cfg.model, model, arch, norm=norm,
                        emb_range=None if cfg.model == "transformer" else data.emb_range, training=training,
                        onnx=final and cfg.export_onnx)
        save_train_state(out, opt, {"step": step, "elapsed_s": elapsed, "history": history[-400:],
                                    "rng": {str(rank): rng.bit_generator.state}, "torch_rng": cfg.seed})

    if rank == 0:
        log(f"{cfg.model} ({arch.get('mode', 'mlp')}, H={cfg.horizon}) {model.num_params():,} params on {device}, "
            f"world {world}; data {data.num_steps:,} steps / {data.num_trajectories} trajectories / "
            f"{len(data.used_shapes)} shapes")
    prog = None
    if progress and rank == 0:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        prog = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                        TextColumn("{task.completed}/{task.total}"), TextColumn("loss {task.fields[loss]}"),
                        TimeRemainingColumn())
        task = prog.add_task(f"train {cfg.model}", total=cfg.steps, completed=step, loss="-")
        prog.start()
    model.train()
    t_start = time.time() - elapsed
    running = None
    first_loss = None
    logf = open(out / "log.jsonl", "a") if rank == 0 and out.mkdir(parents=True, exist_ok=True) is None else None
    try:
        while step < cfg.steps:
            elapsed = time.time() - t_start
            if budget and elapsed >= budget:
                if rank == 0:
                    log(f"wall-clock budget of {cfg.minutes} min reached at step {step}")
                break
            progress_frac = max(step / cfg.steps, elapsed / budget if budget else 0.0)
            lr = lr_at(cfg, progress_frac, step)
            for g in opt.param_groups:
                g["lr"] = lr
            loss = batch_loss(ddp, cfg, data, rng, device)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            lv = float(loss.item())
            if not math.isfinite(lv):
                raise UserError(f"training diverged at step {step} (loss {lv})")
            first_loss = lv if first_loss is None else first_loss
            running = lv if running is None else 0.95 * running + 0.05 * lv
            if step % cfg.log_every == 0 or step == cfg.steps:
                rec = {"step": step, "loss": round(running, 5), "lr": round(lr, 7),
                       "elapsed_s": round(time.time() - t_start, 1)}
                if step % cfg.save_every == 0 or step == cfg.steps:
                    rec["val"] = val_loss()
                history.append(rec)
                if logf:
                    logf.write(json.dumps(rec) + "\n")
                    logf.flush()
                if prog:
                    prog.update(task, completed=step, loss=f"{running:.4f}")
            if step % cfg.save_every == 0:
                elapsed = time.time() - t_start
                save()
        elapsed = time.time() - t_start
        if not history or history[-1]["step"] != step:
            history.append({"step": step, "loss": round(running or float("nan"), 5), "val": val_loss(),
                            "elapsed_s": round(elapsed, 1)})
        elif "val" not in history[-1]:
            history[-1]["val"] = val_loss()
        save(final=True)
    except KeyboardInterrupt:
        elapsed = time.time() - t_start
        save()  # Ctrl-C keeps every finished step; --resume continues from here
        if rank == 0:
            log(f"interrupted at step {step}: checkpoint saved to {out}, continue with --resume")
        raise
    finally:
        if prog:
            prog.stop()
        if logf:
            logf.close()
        if world > 1:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.barrier()
                dist.destroy_process_group()
    return {"out": str(out), "model": cfg.model, "steps": step, "wall_s": round(elapsed, 1),
            "first_loss": first_loss, "final_loss": history[-1]["loss"] if history else None,
            "val_loss": history[-1].get("val") if history else None, "world_size": world, "rank": rank,
            "params": model.num_params()}
