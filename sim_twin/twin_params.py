"""Twin parameter files: identified values that replace the model's nominal defaults.

Written by ``eat-deploy calibrate twin`` and read by ``eat-deploy twin --params FILE``.
Schema (JSON, every key optional)::

    {"version": 1, "latency_s": 0.004, "joint_damping": [12], "joint_friction": [12],
     "kp_scale": [12], "kd_scale": [12], "torque_limit": [12]}
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sim_twin.actuation import ActuatorParams

VERSION = 1
_ARRAYS = ("joint_damping", "joint_friction", "kp_scale", "kd_scale", "torque_limit")


def load_twin_params(path: Path) -> dict:
    """Keyword arguments for :class:`sim_twin.twin.Twin` from a parameter file."""
    try:
        raw = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable twin parameter file ({exc})") from None
    except RecursionError:
        raise ValueError(f"{path}: not a twin parameter file (nested too deeply)") from None
    if not isinstance(raw, dict) or raw.get("version") != VERSION:
        raise ValueError(f"{path}: expected a twin parameter file with version {VERSION}")
    arrays = {}
    for key in _ARRAYS:
        if key in raw:
            value = np.asarray(raw[key], dtype=np.float64)
            if value.shape not in ((), (12,)) or not np.all(np.isfinite(value)) or np.any(value < 0):
                raise ValueError(f"{path}: {key} must be a non-negative number or 12 numbers")
            arrays[key] = np.broadcast_to(value, (12,)).copy()
    kwargs: dict = {}
    if "latency_s" in raw:
        latency = float(raw["latency_s"])
        if not 0.0 <= latency <= 0.2:
            raise ValueError(f"{path}: latency_s must be in [0, 0.2] s")
        kwargs["latency_s"] = latency
    for key in ("joint_damping", "joint_friction"):
        if key in arrays:
            kwargs[key] = arrays.pop(key)
    if arrays:
        kwargs["actuator"] = ActuatorParams(**arrays)
    return kwargs


def save_twin_params(path: Path, **values) -> None:
    """Write a parameter file (numpy arrays become lists)."""
    out = {"version": VERSION}
    for key, value in values.items():
        out[key] = np.asarray(value).tolist() if isinstance(value, np.ndarray) else value
    Path(path).write_text(json.dumps(out, indent=2) + "\n")
