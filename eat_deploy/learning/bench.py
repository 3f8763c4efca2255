"""``eat-deploy bench policy``: onboard inference cost of EAT for one robot on one thread.

Three ways to produce a_t for the same banded model, same inputs:

* ``p50_ms`` / ``p99_ms``: the rolling key/value-cache step exported to ONNX Runtime (one thread),
* ``torch_step_*``: the same step in eager PyTorch,
* ``recompute_*``: eager PyTorch re-encoding the last H steps every control step (what Decision
  Transformer code does).

``max_abs_diff`` is the largest difference between the ONNX step's actions and the actions of
the training forward pass over the whole episode (torch), over all steps of all rounds.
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


def _onnx_episode(step, obs: np.ndarray, emb: np.ndarray, act_dim: int) -> tuple[np.ndarray, list[float]]:
    """One episode of the exported cached step, as the control loop runs it: actions and step times [s]."""
    prev = np.zeros((1, act_dim), np.float32)
    acts, ts = [], []
    for t in range(len(obs)):
        t0 = time.perf_counter()
        prev = step(prev, emb, obs[t:t + 1], t)
        ts.append(time.perf_counter() - t0)
        acts.append(prev[0])
    return np.stack(acts), ts


def _torch_step_episode(model, o, a_t, emb) -> tuple[np.ndarray, list[float]]:
    """The same cached step in eager PyTorch, fed the ONNX episode's actions: its actions and times."""
    import torch

    k, v, valid = model.init_cache(1)
    prev = torch.zeros(1, model.cfg.act_dim)
    acts, ts = [], []
    for t in range(o.shape[1]):
        t0 = time.perf_counter()
        a, k, v, valid = model.step(prev, emb, o[:, t], torch.tensor([t]), k, v, valid)
        ts.append(time.perf_counter() - t0)
        acts.append(a[0].numpy())
        prev = a_t[:, t]
    return np.stack(acts), ts


def _recompute_episode(model, o, a_t, emb) -> list[float]:
    """Decision Transformer's way: the last H steps re-encoded in eager PyTorch at every step; times."""
    import torch

    cfg, h = model.cfg, model.cfg.horizon
    ts = []
    for t in range(o.shape[1]):
        lo = max(0, t - h + 1)
        m = t - lo + 1
        obs_w, act_w = torch.zeros(1, h, cfg.obs_dim), torch.zeros(1, h, cfg.act_dim)
        tim, val = torch.zeros(1, h, dtype=torch.long), torch.zeros(1, h, dtype=torch.bool)
        t0 = time.perf_counter()
        obs_w[0, h - m:] = o[0, lo:t + 1]
        act_w[0, h - m:] = a_t[0, lo:t + 1]
        tim[0, h - m:] = torch.arange(lo, t + 1)
        val[0, h - m:] = True
        model(obs_w, act_w, emb[None].expand(1, h, -1) if cfg.emb_dim else None, tim, val)
        ts.append(time.perf_counter() - t0)
    return ts


def _model_to_time(policy: str, horizon: int, architecture: tuple[int, int, int] | None):
    """(model, name, checkpoint folder or None, note): the policy's GPT, or an untrained stand-in."""
    from eat_deploy.policy.base import PolicyError, load_policy

    if architecture is not None:
        return (_stand_in(horizon, *architecture), "untrained-stand-in", None,
                f"--architecture {','.join(map(str, architecture))}: timed an untrained banded EAT of that size "
                f"with H={horizon}")
    try:
        pol = load_policy(policy, backend="torch")
        model = getattr(pol, "model", None)
        if model is None or not hasattr(model, "step"):
            raise PolicyError(f"{policy} is not a sequence model")
        return model, pol.name, getattr(pol, "path", None), None
    except PolicyError as exc:
        return (_stand_in(horizon), "untrained-stand-in", None,
                f"{exc}; timed an untrained 3-layer width-128 banded EAT with H={horizon}")


def bench_policy(policy: str = "eat", steps: int = 1000, horizon: int = 20, warmup: int = 50, seed: int = 0,
                 architecture: tuple[int, int, int] | None = None, rounds: int = 5) -> dict:
    """Time the policy's step three ways; ``architecture`` = (width, layers, MLP ratio) times an untrained one.

    ONNX and re-encoding episodes alternate ``rounds`` times, so both sample the same seconds of the
    machine: a VM's core speed drifts within seconds, and a ratio of two tails timed at different
    moments measured that drift as much as the methods (docs/performance.md)."""
    import tempfile
    from pathlib import Path

    import torch

    from eat_deploy.policy.export import export_step_onnx
    from eat_deploy.policy.onnx_policy import RollingStep, init_cache, open_session

    torch.set_num_threads(1)
    model, name, path, note = _model_to_time(policy, horizon, architecture)
    cfg = model.cfg
    if cfg.mode != "banded":
        note = (note or "") + f" {name} is windowed: its step is not exact; timed its architecture anyway"
    rng = np.random.default_rng(seed)
    n = steps + warmup
    obs = (model.obs_mean.numpy() + model.obs_std.numpy() * rng.standard_normal((n, cfg.obs_dim))).astype(np.float32)
    emb = np.array([[0.30, 0.20, 0.20]], np.float32) if cfg.emb_dim else np.zeros((1, 1), np.float32)
    ts, ts_rec, diff = [], [], 0.0
    with tempfile.TemporaryDirectory() as d:
        onnx_path = Path(d) / "step.onnx"
        if path is not None and (Path(path) / "model.onnx").is_file():
            onnx_path = Path(path) / "model.onnx"  # the shipped export (hash-checked on load), as the robot runs it
        else:
            export_step_onnx(model, onnx_path)
        sess = open_session(onnx_path, threads=1)
    with torch.inference_mode():
        o, e1 = torch.from_numpy(obs)[None], torch.from_numpy(emb)
        e_t = e1[None].expand(1, n, emb.shape[1]) if cfg.emb_dim else None  # e at every step, for the reference
        gc.collect()
        gc.freeze()  # as the controller does before its loop
        for _ in range(rounds):
            step = RollingStep(sess, init_cache(cfg, 1))
            onnx_acts, t_onnx = _onnx_episode(step, obs, emb, cfg.act_dim)
            ts += t_onnx[warmup:]
            a_t = torch.from_numpy(onnx_acts)[None]
            # reference: the training forward pass over the whole episode, with the actions taken
            ref = model(o, a_t, e_t, torch.arange(n)[None]).numpy()[0]
            diff = max(diff, float(np.abs(ref - onnx_acts).max()))
            ts_rec += _recompute_episode(model, o, a_t, e1)[warmup:]
        step_acts, ts_step = _torch_step_episode(model, o, a_t, e1)
        diff_step = float(np.abs(step_acts - ref).max())
        ts_step = ts_step[warmup:]
    p50, p99, mean = _pct(ts)
    r50, r99, rmean = _pct(ts_rec)
    s50, s99, smean = _pct(ts_step)
    res = {
        "policy": name, "mode": cfg.mode, "horizon": cfg.horizon, "d_model": cfg.d_model, "n_layer": cfg.n_layer,
        "mlp_ratio": cfg.mlp_ratio, "params": int(sum(p.numel() for p in model.parameters())),
        "robots": 1, "threads": 1, "steps": steps, "rounds": rounds,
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
