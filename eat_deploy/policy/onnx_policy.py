"""The learned policies in ONNX Runtime and numpy alone: what the robot runs (no torch anywhere).

``model.onnx`` holds, for a banded EAT or Transformer, the one-step update with a rolling
key/value cache (:class:`eat_deploy.policy.gpt.StepModule`, batch 1), and for EABC the MLP on
[s, e] (any batch).  Normalisation sits inside both graphs: they take raw observations and
return raw actions.  The step's cache lives here in numpy, built to the sizes the config gives
(:class:`~eat_deploy.policy.gpt_config.GPTConfig`, the same record :meth:`GPT.init_cache` reads)
and checked against the graph's input shapes; a batch of robots gets one rolling step each.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eat_deploy.policy.base import PolicyError
from eat_deploy.policy.checkpoint import MLP_NAMES, STEP_NAMES, gpt_config
from eat_deploy.policy.gpt_config import GPTConfig
from eat_deploy.policy.learned_policy import LearnedPolicy
from sim_twin.embodiment import Embodiment


def open_session(onnx_path: Path, threads: int = 1):
    """An ONNX Runtime CPU session on ``threads`` threads (one: the onboard fast path); a bad file is a PolicyError."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own classes (InvalidProtobuf, Fail, ...)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PolicyError(f"{onnx_path} is not a readable ONNX model ({first})") from None


def init_cache(cfg: GPTConfig, batch: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The empty cache of :meth:`GPT.init_cache` in numpy: zero keys and values, no valid token."""
    z = np.zeros(cfg.cache_shape(batch), np.float32)
    return z, z.copy(), np.zeros((batch, cfg.cache_len), np.bool_)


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
        self._initial = [np.array(c, copy=True) for c in cache]
        self._sets = sets  # the bindings point into these arrays: keep them alive
        self._turn = 0

    def reset(self) -> None:
        """Back to the initial cache, in place (the bindings keep pointing at the same buffers)."""
        for s in self._sets:
            for buf, init in zip(s, self._initial, strict=True):
                buf[...] = init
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


def _shapes(items) -> dict[str, list]:
    return {i.name: list(i.shape) for i in items}


def check_step_graph(sess, cfg: GPTConfig, onnx_path: Path) -> None:
    """The graph is the batch-1 step of exactly this architecture (names and every shape), or a PolicyError."""
    k = list(cfg.cache_shape(1))
    want_in = {"prev_act": [1, cfg.act_dim], "emb": [1, max(cfg.emb_dim, 1)], "obs": [1, cfg.obs_dim], "t": [1],
               "k_cache": k, "v_cache": k, "cache_valid": [1, cfg.cache_len]}
    want_out = {"act": [1, cfg.act_dim], "k_out": k, "v_out": k, "valid_out": [1, cfg.cache_len]}
    got_in, got_out = _shapes(sess.get_inputs()), _shapes(sess.get_outputs())
    if (list(got_in), list(got_out)) != (STEP_NAMES[0], STEP_NAMES[1]) or got_in != want_in or got_out != want_out:
        raise PolicyError(f"{onnx_path}: inputs {got_in} / outputs {got_out} are not the step of this architecture "
                          f"({want_in} -> {want_out})")


def check_mlp_graph(sess, arch: dict, onnx_path: Path) -> None:
    """The graph maps (obs, emb) of any batch to act, with this architecture's widths, or a PolicyError."""
    got_in, got_out = _shapes(sess.get_inputs()), _shapes(sess.get_outputs())
    want_in = {"obs": arch["obs_dim"], "emb": max(int(arch["emb_dim"]), 1)}
    ok = (list(got_in), list(got_out)) == (MLP_NAMES[0], MLP_NAMES[1]) and got_out["act"][-1] == arch["act_dim"]
    ok = ok and all(len(got_in[n]) == 2 and got_in[n][-1] == d for n, d in want_in.items())
    if not ok:
        raise PolicyError(f"{onnx_path}: inputs {got_in} / outputs {got_out} are not EABC's MLP "
                          f"(obs {want_in['obs']}, emb {want_in['emb']} -> act {arch['act_dim']})")


class OnnxSequencePolicy(LearnedPolicy):
    """EAT or the vanilla Transformer through the exported step; history in a rolling cache per robot."""

    def __init__(self, sess, config: dict, name: str, path: Path | None = None) -> None:
        super().__init__(config, name, path)
        self.sess = sess
        self.cfg = gpt_config(config["architecture"])
        self._steps: list[RollingStep] = []

    def reset(self, embodiments: list[Embodiment]) -> None:
        b = self._set_embodiments(embodiments)
        cfg = self.cfg
        while len(self._steps) < b:
            self._steps.append(RollingStep(self.sess, init_cache(cfg, 1)))
        for step in self._steps[:b]:
            step.reset()
        self._t = np.zeros(b, dtype=np.int64)
        self._prev = np.zeros((b, cfg.act_dim), dtype=np.float32)
        self._emb = self._e if cfg.emb_dim else np.zeros((b, 1), np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = self._check_obs(obs)
        a = np.empty((len(x), self.cfg.act_dim), np.float32)
        for i in range(len(x)):
            a[i] = self._steps[i](self._prev[i], self._emb[i], x[i], self._t[i])[0]
        self._prev = a.copy()
        self._t = self._t + 1
        return a


class OnnxMLPPolicy(LearnedPolicy):
    """EABC through its exported MLP: stateless, one run for the whole batch."""

    def __init__(self, sess, config: dict, name: str, path: Path | None = None) -> None:
        super().__init__(config, name, path)
        self.sess = sess

    def reset(self, embodiments: list[Embodiment]) -> None:
        self._set_embodiments(embodiments)

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = self._check_obs(obs)
        return np.asarray(self.sess.run(None, {"obs": x, "emb": self._e})[0], dtype=np.float32)


def load_onnx_policy(path: Path, config: dict, threads: int = 1) -> LearnedPolicy:
    """The checkpoint's ``model.onnx`` as a policy (its hash and config already checked by the loader)."""
    path = Path(path)
    onnx_path = path / "model.onnx"
    sess = open_session(onnx_path, threads)
    arch = config["architecture"]
    if config["kind"] == "eabc":
        check_mlp_graph(sess, arch, onnx_path)
        return OnnxMLPPolicy(sess, config, name=path.name, path=path)
    cfg = gpt_config(arch)
    check_step_graph(sess, cfg, onnx_path)
    return OnnxSequencePolicy(sess, config, name=path.name, path=path)
