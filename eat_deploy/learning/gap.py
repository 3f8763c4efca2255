"""The reality-gap evaluation: policies in the twin under one perturbation at a time (``eat-deploy eval --perturb``).

Each episode is the robot's own stack, built as ``eat-deploy demo`` builds it
(:func:`~eat_deploy.control.in_process.build_in_process`, given the perturbed twin): a
:class:`sim_twin.twin.Twin` behind :class:`sim_twin.server.TwinServer` and the
:class:`~eat_deploy.control.controller.Controller` in lock step over ``memq://``
(:class:`~eat_deploy.control.runners.InProcessLoop`): stand-up, the policy at once (``auto_go``), the
controller's policy step and safety checks, the controlled stop after ``seconds``.  The twin has the
Cheetah-Software sensor noise (:class:`sim_twin.twin.SensorNoise`) seeded with ``seed + trial``, so trials
differ; a rough patch is drawn from the same seed.

A perturbation is ``KEY=VALUE[,KEY=VALUE...]`` (:data:`KEYS`); each key is a parameter of the twin part
that owns it (latency, actuator gain scales, ground, trunk payload, IMU mounting, encoder offsets,
estimator): nothing here models physics.  Scores, from the twin's ground truth: ``distance_m``, the
trunk's forward travel under the policy (to the first fall if it fell); ``fell``, the twin's fall test
(:meth:`~sim_twin.twin.Twin.fallen`) at any step under the policy, or the controller's own fall flag (not
after the controlled stop, where the damped robot sinks onto its belly); on a sill,
``crossed``: all four feet got past the sill before any fall.

:data:`GAP_SUITE` is the fixed set ``--suite gap`` runs: each value lies outside what the bundled experts
(and so the datasets and every bundled policy) were trained on, the legged_gym randomisation of
:class:`sim_twin.randomization.Randomization` (friction 0.5-1.25, added mass -1..1 kg at the CoM, pushes;
no latency, nominal gains, no sensor offsets, ground truth, flat ground).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eat_deploy.errors import UserError
from eat_deploy.learning.evaluate import save_figure, write_result

#: key -> (lo, hi, what) for numbers; key -> choices for words
NUMBERS: dict[str, tuple[float, float, str]] = {
    "latency_ms": (0.0, 200.0, "command latency [ms]"),
    "knee_gain": (0.1, 5.0, "factor on the knees' kp and kd"),
    "kp_scale": (0.1, 5.0, "factor on every joint's kp"),
    "friction": (0.05, 5.0, "ground friction"),
    "payload_kg": (0.0, 20.0, "mass on the trunk [kg]"),
    "payload_x_m": (-0.3, 0.3, "payload position ahead of the trunk CoM [m]"),
    "imu_bias_deg": (-30.0, 30.0, "IMU mounting tilt about the body y axis (pitch) [deg]"),
    "joint_offset_rad": (-0.3, 0.3, "encoder zero error on every joint [rad]"),
    "rough_cm": (0.0, 20.0, "tile height range of terrain=rough [cm]"),
    "sill_cm": (0.0, 30.0, "sill height of terrain=sill [cm]"),
}
#: ``velocity``: what the controller's policy observes (``run --velocity``); the twin always publishes the robot's
#: own estimate on state_estimator, as the robot does
WORDS: dict[str, tuple[str, ...]] = {"velocity": ("own", "robot"), "terrain": ("flat", "rough", "sill")}
KEYS = (*NUMBERS, *WORDS)
DEFAULT_ROUGH_CM = 2.0
DEFAULT_SILL_CM = 4.0

#: the gap suite: (perturbation, the training value it departs from)
GAP_SUITE: tuple[tuple[str, str], ...] = (
    ("latency_ms=20", "0 ms"),
    ("knee_gain=1.6", "x1 (the belt-ratio question, robot.md)"),
    ("kp_scale=0.7", "x1"),
    ("friction=0.3", "0.5-1.25"),
    ("payload_kg=3", "-1..1 kg"),
    ("payload_kg=1,payload_x_m=0.1", "at the CoM"),
    ("imu_bias_deg=3", "0 deg"),
    ("joint_offset_rad=0.05", "0 rad"),
    ("velocity=robot", "the own estimate (v1 policies: ground truth)"),
    ("terrain=rough,rough_cm=2", "flat"),
    ("terrain=sill,sill_cm=4", "flat"),
)
SUITES = {"gap": GAP_SUITE}
NOMINAL = "nominal"
#: the target on each perturbation: this share of the nominal distance, at most this fall rate
KEEP_DISTANCE = 0.8
MAX_FALL_RATE = 0.05


@dataclass(frozen=True)
class Perturbation:
    """One parsed ``--perturb`` (``values`` empty: the nominal twin)."""

    values: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        return ",".join(f"{k}={_fmt(v)}" for k, v in self.values.items()) or NOMINAL

    def terrain(self, seed: int = 0):
        from sim_twin.terrain import Terrain

        v = self.values
        return Terrain(v.get("terrain", "flat"), friction=v.get("friction", 1.0),
                       rough_height=v.get("rough_cm", DEFAULT_ROUGH_CM) / 100.0,
                       sill_height=v.get("sill_cm", DEFAULT_SILL_CM) / 100.0, seed=seed)

    def twin_kwargs(self, seed: int = 0) -> dict:
        """Keyword arguments of :class:`sim_twin.twin.Twin` for this perturbation (terrain drawn from ``seed``)."""
        from sim_twin.actuation import ActuatorParams
        from sim_twin.randomization import KNEE

        v = self.values
        knee = np.where(KNEE, v.get("knee_gain", 1.0), 1.0)
        kw = {"terrain": self.terrain(seed), "latency_s": v.get("latency_ms", 0.0) / 1000.0,
              "payload_kg": v.get("payload_kg", 0.0), "payload_offset": (v.get("payload_x_m", 0.0), 0.0, 0.0),
              "imu_tilt": (0.0, math.radians(v.get("imu_bias_deg", 0.0)), 0.0),
              "joint_offset": v.get("joint_offset_rad", 0.0)}
        if "knee_gain" in v or "kp_scale" in v:
            kw["actuator"] = ActuatorParams(kp_scale=knee * v.get("kp_scale", 1.0), kd_scale=knee.astype(float))
        return kw

    @property
    def sill_far_x(self) -> float | None:
        """Where the sill ends along the path [m] (None off a sill)."""
        if self.values.get("terrain") != "sill":
            return None
        from sim_twin.terrain import SILL_DEPTH

        t = self.terrain()
        return t.sill_distance + SILL_DEPTH


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def parse_perturb(text: str) -> Perturbation:
    """``KEY=VALUE[,KEY=VALUE...]`` strictly: an unknown or repeated key, a bad or out-of-range value is a
    one-line :class:`UserError` with exit code 2."""
    if not text.strip():
        raise UserError("--perturb: give KEY=VALUE[,KEY=VALUE...]", 2)
    values: dict = {}
    for item in text.split(","):
        key, sep, raw = (s.strip() for s in item.partition("="))
        if not sep or not key or not raw:
            raise UserError(f"--perturb: {item.strip()!r} is not KEY=VALUE", 2)
        if key in values:
            raise UserError(f"--perturb: {key} given twice", 2)
        if key in WORDS:
            if raw not in WORDS[key]:
                raise UserError(f"--perturb: {key} must be one of {', '.join(WORDS[key])}, got {raw!r}", 2)
            values[key] = raw
        elif key in NUMBERS:
            lo, hi, what = NUMBERS[key]
            try:
                x = float(raw)
            except ValueError:
                x = math.nan
            if not (math.isfinite(x) and lo <= x <= hi):
                raise UserError(f"--perturb: {key} ({what}) must be a number in [{lo:g}, {hi:g}], got {raw!r}", 2)
            values[key] = x
        else:
            raise UserError(f"--perturb: unknown key {key!r} (keys: {', '.join(KEYS)})", 2)
    for key, kind in (("rough_cm", "rough"), ("sill_cm", "sill")):
        if key in values and values.get("terrain") != kind:
            raise UserError(f"--perturb: {key} needs terrain={kind}", 2)
    if "payload_x_m" in values and not values.get("payload_kg"):
        raise UserError("--perturb: payload_x_m needs payload_kg > 0 (where the payload sits)", 2)
    return Perturbation(values)


def perturbations(perturb: list[str] | None, suite: str | None) -> list[Perturbation]:
    """The nominal twin, then the suite's perturbations and those of ``--perturb`` (in that order)."""
    if suite is not None and suite not in SUITES:
        raise UserError(f"--suite must be one of {', '.join(SUITES)}, got {suite!r}", 2)
    out = [Perturbation()]
    texts = [t for t, _ in SUITES[suite]] if suite else []
    for p in [parse_perturb(t) for t in (*texts, *(perturb or []))]:
        if p.label not in {q.label for q in out}:
            out.append(p)
    return out


