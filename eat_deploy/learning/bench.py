"""``eat-deploy bench policy``: onboard inference cost of EAT for one robot on one thread.

Three ways to produce a_t for the same banded model, same inputs:

* ``p50_ms`` / ``p99_ms``: the rolling key/value-cache step exported to ONNX Runtime (one thread),
* ``torch_step_*``: the same step in eager PyTorch,
* ``recompute_*``: eager PyTorch re-encoding the last H steps every control step (what Decision
  Transformer code does).

``max_abs_diff`` is the largest difference between the ONNX step's actions and the actions of
the training forward pass over the whole episode (torch), over all timed steps.
"""

from __future__ import annotations

import gc
import time

import numpy as np


def _stand_in(horizon: int, d_model: int = 128, n_layer: int = 3, mlp_ratio: int = 4):
    """An untrained banded EAT: when no trained one is available, or to time an architecture before training it."""
    from eat_deploy.policy.gpt import GPT, GPTConfig

    return GPT(GPTConfig(horizon=horizon, d_model=d_model, n_layer=n_layer, n_head=1, dropout=0.0,
                         mlp_ratio=mlp_ratio)).eval()


def _pct(ts: list[float]) -> tuple[float, float, float]:
    a = np.asarray(ts) * 1e3
    return round(float(np.percentile(a, 50)), 4), round(float(np.percentile(a, 99)), 4), round(float(a.mean()), 4)


def bench_policy(policy: str = "eat", steps: int = 1000, horizon: int = 20, warmup: int = 50, seed: int = 0,
                 architecture: tuple[int, int, int] | None = None) -> dict:
    """Time the policy's step three ways; ``architecture`` = (width, layers, MLP ratio) times an untrained one."""
    import tempfile
    from pathlib import Path

    import torch

    from eat_deploy.policy.base import PolicyError, load_policy
    from eat_deploy.policy.sequence import OnnxStep, export_step_onnx

    torch.set_num_threads(1)
    note = None
    try:
        if architecture is not None:
            raise PolicyError(f"--architecture {','.join(map(str, architecture))}: timed an untrained banded EAT "
                              f"of that size with H={horizon}")
        pol = load_policy(policy)
        model = getattr(pol, "model", None)
        if model is None or not hasattr(model, "step"):
            raise PolicyError(f"{policy} is not a sequence model")
        name = pol.name
    except PolicyError as exc:
        if architecture is not None:
            model, name, note = _stand_in(horizon, *architecture), "untrained-stand-in", str(exc)
        else:
            model, name = _stand_in(horizon), "untrained-stand-in"
            note = f"{exc}; timed an untrained 3-layer width-128 banded EAT with H={horizon}"
    cfg = model.cfg
    if cfg.mode != "banded":
        note = (note or "") + f" {name} is windowed: its step is not exact; timed its architecture anyway"
    rng = np.random.default_rng(seed)
    n = steps + warmup
    obs = (model.obs_mean.numpy() + model.obs_std.numpy() * rng.standard_normal((n, cfg.obs_dim))).astype(np.float32)
    emb = np.array([[0.30, 0.20, 0.20]], np.float32) if cfg.emb_dim else np.zeros((1, 1), np.float32)
    with tempfile.TemporaryDirectory() as d:
        onnx_path = Path(d) / "step.onnx"
        p = getattr(locals().get("pol"), "path", None)
        if p is not None and (Path(p) / "model.onnx").is_file():
            onnx_path = Path(p) / "model.onnx"
        else:
            export_step_onnx(model, onnx_path)
        # ONNX cached step, as the control loop runs it ------------------------------------
        step = OnnxStep(onnx_path, threads=1).rolling(*(x.numpy() for x in model.init_cache(1)))
        prev = np.zeros((1, cfg.act_dim), np.float32)
        acts, ts = [], []
        gc.collect()
        gc.freeze()  # as the controller does before its loop
        for t in range(n):
            t0 = time.perf_counter()
            a = step(prev, emb, obs[t:t + 1], t)
            dt = time.perf_counter() - t0
            if t >= warmup:
                ts.append(dt)
            acts.append(a[0])
            prev = a
        onnx_acts = np.stack(acts)
    p50, p99, mean = _pct(ts)
    with torch.inference_mode():
        # reference: the training forward pass over the whole episode, with the actions taken
        o = torch.from_numpy(obs)[None]
        a_t = torch.from_numpy(onnx_acts)[None]
        e_t = torch.from_numpy(emb)[None].expand(1, n, emb.shape[1]) if cfg.emb_dim else None
        ref = model(o, a_t, e_t, torch.arange(n)[None]).numpy()[0]
        diff = float(np.abs(ref - onnx_acts).max())
        # eager cached step
        k2, v2, cv2 = model.init_cache(1)
        prev_t = torch.zeros(1, cfg.act_dim)
        ts_step, step_acts = [], []
        et = torch.from_numpy(emb)
        for t in range(n):
            t0 = time.perf_counter()
            a, k2, v2, cv2 = model.step(prev_t, et, o[:, t], torch.tensor([t]), k2, v2, cv2)
            dt = time.perf_counter() - t0
            if t >= warmup:
                ts_step.append(dt)
            step_acts.append(a[0].numpy())
            prev_t = a_t[:, t]
        diff_step = float(np.abs(np.stack(step_acts) - ref).max())
        # eager re-encoding of the last H steps
        h = cfg.horizon
        ts_rec = []
        for t in range(n):
            lo = max(0, t - h + 1)
            obs_w = torch.zeros(1, h, cfg.obs_dim)
            act_w = torch.zeros(1, h, cfg.act_dim)
            tim = torch.zeros(1, h, dtype=torch.long)
            val = torch.zeros(1, h, dtype=torch.bool)
            m = t - lo + 1
            t0 = time.perf_counter()
            obs_w[0, h - m:] = o[0, lo:t + 1]
            act_w[0, h - m:] = a_t[0, lo:t + 1]
            tim[0, h - m:] = torch.arange(lo, t + 1)
            val[0, h - m:] = True
            model(obs_w, act_w, et[None].expand(1, h, -1) if cfg.emb_dim else None, tim, val)
            dt = time.perf_counter() - t0
            if t >= warmup:
                ts_rec.append(dt)
    r50, r99, rmean = _pct(ts_rec)
    s50, s99, smean = _pct(ts_step)
    res = {
        "policy": name, "mode": cfg.mode, "horizon": cfg.horizon, "d_model": cfg.d_model, "n_layer": cfg.n_layer,
        "mlp_ratio": cfg.mlp_ratio, "params": int(sum(p.numel() for p in model.parameters())),
        "robots": 1, "threads": 1, "steps": steps,
        "p50_ms": p50, "p99_ms": p99, "mean_ms": mean,
        "recompute_p50_ms": r50, "recompute_p99_ms": r99, "recompute_mean_ms": rmean,
        "torch_step_p50_ms": s50, "torch_step_p99_ms": s99,
        "speedup_p99": round(r99 / p99, 2) if p99 > 0 else None,
        "max_abs_diff": diff, "max_abs_diff_torch_step": diff_step,
        "backend": "onnxruntime " + __import__("onnxruntime").__version__ + " (CPU, 1 thread)",
    }
    if note:
        res["note"] = note.strip()
    return res
