"""Gait measurements of simulated robots: swing apex, stance fraction, and the gait diagram.

Why here: the v2 gate (:mod:`.gate`) and ``experts gait`` read the same per-step foot heights and
contacts, so one recorder computes them for both.  Foot heights are the foot spheres' lowest points
above the ground (centre height minus the sphere radius): the env computes the foot centres from
``qpos`` by the robot's leg kinematics, which is where MuJoCo puts the foot geoms
(``tests/test_gate_v2.py::test_env_feet_are_the_foot_geoms``).  A swing is a stretch out of contact that
starts with a lift-off and ends with a touchdown while the robot is alive; its apex is its highest point.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: leg order of every array here (Cheetah-Software's)
FEET = ("FR", "FL", "HR", "HL")


class GaitRecorder:
    """Per-step contacts and foot heights of N robots, reduced to swing apexes and stance fractions."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.stance = np.zeros((n, 4))
        self.steps = np.zeros(n)
        self.apexes: list[float] = []  #: the apex of every completed swing [m]
        self.apex_rows: list[int] = []  #: the robot of each
        self._swing = np.zeros((n, 4), dtype=bool)  # a swing that began with a lift-off seen here
        self._apex = np.zeros((n, 4))
        self._last = None

    def add(self, contact: np.ndarray, height: np.ndarray, alive: np.ndarray) -> None:
        """One step: (N, 4) contact flags and foot heights above the ground [m], (N,) robots still counted."""
        contact = np.asarray(contact, dtype=bool)
        alive = np.asarray(alive, dtype=bool)
        self.stance += contact * alive[:, None]
        self.steps += alive
        if self._last is not None:
            lift = self._last & ~contact
            touch = self._swing & contact & alive[:, None]
            self.apexes.extend(self._apex[touch].tolist())
            self.apex_rows.extend(np.nonzero(touch)[0].tolist())
            self._swing = (self._swing | lift) & ~contact & alive[:, None]
            self._apex = np.where(lift, height, np.where(self._swing, np.maximum(self._apex, height), 0.0))
        self._last = contact

    def stance_fraction(self, rows=slice(None)) -> np.ndarray:
        """(4,) share of counted steps each foot was in contact, over the robots ``rows``."""
        return self.stance[rows].sum(axis=0) / max(float(self.steps[rows].sum()), 1.0)

    def apex_median(self) -> float:
        """Median swing apex [m] over every completed swing; 0 when no foot ever swung."""
        return float(np.median(self.apexes)) if self.apexes else 0.0


def foot_heights(env) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) contact flags and foot heights above the ground [m] of a :class:`sim_twin.env.LeggedEnv` now."""
    from sim_twin import robot

    s = env.base_state()
    return env.foot_contacts(s), s["feet"][:, :, 2] - robot.FOOT_RADIUS


def record_gait(act, embodiment, spec, command=(0.5, 0.0, 0.0), seconds: float = 2.0, settle_s: float = 1.0,
                seed: int = 0) -> dict:
    """One clean robot (task v2, or v3 for a policy that observes the own estimate; no randomisation, no pushes)
    under ``command``: foot heights and contacts over
    ``seconds`` after ``settle_s``, through the deployed clamp.  ``act`` maps (1, ``spec.obs_dim``) to (1, 12)."""
    from eat_deploy.learning.experts.envs import clean_env

    # one step longer than recorded: the time-out step resets the robot, and its state is the next episode's
    env = clean_env(spec, [embodiment], np.asarray(command, dtype=float), settle_s + seconds + 0.05, seed=seed,
                    pushes=False, task_name="v3" if spec.velocity_source == "own" else "v2")
    obs = env.reset()
    dt = env.cfg.policy_dt
    t, heights, contacts = [], [], []
    rec = GaitRecorder(1)
    for k in range(int(round((settle_s + seconds) / dt))):
        obs, _, term, _, _ = env.step(np.asarray(act(obs), dtype=np.float32))
        if term[0]:
            break
        c, h = foot_heights(env)
        if k * dt >= settle_s:
            t.append((k + 1) * dt - settle_s)
            heights.append(h[0])
            contacts.append(c[0])
            rec.add(c, h, np.ones(1, dtype=bool))
    return {"t": np.array(t), "height": np.array(heights).reshape(-1, 4),
            "contact": np.array(contacts, dtype=bool).reshape(-1, 4), "fell": bool(len(t) < round(seconds / dt)),
            "swing_apex_median_m": round(rec.apex_median(), 4),
            "stance_fraction": [round(float(v), 3) for v in rec.stance_fraction()],
            "command": [float(v) for v in command], "obs_dim": spec.obs_dim}


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True stretches of a boolean array."""
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True))


def plot_gait(rec: dict, out: Path, title: str) -> list[str]:
    """The gait diagram as a PNG: one row per foot, height over time with the stance shaded; the row labels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(7, 6))
    t, h, c = rec["t"], rec["height"] * 100, rec["contact"]
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.02
    top = max(float(h.max()) if h.size else 0.0, 1.0) * 1.1
    for i, ax in enumerate(axes):
        for a, b in _runs(c[:, i]):  # each stretch in contact, from half a step before to half a step after
            ax.axvspan(t[a] - dt / 2, t[b - 1] + dt / 2, color="0.85", lw=0)
        ax.plot(t, h[:, i], lw=1.2, color="tab:blue", marker=".", ms=3)
        ax.set_ylim(min(float(h[:, i].min()) if h.size else 0.0, 0.0) - 0.2, top)
        ax.set_ylabel(f"{FEET[i]}\ncm")
    axes[-1].set_xlabel("time s (grey: in contact)")
    axes[0].set_title(title, fontsize=9)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return [ax.get_ylabel().split("\n")[0] for ax in axes]


def gait_diagram(policy, embodiment, out: Path, command=(0.5, 0.0, 0.0), seconds: float = 2.0,
                 settle_s: float = 1.0, seed: int = 0) -> dict:
    """``experts gait``: record a policy on a shape and write its gait diagram; the gait figures and the rows."""
    from eat_deploy.control.policy_step import ObsSpec

    spec = ObsSpec.of(policy)
    if hasattr(policy, "reset"):
        policy.reset([embodiment])
    rec = record_gait(policy.act, embodiment, spec, command, seconds, settle_s, seed)
    name = getattr(policy, "name", "policy")
    title = (f"{name} on {tuple(embodiment.to_list())}, command {tuple(rec['command'])}"
             f" ({spec.obs_dim}-D obs): swing apex median {rec['swing_apex_median_m'] * 100:.1f} cm")
    rows = plot_gait(rec, out, title)
    return {"out": str(out), "rows": rows, "policy": name, "embodiment": embodiment.to_list(),
            "seconds": seconds, "settle_s": settle_s, "fell": rec["fell"], "command": rec["command"],
            "swing_apex_median_m": rec["swing_apex_median_m"], "stance_fraction": rec["stance_fraction"],
            "obs_dim": spec.obs_dim}
