"""The GPT's architecture record, torch-free: the runtime sizes the ONNX step's rolling cache from it."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

MODES = ("banded", "windowed")


@dataclass
class GPTConfig:
    obs_dim: int = 45
    act_dim: int = 12
    emb_dim: int = 3  # 0: no embodiment token (vanilla Transformer)
    horizon: int = 20  # H: timesteps of context
    mode: str = "banded"
    d_model: int = 128
    n_layer: int = 3
    n_head: int = 1
    dropout: float = 0.1
    max_timestep: int = 1024
    mlp_ratio: int = 4

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.horizon < 1:
            raise ValueError("horizon must be >= 1")
        if self.n_layer < 1 or self.mlp_ratio < 1:
            raise ValueError(f"n_layer and mlp_ratio must be >= 1, got {self.n_layer} and {self.mlp_ratio}")
        if self.d_model % self.n_head:
            raise ValueError(f"d_model {self.d_model} is not divisible by n_head {self.n_head}")

    @property
    def tokens_per_step(self) -> int:
        return 3 if self.emb_dim else 2

    @property
    def band(self) -> int:
        """W: a token attends to itself and the W - 1 tokens before it (banded mode)."""
        return self.tokens_per_step * self.horizon - 1

    @property
    def cache_len(self) -> int:
        """Tokens kept per layer by the rolling cache."""
        return max(self.band - 1, 1)

    def cache_shape(self, batch: int) -> tuple[int, int, int, int, int]:
        """(layers, batch, heads, cache_len, head_dim): the keys' (and values') cache of the step."""
        return (self.n_layer, batch, self.n_head, self.cache_len, self.d_model // self.n_head)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GPTConfig:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown architecture fields {sorted(unknown)}")
        return cls(**d)