# --- one episode: the controller and the twin in lock step ---------------------------------------------------
def run_episode(policy, embodiment, perturbation: Perturbation, *, seconds: float, seed: int,
                allow_extrapolation: bool = False, command=None) -> dict:
    """One episode in a perturbed twin (module docstring): distance, fell, crossed, policy seconds."""
    from eat_deploy.control.in_process import build_in_process
    from eat_deploy.control.modes import Mode
    from sim_twin import robot
    from sim_twin.twin import TWIN_DT, SensorNoise, Twin

    twin = Twin(embodiment, dt=TWIN_DT, noise=SensorNoise(), seed=seed, estimator="robot",
                **perturbation.twin_kwargs(seed))
    loop, ctrl, server, _ = build_in_process(
        policy, embodiment, seconds=seconds, twin=twin,
        config_overrides={"allow_extrapolation": allow_extrapolation, "command": command,
                          "velocity": perturbation.values.get("velocity", "own")})
    x0 = float(twin.base_position[0])
    sill = perturbation.sill_far_x
    feet = [twin.model.site(f"{leg}_foot").id for leg in robot.LEGS]
    track = {"fell_x": None, "last_x": x0, "crossed": False}

    def watch(c) -> None:
        """Under the policy only: after the controlled stop the damped robot sinks and slides."""
        if c.mode != Mode.POLICY or track["fell_x"] is not None:
            return
        x = float(twin.base_position[0])
        track["last_x"] = x
        if twin.fallen():
            track["fell_x"] = x
        elif sill is not None and twin.data.site_xpos[feet, 0].min() > sill + robot.FOOT_RADIUS:
            track["crossed"] = True

    try:
        loop.run(on_step=watch)
    finally:
        ctrl.close()
        server.close()
    summary = ctrl.summary()
    if summary["policy_steps"] == 0 and summary["exit_code"]:
        raise UserError(f"{getattr(policy, 'name', 'policy')}: {summary['stop_reason']}", summary["exit_code"])
    fell = track["fell_x"] is not None or bool(summary["fell"])
    end_x = track["fell_x"] if track["fell_x"] is not None else track["last_x"]
    out = {"distance_m": round(end_x - x0, 4), "fell": fell, "seconds": summary["seconds"],
           "stop_reason": summary["stop_reason"]}
    if sill is not None:
        out["crossed"] = track["crossed"]
    return out


