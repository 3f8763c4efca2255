"""Learned multi-embodiment policies behind the one :class:`~eat_deploy.policy.base.Policy` interface.

Kinds (``config.json["kind"]``):

``eat``          the Embodiment-aware Transformer (tokens e, s, a), :class:`SequencePolicy`
``transformer``  the vanilla Transformer baseline (tokens s, a), :class:`SequencePolicy`
``eabc``         embodiment-aware behaviour cloning (MLP on [s, e]), :class:`EABCPolicy`

A checkpoint is a folder with ``config.json`` (kind, architecture, observation layout and
version, normalisation, embodiment range trained on and whether e outside it is clamped to it
(``embodiment_input``: ``clamp``, the default, or ``raw``), training record) and ``model.safetensors``
(the parameters only).  Loading reads safetensors and JSON only: no pickled code ever runs, and
any missing, extra, misshapen or non-finite tensor is a :class:`PolicyError`.  A banded EAT may
also carry ``model.onnx`` (the exported one-step update, used for one robot on one thread); it is
used only if its SHA-256 matches the one recorded in the config, otherwise it is re-exported.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from eat_deploy.policy.base import PolicyError, register_loader
from sim_twin.embodiment import Embodiment
from sim_twin.policy_io import ACT_DIM, OBS_VERSION, layout_metadata

CONFIG_VERSION = 1
KINDS = ("eat", "transformer", "eabc")
NORM_KEYS = ("obs_mean", "obs_std", "act_mean", "act_std", "emb_mean", "emb_std")
ONNX_NAMES = (["prev_act", "emb", "obs", "t", "k_cache", "v_cache", "cache_valid"],
              ["act", "k_out", "v_out", "valid_out"])


# --------------------------------------------------------------------------------------------
# building, saving and loading
# --------------------------------------------------------------------------------------------
def build_model(kind: str, arch: dict):
    """The torch module for a kind and its architecture dict."""
    from eat_deploy.policy.gpt import GPT, MLP, GPTConfig

    if kind == "eabc":
        return MLP(obs_dim=arch["obs_dim"], act_dim=arch["act_dim"], emb_dim=arch["emb_dim"],
                   hidden=tuple(arch["hidden"]), dropout=arch.get("dropout", 0.0))
    cfg = GPTConfig.from_dict({k: v for k, v in arch.items() if k != "type"})
    if (kind == "eat") != bool(cfg.emb_dim):
        raise ValueError(f"kind {kind!r} with emb_dim {cfg.emb_dim}")
    return GPT(cfg)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def parameter_tensors(model) -> dict:
    """The tensors that go into model.safetensors: everything but the normalisation buffers."""
    return {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items() if k not in NORM_KEYS}


def save_checkpoint(out_dir: Path, kind: str, model, arch: dict, *, norm: dict, emb_range, training: dict,
                    onnx: bool = False) -> Path:
    """Write ``config.json`` + ``model.safetensors`` (+ ``model.onnx`` for a banded EAT if asked)."""
    from safetensors.torch import save_file

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "model.safetensors.tmp"
    save_file(parameter_tensors(model), str(tmp), metadata={"kind": kind})
    tmp.replace(out_dir / "model.safetensors")
    config = {
        "kind": kind,
        "config_version": CONFIG_VERSION,
        "architecture": arch,
        "obs": layout_metadata(),
        "normalization": {k: [float(x) for x in np.asarray(v).ravel()] for k, v in norm.items()},
        "embodiment_range": None if emb_range is None else [list(map(float, emb_range[0])),
                                                            list(map(float, emb_range[1]))],
        "embodiment_order": ["torso", "front_tibia", "hind_tibia"],
        "embodiment_input": "clamp",
        "training": training,
        "model_sha256": _sha256(out_dir / "model.safetensors"),
    }
    onnx_path = out_dir / "model.onnx"
    if onnx and has_onnx_step(kind, arch):
        write_onnx_step(model, out_dir, config)
    elif onnx_path.exists():
        onnx_path.unlink()
    tmpc = out_dir / "config.json.tmp"
    tmpc.write_text(json.dumps(config, indent=1) + "\n")
    tmpc.replace(out_dir / "config.json")
    return out_dir


def has_onnx_step(kind: str, arch: dict) -> bool:
    """Only a banded sequence model has an exact one-step update to export."""
    return kind != "eabc" and arch.get("mode") == "banded"


def write_onnx_step(model, out_dir: Path, config: dict) -> None:
    """Export ``out_dir/model.onnx`` and record its SHA-256 in ``config`` (the loader checks it)."""
    export_step_onnx(model, out_dir / "model.onnx")
    config["onnx_sha256"] = _sha256(out_dir / "model.onnx")


def load_model(path: Path, config: dict):
    """Validate the config and the safetensors file and return the eval-mode torch module."""
    import torch
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    kind = config.get("kind")
    if kind not in KINDS:
        raise PolicyError(f"{path}: kind {kind!r} is not one of {KINDS}")
    if config.get("config_version") != CONFIG_VERSION:
        raise PolicyError(f"{path}: config_version {config.get('config_version')!r}, this code reads "
                          f"{CONFIG_VERSION}")
    obs = config.get("obs")
    if not isinstance(obs, dict) or obs.get("obs_version") != OBS_VERSION:
        raise PolicyError(f"{path}: observation layout version {obs.get('obs_version') if isinstance(obs, dict) else None!r}"  # noqa: E501
                          f" != {OBS_VERSION} of sim_twin.policy_io (retrain the policy)")
    if obs.get("obs_layout") != layout_metadata()["obs_layout"]:
        raise PolicyError(f"{path}: observation layout differs from sim_twin.policy_io's")
    arch, norm = config.get("architecture"), config.get("normalization")
    if not isinstance(arch, dict) or not isinstance(norm, dict):
        raise PolicyError(f"{path / 'config.json'}: missing or malformed 'architecture' / 'normalization'")
    missing = [k for k in NORM_KEYS if k not in norm]
    if missing:
        raise PolicyError(f"{path / 'config.json'}: normalization lacks {', '.join(missing)}")
    try:
        model = build_model(kind, arch)
    except (KeyError, TypeError, ValueError) as exc:
        raise PolicyError(f"{path / 'config.json'}: bad architecture ({exc})") from None
    if arch.get("obs_dim") != obs.get("obs_dim") or arch.get("act_dim") != ACT_DIM:
        raise PolicyError(f"{path}: network dims {arch.get('obs_dim')}->{arch.get('act_dim')} do not match "
                          f"the observation layout {obs.get('obs_dim')}->{ACT_DIM}")
    file = path / "model.safetensors"
    if not file.is_file():
        raise PolicyError(f"{path}: no model.safetensors")
    try:
        tensors = load_file(str(file))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise PolicyError(f"{file} is not a valid safetensors file ({exc}); policies are never unpickled") from None
    expected = parameter_tensors(model)
    miss = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if miss or extra:
        raise PolicyError(f"{file}: tensors missing {miss[:4]}{'...' if len(miss) > 4 else ''}, "
                          f"unexpected {extra[:4]}{'...' if len(extra) > 4 else ''}")
    for k, v in expected.items():
        if tuple(tensors[k].shape) != tuple(v.shape):
            raise PolicyError(f"{file}: {k} has shape {tuple(tensors[k].shape)}, architecture says {tuple(v.shape)}")
        if tensors[k].is_floating_point() and not torch.isfinite(tensors[k]).all():
            raise PolicyError(f"{file}: {k} holds non-finite values")
    state = dict(tensors)
    for k in NORM_KEYS:
        ref = model.state_dict()[k]
        val = torch.tensor(norm[k], dtype=torch.float32)
        if val.shape != ref.shape or not torch.isfinite(val).all() or (k.endswith("_std") and (val <= 0).any()):
            raise PolicyError(f"{path / 'config.json'}: normalization {k} is malformed")
        state[k] = val
    model.load_state_dict(state, strict=True)
    return model.eval()


def export_step_onnx(model, out: Path, batch: int = 1) -> Path:
    """Export the rolling-cache step of a banded GPT to ONNX (dynamo exporter, opset 20: GELU is one node)."""
    import contextlib
    import io
    import logging

    import torch

    from eat_deploy.policy.gpt import StepModule

    cfg = model.cfg
    k, v, cv = model.init_cache(batch)
    args = (torch.zeros(batch, cfg.act_dim), torch.zeros(batch, max(cfg.emb_dim, 1)), torch.zeros(batch, cfg.obs_dim),
            torch.zeros(batch, dtype=torch.long), k, v, cv)
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    sink = io.StringIO()
    was_training = model.training
    model.eval()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink), torch.no_grad():
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(StepModule(model), args, str(out), input_names=ONNX_NAMES[0],
                              output_names=ONNX_NAMES[1], dynamo=True, opset_version=20, external_data=False,
                              verbose=False)
    model.train(was_training)
    return Path(out)


class OnnxStep:
    """The exported step in ONNX Runtime on one thread (the onboard fast path)."""

    def __init__(self, onnx_path: Path, threads: int = 1) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        self.sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])

    def rolling(self, k, v, valid) -> RollingStep:
        """A stateful step starting from this cache (the control loop's path)."""
        return RollingStep(self.sess, (k, v, valid))


class RollingStep:
    """The exported step with its cache held in two pre-bound buffer sets that swap roles each step.

    ``sess.run`` with a dict allocates and returns the 2 x 89 kB cache every step; binding
    inputs and outputs once (ONNX Runtime's IOBinding) removes that: ~15 % less per step, the
    same numbers.  Call it with a_{t-1}, e, s_t and t; it returns a_t.
    """

    _CACHE_IN = ("k_cache", "v_cache", "cache_valid")
    _CACHE_OUT = ("k_out", "v_out", "valid_out")

    def __init__(self, sess, cache: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        import onnxruntime as ort

        self.sess = sess
        kinds = {"tensor(float)": np.float32, "tensor(int64)": np.int64}
        self._small = {i.name: np.zeros(i.shape, kinds[i.type]) for i in sess.get_inputs()
                       if i.name not in self._CACHE_IN}
        self.act = np.zeros(sess.get_outputs()[0].shape, np.float32)
        sets = [[np.array(c, copy=True) for c in cache] for _ in range(2)]
        wrap = ort.OrtValue.ortvalue_from_numpy
        self._bindings = []
        for i in (0, 1):
            b = sess.io_binding()
            for name, arr in self._small.items():
                b.bind_ortvalue_input(name, wrap(arr))
            for name, arr in zip(self._CACHE_IN, sets[i], strict=True):
                b.bind_ortvalue_input(name, wrap(arr))
            b.bind_ortvalue_output(sess.get_outputs()[0].name, wrap(self.act))
            for name, arr in zip(self._CACHE_OUT, sets[1 - i], strict=True):
                b.bind_ortvalue_output(name, wrap(arr))
            self._bindings.append(b)
        self._sets = sets  # the bindings point into these arrays: keep them alive
        self._turn = 0

    def __call__(self, prev_act, emb, obs, t) -> np.ndarray:
        small = self._small
        small["prev_act"][...] = prev_act
        small["emb"][...] = emb
        small["obs"][...] = obs
        small["t"][...] = t
        self.sess.run_with_iobinding(self._bindings[self._turn])
        self._turn ^= 1
        return self.act.copy()


# --------------------------------------------------------------------------------------------
# policies
# --------------------------------------------------------------------------------------------
EMBODIMENT_INPUTS = ("clamp", "raw")


def embodiment_input(config: dict, name: str = "policy") -> str:
    """How a checkpoint presents e to its network: ``clamp`` (default) to the trained range, or ``raw``."""
    mode = config.get("embodiment_input", "clamp")
    if mode not in EMBODIMENT_INPUTS:
        raise PolicyError(f"{name}: config.json embodiment_input must be one of {EMBODIMENT_INPUTS}, got {mode!r}")
    return mode


class _Base:
    def __init__(self, model, config: dict, name: str, path: Path | None = None) -> None:
        self.model = model
        self.config = config
        self.name = name
        self.path = path
        self.kind = config["kind"]
        self.uses_embodiment = self.kind != "transformer"
        self.embodiment_input = embodiment_input(config, name)
        self._e = None

    def embodiment_range(self) -> tuple[np.ndarray, np.ndarray] | None:
        r = self.config.get("embodiment_range")
        if r is None or not self.uses_embodiment:
            return None
        return np.asarray(r[0], dtype=np.float32), np.asarray(r[1], dtype=np.float32)

    def _set_embodiments(self, embodiments: list[Embodiment]) -> int:
        """Store e per robot, clamped to the trained range unless the checkpoint says ``raw``.

        Clamping: a body outside the range is presented as the nearest trained one, so the network
        never sees an e it was not trained on (docs/results-notes.md measures both ways).
        """
        if not embodiments:
            raise PolicyError(f"{self.name}: reset needs at least one embodiment")
        e = np.stack([e.as_array() for e in embodiments]).astype(np.float32)
        rng = self.embodiment_range()
        if rng is not None and self.embodiment_input == "clamp":
            e = np.clip(e, rng[0], rng[1])
        self._e = e
        return len(embodiments)

    def _check_obs(self, obs: np.ndarray) -> np.ndarray:
        if self._e is None:
            raise PolicyError(f"{self.name}: call reset(embodiments) before act()")
        dim = self.config["architecture"]["obs_dim"]
        x = np.asarray(obs, dtype=np.float32)
        if x.shape[-1] != dim:
            raise PolicyError(f"{self.name}: observation has {x.shape[-1]} dims, the policy expects {dim}")
        x = np.ascontiguousarray(x.reshape(-1, dim))
        if x.shape[0] != self._e.shape[0]:
            raise PolicyError(f"{self.name}: {x.shape[0]} observations for {self._e.shape[0]} robots")
        return x


class EABCPolicy(_Base):
    """MLP on [s, e]: stateless."""

    def reset(self, embodiments: list[Embodiment]) -> None:
        import torch

        self._set_embodiments(embodiments)
        self._et = torch.from_numpy(self._e)

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        x = self._check_obs(obs)
        with torch.inference_mode():
            return self.model(torch.from_numpy(x), self._et).numpy().astype(np.float32)


class SequencePolicy(_Base):
    """EAT or the vanilla Transformer; history is kept inside, per robot.

    ``backend``: ``torch`` (batched, the reference), ``onnx`` (exported step in ONNX Runtime, banded
    only) or ``auto`` (ONNX for a single robot in banded mode, torch otherwise).
    """

    def __init__(self, model, config: dict, name: str, path: Path | None = None, backend: str = "auto") -> None:
        super().__init__(model, config, name, path)
        self.cfg = model.cfg
        self.backend = backend
        self._onnx: OnnxStep | None = None
        self._use_onnx = False

    # the ONNX fast path ------------------------------------------------------------------------
    def onnx_step(self) -> OnnxStep:
        if self._onnx is None:
            p = self.path / "model.onnx" if self.path is not None else None
            if p is not None and p.is_file() and self.config.get("onnx_sha256") == _sha256(p):
                self._onnx = OnnxStep(p)
            else:
                with tempfile.TemporaryDirectory() as d:
                    out = export_step_onnx(self.model, Path(d) / "step.onnx")
                    self._onnx = OnnxStep(out)
        return self._onnx

    def reset(self, embodiments: list[Embodiment]) -> None:
        import torch

        b = self._set_embodiments(embodiments)
        cfg = self.cfg
        self._t = np.zeros(b, dtype=np.int64)
        self._prev = np.zeros((b, cfg.act_dim), dtype=np.float32)
        if cfg.mode == "banded":
            self._use_onnx = self.backend == "onnx" or (self.backend == "auto" and b == 1 and _has_ort())
            if self._use_onnx:
                k, v, cv = self.model.init_cache(b)
                self._rolling = self.onnx_step().rolling(k.numpy(), v.numpy(), cv.numpy())
            else:
                self._ring = self.model.init_ring(b)
            self._et = torch.from_numpy(self._e)
        else:
            h = cfg.horizon
            self._hist = {
                "obs": torch.zeros(b, h, cfg.obs_dim), "act": torch.zeros(b, h, cfg.act_dim),
                "t": torch.zeros(b, h, dtype=torch.long), "valid": torch.zeros(b, h, dtype=torch.bool),
            }
            self._et = torch.from_numpy(self._e)[:, None, :].expand(b, h, 3)

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        x = self._check_obs(obs)
        emb = self._e if self.cfg.emb_dim else np.zeros((len(x), 1), np.float32)
        if self.cfg.mode == "banded" and self._use_onnx:
            a = self._rolling(self._prev, emb, x, self._t)
        elif self.cfg.mode == "banded":
            with torch.inference_mode():
                a = self.model.step_ring(torch.from_numpy(self._prev), torch.from_numpy(emb), torch.from_numpy(x),
                                         torch.from_numpy(self._t), self._ring).numpy()
        else:
            hs = self._hist
            for key in hs:
                hs[key] = torch.roll(hs[key], -1, dims=1)
            hs["obs"][:, -1] = torch.from_numpy(x)
            hs["act"][:, -1] = 0.0  # placeholder: s_t never attends to a_t
            hs["t"][:, -1] = torch.from_numpy(self._t)
            hs["valid"][:, -1] = True
            with torch.inference_mode():
                pred = self.model(hs["obs"], hs["act"], self._et if self.cfg.emb_dim else None, hs["t"], hs["valid"])
            a = pred[:, -1].numpy()
            hs["act"][:, -1] = torch.from_numpy(a)
        a = np.asarray(a, dtype=np.float32)
        self._prev = a.copy()
        self._t = self._t + 1
        return a


def _has_ort() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return os.environ.get("EAT_NO_ONNX", "") == ""


def load_sequence_policy(path: Path, config: dict, backend: str = "auto"):
    """Loader registered for the kinds eat, transformer and eabc."""
    path = Path(path)
    model = load_model(path, config)
    if config["kind"] == "eabc":
        return EABCPolicy(model, config, name=path.name, path=path)
    return SequencePolicy(model, config, name=path.name, path=path, backend=backend)


for _kind in KINDS:
    register_loader(_kind, load_sequence_policy)
