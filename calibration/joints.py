"""Joint zero offsets: measured from a log of the robot held in a known calibration pose.

Convention: ``offset = q_measured - q_true`` per joint (robot order, robot sign convention), so

    q_true  = apply_offsets(q_measured)     = q_measured - offset   (every leg_control_data)
    q_sent  = command_offsets(q_des_true)   = q_des + offset        (every spi_debug_cmd q_des)

Calibration poses (docs/calibration.md):

* ``fold`` (default): the robot lies on its belly with every leg folded against its stops, the
  Cheetah-Software fold pose (abad 0, hip -1.4, knee 2.7 rad; ``sim_twin.robot.FOLD_POSE``);
* ``straight``: the robot hangs on the stand, legs straight down (all joints 0).

The offsets file (JSON; ``calibrate joints`` writes ``./runs/calibrate/joint_offsets.json`` by default,
:func:`load_offsets` reads it before the bundled ``calibration/data/joint_offsets.json``)::

    {"format": "eat-deploy joint offsets", "version": 1, "convention": "offset = q_measured - q_true",
     "joint_order": ["FR_abad", ...], "offsets": [12 rad], "pose": "fold", "reference_q": [12],
     "measured_q": [12], "std_rad": [12], "samples": N, "window_s": [t0, t1], "log": PATH,
     "date": ISO-8601, "operator": NAME}

Only ``offsets`` is needed to load it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from calibration import DATA_DIR, WORK_DIR, find_calibration, read_json
from lcm_types.channels import LEG_DATA
from sim_twin import robot

FORMAT = "eat-deploy joint offsets"
VERSION = 1
FILE_NAME = "joint_offsets.json"
#: the bundled offsets (read-only; ``calibrate joints`` writes ./runs/calibrate/joint_offsets.json)
DEFAULT_PATH = DATA_DIR / FILE_NAME
#: where ``calibrate joints`` writes by default, below the working directory
WORK_PATH = WORK_DIR / FILE_NAME
POSES = {"fold": robot.FOLD_POSE, "straight": np.zeros(robot.NUM_JOINTS)}
#: the calibration pose must be held this still [rad] (std over the window)
MAX_STD_RAD = 0.01
#: larger offsets are refused: the robot is not in the pose, or a joint slipped by a whole tooth
MAX_OFFSET_RAD = 0.5
WARN_OFFSET_RAD = 0.15

_loaded: np.ndarray | None = None


class OffsetError(ValueError):
    """An unusable offsets file or calibration log."""


def load_offsets(path: str | Path | None = None) -> np.ndarray:
    """The 12 offsets [rad] from an offsets file.  Default: ``./runs/calibrate/joint_offsets.json``
    (what ``calibrate joints`` writes), else the bundled ``calibration/data/joint_offsets.json``,
    else zeros.  Also remembered for :func:`apply_offsets`."""
    global _loaded
    p = Path(path) if path is not None else find_calibration(FILE_NAME)
    if p is None:
        _loaded = np.zeros(robot.NUM_JOINTS)
        return _loaded.copy()
    raw = read_json(p, "joint offsets", OffsetError)
    if not isinstance(raw, dict) or "offsets" not in raw:
        raise OffsetError(f'{p}: a joint offsets file needs an "offsets": [12 numbers] key')
    try:
        off = np.asarray(raw["offsets"], dtype=np.float64)
    except (TypeError, ValueError):
        raise OffsetError(f"{p}: offsets must be 12 numbers") from None
    if off.shape != (robot.NUM_JOINTS,) or not np.all(np.isfinite(off)):
        raise OffsetError(f"{p}: offsets must be 12 finite numbers, got shape {off.shape}")
    if np.any(np.abs(off) > MAX_OFFSET_RAD):
        raise OffsetError(f"{p}: an offset beyond {MAX_OFFSET_RAD} rad ({np.abs(off).max():.3f}): recalibrate")
    _loaded = off
    return off.copy()


def _offsets(offsets) -> np.ndarray:
    if offsets is not None:
        return np.asarray(offsets, dtype=np.float64)
    return _loaded if _loaded is not None else np.zeros(robot.NUM_JOINTS)


def apply_offsets(q: np.ndarray, offsets: np.ndarray | None = None) -> np.ndarray:
    """Measured joint angles -> true joint angles: ``q - offsets`` (default: the last loaded)."""
    return np.asarray(q, dtype=np.float64) - _offsets(offsets)


def command_offsets(q_des: np.ndarray, offsets: np.ndarray | None = None) -> np.ndarray:
    """True joint targets -> the targets to send: ``q_des + offsets`` (the inverse of apply_offsets)."""
    return np.asarray(q_des, dtype=np.float64) + _offsets(offsets)


def describe(offsets: np.ndarray) -> str:
    """One line for the controller's start-up banner."""
    off = np.asarray(offsets)
    if not np.any(off):
        return "joint offsets: none (all zero)"
    worst = int(np.argmax(np.abs(off)))
    return (f"joint offsets: max {off[worst]:+.4f} rad at {robot.JOINT_NAMES[worst]}; "
            + " ".join(f"{v:+.3f}" for v in off))