# --- the evaluation -----------------------------------------------------------------------------------------
def evaluate_gap(policies: list[str], perturbs: list[Perturbation], embodiment, *, trials: int = 3,
                 seconds: float = 10.0, seed: int = 0, allow_extrapolation: bool = False, command=None,
                 suite: str | None = None, progress: bool = False, log=None) -> dict:
    """Every policy x perturbation x trial; per cell the mean distance, its std over trials, the fall rate and
    (per perturbation) the share of the policy's nominal distance and whether the target holds."""
    from eat_deploy.control.setup import check_command_fits
    from eat_deploy.learning.evaluate import policy_label
    from eat_deploy.policy.base import load_policy

    if trials < 1:
        raise UserError("--trials must be >= 1")
    if not policies:
        raise UserError("give at least one --policy")
    taken: set[str] = set()
    loaded = [(policy_label(p, taken), p, load_policy(p)) for p in policies]
    for _, _, pol in loaded:
        check_command_fits(pol, command)
    res: dict = {"mode": "twin", "suite": suite, "embodiment": embodiment.to_list(), "trials": trials,
                 "seconds": seconds, "seed": seed, "allow_extrapolation": allow_extrapolation,
                 "command": list(command) if command is not None else None,
                 "perturbations": [p.label for p in perturbs],
                 "training_values": {t: v for t, v in SUITES.get(suite or "", ())},
                 "target": {"keep_distance": KEEP_DISTANCE, "max_fall_rate": MAX_FALL_RATE}, "policies": {}}
    prog = task = None
    if progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        prog = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                        transient=True)
        task = prog.add_task("gap", total=len(loaded) * len(perturbs) * trials)
        prog.start()
    t_all = time.time()
    try:
        for label, spec, pol in loaded:
            t0 = time.time()
            cells = {}
            for pert in perturbs:
                eps = []
                for tr in range(trials):
                    if prog:
                        prog.update(task, description=f"{label} {pert.label} {tr + 1}/{trials}")
                    eps.append(run_episode(pol, embodiment, pert, seconds=seconds, seed=seed + tr,
                                           allow_extrapolation=allow_extrapolation, command=command))
                    if prog:
                        prog.advance(task)
                cells[pert.label] = summarize_cell(eps)
            mark_targets(cells)
            res["policies"][label] = {"spec": spec, "kind": pol.config.get("kind"), "cells": cells,
                                      "wall_s": round(time.time() - t0, 1)}
            if log:
                log(f"{label}: nominal {cells[NOMINAL]['distance_m']:.2f} m, "
                    f"{sum(c.get('pass', False) for c in cells.values())}/{len(cells) - 1} perturbations on target, "
                    f"{time.time() - t0:.0f} s")
    finally:
        if prog:
            prog.stop()
    res["wall_s"] = round(time.time() - t_all, 1)
    return res


