"""A policy's validated envelope: the embodiment box where it was measured to walk (``eat-deploy policy envelope``).

A policy's training range says which shapes it saw; the envelope says where it was *measured* to walk:
the largest axis-aligned box of a product grid in which every measured cell falls at or below the clean
target (:data:`TARGET_FALL_RATE`, "EAT falls <= 2 % clean").  ``run`` and ``demo`` accept any
shape inside it (:func:`eat_deploy.control.safety.judge_embodiment`), and refuse outside it.

Measurement: per cell ``agents`` robots of :func:`eat_deploy.learning.evaluate.rollout` (the controller's
own step, batched), first episode of ``seconds``.  A fall is the env's termination (trunk contact) or a
tilt at the controller's trip (:data:`~eat_deploy.control.safety.TILT_LIMIT_RAD`), the point where ``run``
damps.  Settings (:data:`SETTINGS`): ``nominal`` is the twin ``run``/``demo`` face (no randomisation, no
observation noise, flat ground), ``clean`` is ``eat-deploy eval``'s clean (the training randomisation).
With a handful of agents a cell passes only with no fall at all: the rate is a count, not a tight estimate.
"""

from __future__ import annotations

import datetime as dt
import itertools
import json
import math
import os
import platform
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from eat_deploy.learning.evaluate import save_figure
from sim_twin.embodiment import FIELDS, STOCK, Embodiment, EmbodimentBox, EmbodimentError

#: the clean fall-rate target (EAT falls <= 2 % clean): a cell above it is outside the envelope
TARGET_FALL_RATE = 0.02
#: the default grid: paper80's torsos and tibias, the stock 0.195 m tibia, the off-grid 0.175 m and a
#: torso just outside the trained 0.2-0.4 at each end (tibias under 0.15 are shorter than any expert's)
TORSOS = (0.175, 0.2, 0.25, 0.3, 0.35, 0.4, 0.425)
TIBIAS = (0.15, 0.175, 0.195, 0.2, 0.25, 0.3)
SETTINGS = ("nominal", "clean")


def product_grid(torsos: Iterable[float], fronts: Iterable[float], hinds: Iterable[float]) -> list[Embodiment]:
    """Every buildable shape of the product grid (a shape whose legs would collide is no robot: skipped)."""
    shapes = []
    for t, f, h in itertools.product(sorted(set(torsos)), sorted(set(fronts)), sorted(set(hinds))):
        try:
            shapes.append(Embodiment(t, f, h))
        except EmbodimentError:
            pass
    return shapes


def setting_args(setting: str) -> dict:
    """``rollout`` keywords of a setting: its randomisation and the env overrides (tilt trip, obs noise)."""
    from eat_deploy.control.safety import TILT_LIMIT_RAD
    from eat_deploy.errors import UserError
    from sim_twin.randomization import Randomization

    if setting not in SETTINGS:
        raise UserError(f"--setting must be one of {', '.join(SETTINGS)}, got {setting!r}")
    tilt = {"tilt_limit_deg": math.degrees(TILT_LIMIT_RAD)}
    if setting == "nominal":
        return {"noisy": False, "rand": Randomization.off(), "env_overrides": {**tilt, "obs_noise": 0.0}}
    return {"noisy": False, "rand": None, "env_overrides": {**tilt, "obs_noise": 1.0}}


def protocol(setting: str, agents: int, seconds: float, seed: int, trials: int = 1) -> dict:
    """What a measurement did, in words and numbers (stored next to the box)."""
    words = {
        "nominal": "the nominal twin run/demo face: no domain randomisation, no observation noise, flat ground",
        "clean": "eval's clean setting: the training randomisation (friction, added mass, pushes, observation noise)",
    }[setting]
    return {"setting": setting, "description": words + "; the controller's own step (action check, target clamp); "
            "legged_gym's random initial state; a fall is trunk contact or a tilt at the controller's 0.5 rad trip",
            "trials": trials, "agents": agents, "episodes_per_cell": trials * agents, "seconds": seconds,
            "seed": seed, "target_fall_rate": TARGET_FALL_RATE}


