"""The Embodiment-aware Transformer (EAT) network: a small causal GPT over (e, s, a) tokens.

Tokens per timestep t are (e_t, s_t, a_t) for EAT and (s_t, a_t) for the vanilla
Transformer baseline (``emb_dim = 0``).  Each modality has its own linear embedding, a learned
timestep embedding is added to every token of a timestep, one LayerNorm sits on the stacked
embeddings (as in Decision Transformer, Chen et al. 2021), then a pre-LN GPT body
(nanoGPT-style).  a_t is read from the hidden state of the s_t token through a linear head: no
tanh, the experts' actions are unbounded.

Two attention modes (``GPTConfig.mode``):

``windowed``
    the paper's / Decision Transformer's: train on H-step windows with a full causal mask and at
    run time re-encode the last H steps every control step.  H = 1 means no history at all.
``banded``
    a causal mask banded to the last ``W = tokens_per_step * H - 1`` tokens (sliding-window
    attention).  s_t sees exactly the tokens of the last H timesteps, as in windowed mode, and
    because no token ever looks further back than W, a rolling key/value cache of the last
    W - 1 tokens per layer makes the one-step update :meth:`GPT.step` *exactly* the training
    forward pass over the whole episode (tests/test_gpt.py).  Deeper layers see further back
    through the band (receptive field L * W), as in Mistral-style sliding windows.

Masks never produce NaN: masked scores are set to ``finfo.min`` (not -inf) and every token may
always attend to itself, so no softmax row is ever empty; padded positions are excluded from the
loss by the caller.

Normalisation (dataset mean/std of s, a and e) lives in buffers inside the model, so the ONNX
export of :class:`StepModule` takes raw observations and returns raw actions.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from eat_deploy.policy.gpt_config import MODES, GPTConfig

__all__ = ["GPT", "MLP", "MODES", "GPTConfig", "StepModule"]


def _neg(x: torch.Tensor) -> float:
    return torch.finfo(x.dtype).min


class SelfAttention(nn.Module):
    def __init__(self, cfg: GPTConfig) -> None:
        super().__init__()
        self.n_head = cfg.n_head
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)
        self.attn_drop = nn.Dropout(cfg.dropout)
        self.resid_drop = nn.Dropout(cfg.dropout)

    def split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b, t, d = x.shape
        q, k, v = self.qkv(x).split(d, dim=2)
        shape = (b, t, self.n_head, d // self.n_head)
        return tuple(z.view(shape).transpose(1, 2) for z in (q, k, v))  # (B, nh, T, hd)

    def attend(self, q, k, v, allowed: torch.Tensor) -> torch.Tensor:
        """q (B, nh, T, hd), k/v (B, nh, S, hd), allowed (B or 1, 1, T, S) bool -> (B, T, d)."""
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(q.size(-1)))
        att = att.masked_fill(~allowed, _neg(att))
        att = self.attn_drop(F.softmax(att, dim=-1))
        y = att @ v
        b, nh, t, hd = y.shape
        return self.resid_drop(self.proj(y.transpose(1, 2).reshape(b, t, nh * hd)))


class Block(nn.Module):
    def __init__(self, cfg: GPTConfig) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.attn = SelfAttention(cfg)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.d_model, cfg.mlp_ratio * cfg.d_model), nn.GELU(),
            nn.Linear(cfg.mlp_ratio * cfg.d_model, cfg.d_model), nn.Dropout(cfg.dropout),
        )

    def forward(self, x: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        q, k, v = self.attn.split(self.ln1(x))
        x = x + self.attn.attend(q, k, v, allowed)
        return x + self.mlp(self.ln2(x))

    def step(self, x, allowed, k_cache, v_cache):
        """New tokens x (B, n, d) against cached keys/values (B, nh, C, hd); returns x and the full k, v."""
        q, k, v = self.attn.split(self.ln1(x))
        k_all = torch.cat([k_cache, k], dim=2)
        v_all = torch.cat([v_cache, v], dim=2)
        x = x + self.attn.attend(q, k_all, v_all, allowed)
        return x + self.mlp(self.ln2(x)), k_all, v_all


class GPT(nn.Module):
    """EAT (``emb_dim = 3``) or the vanilla Transformer (``emb_dim = 0``)."""

    def __init__(self, cfg: GPTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.embed_s = nn.Linear(cfg.obs_dim, d)
        self.embed_a = nn.Linear(cfg.act_dim, d)
        self.embed_e = nn.Linear(cfg.emb_dim, d) if cfg.emb_dim else None
        self.embed_t = nn.Embedding(cfg.max_timestep, d)
        self.embed_ln = nn.LayerNorm(d)
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.n_layer)])
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, cfg.act_dim)
        for name, dim in (("obs", cfg.obs_dim), ("act", cfg.act_dim), ("emb", max(cfg.emb_dim, 1))):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))
        # constant masks of the cached step: new tokens (a_{t-1}, [e_t,] s_t) x (cache, new tokens)
        n, c = cfg.tokens_per_step, cfg.cache_len
        q = torch.arange(n)
        band_c = torch.arange(c)[None, :] >= q[:, None] + c - (cfg.band - 1)  # cached key m at index i0 - c + m
        rel = q[:, None] - q[None, :]
        band_n = (rel >= 0) & (rel < cfg.band)
        self.register_buffer("step_band", torch.cat([band_c, band_n], dim=1), persistent=False)
        self.register_buffer("step_diag", torch.cat([torch.zeros(n, c, dtype=torch.bool),
                                                     torch.eye(n, dtype=torch.bool)], dim=1), persistent=False)
        self.apply(self._init)

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)

    def set_normalization(self, stats: dict[str, torch.Tensor]) -> None:
        for k, v in stats.items():
            getattr(self, k).copy_(torch.as_tensor(v, dtype=torch.float32))

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # --- embeddings ------------------------------------------------------------------------
    def _tokens(self, obs, act, emb, timesteps) -> torch.Tensor:
        """(B, T, k, d): the embedded tokens of each timestep, in order (e,) s, a."""
        t_emb = self.embed_t(timesteps.clamp(0, self.cfg.max_timestep - 1))
        s = self.embed_s((obs - self.obs_mean) / self.obs_std) + t_emb
        a = self.embed_a((act - self.act_mean) / self.act_std) + t_emb
        parts = [s, a]
        if self.embed_e is not None:
            parts.insert(0, self.embed_e((emb - self.emb_mean) / self.emb_std) + t_emb)
        return torch.stack(parts, dim=2)

    def mask(self, valid: torch.Tensor) -> torch.Tensor:
        """(B, 1, N, N) bool: causal (banded in banded mode) and padded keys off; the diagonal always on."""
        b, t = valid.shape
        k = self.cfg.tokens_per_step
        n = t * k
        i = torch.arange(n, device=valid.device)
        rel = i[:, None] - i[None, :]
        allowed = rel >= 0
        if self.cfg.mode == "banded":
            allowed = allowed & (rel < self.cfg.band)
        key_ok = valid.repeat_interleave(k, dim=1)  # (B, N)
        allowed = allowed[None] & key_ok[:, None, :]
        allowed = allowed | torch.eye(n, dtype=torch.bool, device=valid.device)[None]
        return allowed[:, None]

    # --- training / windowed forward ----------------------------------------------------------
    def forward(self, obs, act, emb=None, timesteps=None, valid=None) -> torch.Tensor:
        """obs (B, T, obs_dim), act (B, T, act_dim), emb (B, T, emb_dim) -> predicted a_t (B, T, act_dim).

        ``valid`` (B, T) bool marks real (not padded) timesteps; ``timesteps`` (B, T) episode steps.
        The prediction for step t only sees s_t and earlier tokens (never a_t).
        """
        b, t, _ = obs.shape
        if timesteps is None:
            timesteps = torch.arange(t, device=obs.device).expand(b, t)
        if valid is None:
            valid = torch.ones(b, t, dtype=torch.bool, device=obs.device)
        if self.embed_e is not None and emb is None:
            raise ValueError("this model needs the embodiment tokens")
        tok = self._tokens(obs, act, emb, timesteps)
        k = tok.shape[2]
        x = self.drop(self.embed_ln(tok.reshape(b, t * k, -1)))
        allowed = self.mask(valid)
        for blk in self.blocks:
            x = blk(x, allowed)
        x = self.ln_f(x).reshape(b, t, k, -1)
        return self.head(x[:, :, k - 2]) * self.act_std + self.act_mean  # the s_t token

    # --- rolling-cache step (banded mode) -----------------------------------------------------
    def init_cache(self, batch: int, device=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        z = torch.zeros(cfg.cache_shape(batch), device=device)
        return z, z.clone(), torch.zeros(batch, cfg.cache_len, dtype=torch.bool, device=device)

    def step(self, prev_act, emb, obs, t, k_cache, v_cache, cache_valid):
        """One control step for a batch: tokens (a_{t-1}, [e_t,] s_t) against the cache -> a_t.

        prev_act (B, act_dim) is a_{t-1} (ignored where t == 0), emb (B, emb_dim), obs (B, obs_dim),
        t (B,) int64 episode steps; caches from :meth:`init_cache` (a reset robot gets its
        ``cache_valid`` row cleared and t = 0).  Returns (a_t, k_cache, v_cache, cache_valid).
        Exact only in banded mode.
        """
        cfg = self.cfg
        b = obs.shape[0]
        tm1 = (t - 1).clamp(0, cfg.max_timestep - 1)
        t_emb = self.embed_t(t.clamp(0, cfg.max_timestep - 1))
        a_tok = self.embed_a((prev_act - self.act_mean) / self.act_std) + self.embed_t(tm1)
        s_tok = self.embed_s((obs - self.obs_mean) / self.obs_std) + t_emb
        parts = [a_tok, s_tok]
        if self.embed_e is not None:
            parts.insert(1, self.embed_e((emb - self.emb_mean) / self.emb_std) + t_emb)
        x = self.embed_ln(torch.stack(parts, dim=1))  # (B, n, d)
        n = x.shape[1]
        new_valid = torch.cat([(t > 0)[:, None], torch.ones(b, n - 1, dtype=torch.bool, device=x.device)], 1)
        key_ok = torch.cat([cache_valid, new_valid], dim=1)  # (B, c + n)
        allowed = ((self.step_band[None] & key_ok[:, None, :]) | self.step_diag[None])[:, None]
        ks, vs = [], []
        for i, blk in enumerate(self.blocks):
            x, k_all, v_all = blk.step(x, allowed, k_cache[i], v_cache[i])
            ks.append(k_all[:, :, -cfg.cache_len:])
            vs.append(v_all[:, :, -cfg.cache_len:])
        act = self.head(self.ln_f(x[:, -1])) * self.act_std + self.act_mean
        return act, torch.stack(ks), torch.stack(vs), key_ok[:, -cfg.cache_len:]


    # --- in-place ring-buffer step (banded mode, batched torch rollouts) -----------------------
    def init_ring(self, batch: int, device=None) -> dict:
        """State for :meth:`step_ring`: per layer keys/values in a ring of ``cache_len + n`` slots."""
        cfg = self.cfg
        r = cfg.cache_len + cfg.tokens_per_step
        shape = (cfg.n_layer, batch, cfg.n_head, r, cfg.d_model // cfg.n_head)
        return {"k": torch.zeros(shape, device=device), "v": torch.zeros(shape, device=device),
                "valid": torch.zeros(batch, r, dtype=torch.bool, device=device),
                "pos": torch.full((r,), -(10**9), dtype=torch.long, device=device), "g": 0}

    def step_ring(self, prev_act, emb, obs, t, state: dict) -> torch.Tensor:
        """:meth:`step` with the cache updated in place (no copies of the cache per step).

        Attention does not depend on the order of the keys, so the new tokens overwrite the oldest
        slots of a ring and the band mask is computed from each slot's absolute token index.
        Same numbers as :meth:`step` (tested); the functional :meth:`step` is the one exported.
        """
        cfg = self.cfg
        b = obs.shape[0]
        n = cfg.tokens_per_step
        tm1 = (t - 1).clamp(0, cfg.max_timestep - 1)
        t_emb = self.embed_t(t.clamp(0, cfg.max_timestep - 1))
        parts = [self.embed_a((prev_act - self.act_mean) / self.act_std) + self.embed_t(tm1),
                 self.embed_s((obs - self.obs_mean) / self.obs_std) + t_emb]
        if self.embed_e is not None:
            parts.insert(1, self.embed_e((emb - self.emb_mean) / self.emb_std) + t_emb)
        x = self.embed_ln(torch.stack(parts, dim=1))
        r = state["pos"].shape[0]
        g = state["g"]
        q_abs = g * n + torch.arange(n, device=x.device)
        slots = q_abs % r
        state["pos"][slots] = q_abs
        new_valid = torch.ones(b, n, dtype=torch.bool, device=x.device)
        new_valid[:, 0] = t > 0
        state["valid"][:, slots] = new_valid
        rel = q_abs[:, None] - state["pos"][None, :]  # (n, r)
        band = (rel >= 0) & (rel < cfg.band)
        allowed = ((band[None] & state["valid"][:, None, :]) | (rel == 0)[None])[:, None]
        for i, blk in enumerate(self.blocks):
            q, k, v = blk.attn.split(blk.ln1(x))
            state["k"][i][:, :, slots] = k
            state["v"][i][:, :, slots] = v
            x = x + blk.attn.attend(q, state["k"][i], state["v"][i], allowed)
            x = x + blk.mlp(blk.ln2(x))
        state["g"] = g + 1
        return self.head(self.ln_f(x[:, -1])) * self.act_std + self.act_mean


class StepModule(nn.Module):
    """:meth:`GPT.step` as a module with fixed inputs, for ``torch.onnx.export``."""

    def __init__(self, gpt: GPT) -> None:
        super().__init__()
        self.gpt = gpt

    def forward(self, prev_act, emb, obs, t, k_cache, v_cache, cache_valid):
        return self.gpt.step(prev_act, emb, obs, t, k_cache, v_cache, cache_valid)


class MLP(nn.Module):
    """EABC: an MLP on [s, e] (behaviour cloning with the embodiment concatenated)."""

    def __init__(self, obs_dim: int = 45, act_dim: int = 12, emb_dim: int = 3, hidden: tuple = (512, 512, 256),
                 dropout: float = 0.0) -> None:
        super().__init__()
        dims = [obs_dim + emb_dim, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()] + ([nn.Dropout(dropout)] if dropout else [])
        layers.append(nn.Linear(dims[-1], act_dim))
        self.net = nn.Sequential(*layers)
        self.emb_dim = emb_dim
        for name, dim in (("obs", obs_dim), ("act", act_dim), ("emb", max(emb_dim, 1))):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    set_normalization = GPT.set_normalization
    num_params = GPT.num_params

    def forward(self, obs, emb=None) -> torch.Tensor:
        x = (obs - self.obs_mean) / self.obs_std
        if self.emb_dim:
            x = torch.cat([x, (emb - self.emb_mean) / self.emb_std], dim=-1)
        return self.net(x) * self.act_std + self.act_mean