def summarize_cell(eps: list[dict]) -> dict:
    dist = np.array([e["distance_m"] for e in eps])
    cell = {"distance_m": round(float(dist.mean()), 3), "distance_std": round(float(dist.std()), 3),
            "fall_rate": round(float(np.mean([e["fell"] for e in eps])), 3), "episodes": len(eps),
            "per_trial_m": [round(float(d), 3) for d in dist]}
    if "crossed" in eps[0]:
        cell["crossed"] = int(sum(e["crossed"] for e in eps))
    return cell


def mark_targets(cells: dict) -> None:
    """Each perturbation's share of the nominal distance and whether it keeps >= 80 % with <= 5 % falls."""
    nominal = cells[NOMINAL]["distance_m"]
    for label, c in cells.items():
        if label == NOMINAL:
            continue
        c["of_nominal"] = round(c["distance_m"] / nominal, 3) if nominal > 0 else None
        c["pass"] = bool(c["of_nominal"] is not None and c["of_nominal"] >= KEEP_DISTANCE
                         and c["fall_rate"] <= MAX_FALL_RATE)


# --- outputs ------------------------------------------------------------------------------------------------
def bars(res: dict, out: Path) -> Path:
    """Grouped bars: distance per perturbation (groups) and policy (bars), falls marked; a fall-rate panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(res["policies"])
    labels = res["perturbations"]
    x = np.arange(len(labels))
    w = 0.8 / max(1, len(names))
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(max(8.0, 0.9 * len(labels) + 2), 7.5), sharex=True,
                                  gridspec_kw={"height_ratios": [2.2, 1]})
    for i, n in enumerate(names):
        cells = res["policies"][n]["cells"]
        d = [cells[lb]["distance_m"] for lb in labels]
        s = [cells[lb]["distance_std"] for lb in labels]
        f = [cells[lb]["fall_rate"] for lb in labels]
        off = x - 0.4 + w * (i + 0.5)
        ax.bar(off, d, w, yerr=s, capsize=2, label=n)
        ax2.bar(off, [100 * v for v in f], w, label=n)
    ref = "eat" if "eat" in names else names[0]  # the target line: 80 % of this policy's nominal distance
    nom = res["policies"][ref]["cells"][NOMINAL]["distance_m"]
    ax.axhline(KEEP_DISTANCE * nom, color="k", ls=":", lw=1, label=f"{int(KEEP_DISTANCE * 100)} % of {ref} nominal")
    ax2.axhline(100 * MAX_FALL_RATE, color="k", ls=":", lw=1)
    ax.set_ylabel("distance [m]")
    ax2.set_ylabel("falls [%]")
    ax2.set_ylim(0, 105)
    ax2.set_xticks(x, [lb.replace(",", "\n") for lb in labels], fontsize=7, rotation=30, ha="right")
    ax.legend(fontsize=7, ncol=min(5, len(names) + 1))
    e = ",".join(f"{v:g}" for v in res["embodiment"])
    ax.set_title(f"reality gap in the twin: shape ({e}), {res['trials']} trial(s) x {res['seconds']:g} s per bar",
                 fontsize=9)
    return save_figure(fig, out)


def write_gap_outputs(res: dict, out_dir: Path) -> dict:
    return write_result(res, out_dir, "gap", lambda r: bars(r, Path(out_dir) / "gap.png"))


def table(res: dict) -> str:
    """The markdown table: one row per perturbation, per policy its distance (share of nominal) and falls."""
    names = list(res["policies"])
    head = "| perturbation | trained on | " + " | ".join(names) + " |"
    lines = [head, "|" + "---|" * (len(names) + 2)]
    trained = res.get("training_values") or {}
    for lb in res["perturbations"]:
        row = [f"`{lb}`", trained.get(lb, "" if lb != NOMINAL else "")]
        for n in names:
            c = res["policies"][n]["cells"][lb]
            txt = f"{c['distance_m']:.2f} m"
            if c.get("of_nominal") is not None:
                txt += f" ({100 * c['of_nominal']:.0f} %)"
            txt += f", {100 * c['fall_rate']:.0f} % falls"
            if "crossed" in c:
                txt += f", crossed {c['crossed']}/{c['episodes']}"
            row.append(txt)
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)