def measure(policy: str, shapes: Sequence[Embodiment], *, setting: str = "nominal", agents: int = 4,
            trials: int = 1, seconds: float = 10.0, seed: int = 0, nthread: int = 1) -> dict:
    """Fall rate and distance per cell of ``policy`` (bundled name or checkpoint path) over ``shapes``."""
    from eat_deploy.errors import UserError
    from eat_deploy.learning.evaluate import rollout
    from eat_deploy.policy.base import load_policy

    if agents < 1 or trials < 1 or seconds <= 0:
        raise UserError("--agents and --trials must be >= 1 and --seconds positive")
    if not shapes:
        raise UserError("the grid holds no buildable shape")
    kwargs = setting_args(setting)
    pol = load_policy(policy, backend="torch")
    t0 = time.time()
    runs = [rollout(pol, list(shapes), agents, seconds=seconds, seed=seed + tr, nthread=nthread, **kwargs)
            for tr in range(trials)]
    fell = np.concatenate([r["fell"] for r in runs], axis=1)  # (cells, trials x agents)
    dist = np.concatenate([r["distance"] for r in runs], axis=1)
    cells = [{"shape": e.to_list(), "fall_rate": round(float(fell[c].mean()), 4),
              "falls": int(fell[c].sum()), "episodes": int(fell.shape[1]),
              "distance_m": round(float(dist[c].mean()), 3)} for c, e in enumerate(shapes)]
    return {"policy": str(policy), "protocol": protocol(setting, agents, seconds, seed, trials), "cells": cells,
            "fall_rate": round(float(fell.mean()), 4), "wall_s": round(time.time() - t0, 1)}


# --- the box ---------------------------------------------------------------------------------------------
def _buildable(point: tuple[float, float, float]) -> bool:
    try:
        Embodiment(*point)
    except EmbodimentError:
        return False
    return True


def largest_box(fall_rates: dict[tuple[float, float, float], float], target: float = TARGET_FALL_RATE,
                contain: Embodiment | None = STOCK,
                buildable: Callable[[tuple[float, float, float]], bool] = _buildable) -> EmbodimentBox | None:
    """The largest axis-aligned box, corners on the grid, in which every cell falls at most ``target``.

    ``fall_rates``: (torso, front, hind) -> fall rate of the measured cells; the grid is the product of
    their values per axis.  A grid point that was not measured counts as failing unless it is no robot
    (``buildable`` False: a body that cannot be built is never asked for).  Largest: by volume, then by
    cells (a box one value thick has no volume).  Among boxes that contain ``contain`` when any does, else
    among all; None when no cell passes.
    """
    axes = [sorted({float(p[i]) for p in fall_rates}) for i in range(len(FIELDS))]
    if not all(axes):
        return None
    bad = np.zeros([len(a) for a in axes], dtype=np.int64)
    count = np.zeros_like(bad)
    for ijk in itertools.product(*(range(len(a)) for a in axes)):
        point = tuple(axes[d][ijk[d]] for d in range(3))
        rate = fall_rates.get(point)
        if rate is None:
            bad[ijk] = int(buildable(point))
        else:
            bad[ijk] = int(not rate <= target)
            count[ijk] = 1
    sum_bad, sum_count = (np.pad(a, ((1, 0),) * 3).cumsum(0).cumsum(1).cumsum(2) for a in (bad, count))

    def total(s: np.ndarray, lo: tuple[int, ...], hi: tuple[int, ...]) -> int:  # inclusion-exclusion, hi exclusive
        (a, b, c), (x, y, z) = lo, hi
        return int(s[x, y, z] - s[a, y, z] - s[x, b, z] - s[x, y, c] + s[a, b, z] + s[a, y, c] + s[x, b, c]
                   - s[a, b, c])

    spans = [[(i, j) for i in range(len(a)) for j in range(i, len(a))] for a in axes]
    best, best_any = None, None
    for box in itertools.product(*spans):
        lo, hi = tuple(b[0] for b in box), tuple(b[1] + 1 for b in box)
        cells = total(sum_count, lo, hi)
        if cells == 0 or total(sum_bad, lo, hi):
            continue
        low = tuple(axes[d][box[d][0]] for d in range(3))
        high = tuple(axes[d][box[d][1]] for d in range(3))
        score = (round(math.prod(h - lo_ for lo_, h in zip(low, high, strict=True)), 12), cells)
        candidate = (score, EmbodimentBox(low, high))
        if best_any is None or score > best_any[0]:
            best_any = candidate
        if contain is not None and EmbodimentBox(low, high).contains(contain) and (best is None or score > best[0]):
            best = candidate
    chosen = best or best_any
    return None if chosen is None else chosen[1]


def rates_of(result: dict) -> dict[tuple[float, float, float], float]:
    """(torso, front, hind) -> fall rate of a :func:`measure` result."""
    return {tuple(float(v) for v in c["shape"]): float(c["fall_rate"]) for c in result["cells"]}