def measure_offsets(events, pose: str = "fold", window_s: float = 1.0) -> dict:
    """Offsets from the stillest ``window_s`` of ``leg_control_data`` in a log."""
    from lcm_types.fast import decode_leg_control_data

    if pose not in POSES:
        raise OffsetError(f"unknown calibration pose {pose!r} (known: {', '.join(POSES)})")
    t, q = [], []
    for e in events:
        if e.channel == LEG_DATA:
            try:
                q.append(decode_leg_control_data(e.data)["q"].astype(np.float64))
            except ValueError:
                continue
            t.append(e.timestamp / 1e6)
    if len(q) < 10:
        raise OffsetError(f"the log has {len(q)} leg_control_data messages; need a still stretch of the pose")
    t_arr, q_arr = np.array(t), np.array(q)
    order = np.argsort(t_arr, kind="stable")
    t_arr, q_arr = t_arr[order], q_arr[order]
    span = t_arr[-1] - t_arr[0]
    win = min(window_s, span) if span > 0 else 0.0
    best = None
    step = max(1, len(t_arr) // 50)
    for i in range(0, len(t_arr), step):
        j = int(np.searchsorted(t_arr, t_arr[i] + win + 1e-9))
        if j - i < 10:
            continue
        std = q_arr[i:j].std(axis=0)
        score = float(std.max())
        if best is None or score < best[0]:
            best = (score, i, j)
    if best is None:
        raise OffsetError("no window with enough samples")
    score, i, j = best
    measured = q_arr[i:j].mean(axis=0)
    std = q_arr[i:j].std(axis=0)
    if score > MAX_STD_RAD:
        raise OffsetError(f"the robot was not still: joint std {score:.4f} rad > {MAX_STD_RAD} rad in the stillest "
                          f"{win:.2f} s (joint {robot.JOINT_NAMES[int(np.argmax(std))]})")
    reference = POSES[pose]
    offsets = measured - reference
    worst = float(np.abs(offsets).max())
    if worst > MAX_OFFSET_RAD:
        k = int(np.argmax(np.abs(offsets)))
        raise OffsetError(f"{robot.JOINT_NAMES[k]} is {offsets[k]:+.3f} rad from the {pose} pose (limit "
                          f"{MAX_OFFSET_RAD} rad): is the robot in the {pose} pose?")
    return {"offsets": offsets, "measured_q": measured, "reference_q": reference, "std_rad": std,
            "samples": int(j - i), "window_s": [round(t_arr[i] - t_arr[0], 4), round(t_arr[j - 1] - t_arr[0], 4)],
            "pose": pose, "warn": worst > WARN_OFFSET_RAD}


def write_offsets(path: str | Path, result: dict, log: str = "", operator: str = "") -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = {
        "format": FORMAT,
        "version": VERSION,
        "convention": "offset = q_measured - q_true; q_true = q - offset; q_des sent = q_des + offset",
        "joint_order": list(robot.JOINT_NAMES),
        "offsets": [round(float(v), 6) for v in result["offsets"]],
        "pose": result["pose"],
        "reference_q": [round(float(v), 6) for v in result["reference_q"]],
        "measured_q": [round(float(v), 6) for v in result["measured_q"]],
        "std_rad": [round(float(v), 6) for v in result["std_rad"]],
        "samples": result["samples"],
        "window_s": result["window_s"],
        "log": str(log),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "operator": operator,
    }
    path.write_text(json.dumps(rec, indent=2) + "\n")
    return path