def envelope_record(result: dict, box: EmbodimentBox | None, command: str) -> dict:
    """The ``envelope`` entry of a policy's config.json: the box, the protocol, and when, where and how."""
    rates = rates_of(result)
    inside = [r for p, r in rates.items() if box is not None and box.contains(Embodiment(*p))]
    return {
        "box": None if box is None else [list(box.low), list(box.high)],
        "protocol": result["protocol"],
        "cells": len(rates), "cells_passing": sum(r <= TARGET_FALL_RATE for r in rates.values()),
        "cells_in_box": len(inside), "grid_fall_rate": result["fall_rate"],
        "axes": {name: sorted({p[i] for p in rates}) for i, name in enumerate(FIELDS)},
        "measured": {"date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"), "machine": machine(),
                     "wall_s": result["wall_s"], "command": command},
    }


def machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"


def write_envelope(config_path: Path, record: dict) -> None:
    """Store ``record`` as the ``envelope`` key of ``config_path``, keeping the file's indent and every other key."""
    text = config_path.read_text(encoding="utf-8")
    second = text.splitlines()[1] if text.count("\n") > 1 else ""
    indent = max(1, len(second) - len(second.lstrip(" ")))
    config = json.loads(text)
    config["envelope"] = record
    tmp = config_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(config, indent=indent) + "\n", encoding="utf-8")
    tmp.replace(config_path)


# --- output ----------------------------------------------------------------------------------------------
def table(result: dict, box: EmbodimentBox | None) -> str:
    """One row per (front, hind) pair, one column per torso: falls/episodes, ``*`` inside the box."""
    rates = {tuple(c["shape"]): c for c in result["cells"]}
    torsos = sorted({p[0] for p in rates})
    pairs = sorted({(p[1], p[2]) for p in rates})
    lines = ["front  hind  | " + " ".join(f"{t:>7g}" for t in torsos)]
    for f, h in pairs:
        row = []
        for t in torsos:
            c = rates.get((t, f, h))
            if c is None:
                row.append(f"{'-':>7}")
                continue
            mark = "*" if box is not None and box.contains(Embodiment(t, f, h)) else " "
            row.append(f"{c['falls']:>3d}/{c['episodes']:<2d}{mark}")
        lines.append(f"{f:<6g} {h:<5g} | " + " ".join(row))
    lines.append("falls/episodes per cell; * inside the envelope" if box is not None else "falls/episodes per cell")
    return "\n".join(lines)


def plot(result: dict, box: EmbodimentBox | None, out: Path) -> Path:
    """Fall rate per cell (rows torso, columns front/hind tibia), cells inside the box outlined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    rates = {tuple(c["shape"]): c["fall_rate"] for c in result["cells"]}
    torsos = sorted({p[0] for p in rates}, reverse=True)
    pairs = sorted({(p[1], p[2]) for p in rates})
    m = np.full((len(torsos), len(pairs)), np.nan)
    for (t, f, h), r in rates.items():
        m[torsos.index(t), pairs.index((f, h))] = r
    fig, ax = plt.subplots(figsize=(max(6.0, 0.32 * len(pairs) + 2.0), 0.45 * len(torsos) + 1.6))
    im = ax.imshow(m, cmap="RdYlGn_r", vmin=0, vmax=1, aspect="auto")
    for i, t in enumerate(torsos):
        for j, (f, h) in enumerate(pairs):
            if box is not None and (t, f, h) in rates and box.contains(Embodiment(t, f, h)):
                ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="black", lw=1.5))
    ax.set_yticks(range(len(torsos)), [f"{t:g}" for t in torsos], fontsize=7)
    ax.set_xticks(range(len(pairs)), [f"{f:g}\n{h:g}" for f, h in pairs], fontsize=5)
    ax.set_ylabel("torso [m]", fontsize=8)
    ax.set_xlabel("front tibia / hind tibia [m]", fontsize=8)
    p = result["protocol"]
    where = "no box" if box is None else f"box {list(box.low)} - {list(box.high)} (outlined)"
    ax.set_title(f"{Path(result['policy']).name}: fall rate per cell, {p['setting']}, {p['episodes_per_cell']} "
                 f"episodes x {p['seconds']:g} s; {where}", fontsize=8)
    fig.colorbar(im, ax=ax, fraction=0.02, pad=0.01)
    return save_figure(fig, out)
