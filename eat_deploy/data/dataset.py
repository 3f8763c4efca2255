"""Expert trajectory datasets (HDF5, D4RL-style keys) for training EAT: schema, writer, reader.

Why HDF5 with flat per-step arrays: D4RL's layout (``observations``, ``actions``, ``rewards``,
``terminals``, ``timeouts``) is what Decision-Transformer code reads; per-step ``embodiment``
is EAT's extra token.  Trajectories are appended whole and the file is flushed after each
batch, so a killed collection leaves a valid file that ``collect`` resumes.  Every file
carries its observation layout and version: a reader refuses a file whose schema it does not
know rather than feeding a model silently wrong numbers.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eat_deploy.errors import UserError

FORMAT = "eat-deploy-expert-dataset"
FORMAT_VERSION = 1
#: key -> (trailing shape, dtype); leading dimension is the step
STEP_KEYS = {
    "observations": ((None,), np.float32),
    "actions": ((12,), np.float32),
    "rewards": ((), np.float32),
    "terminals": ((), np.bool_),
    "timeouts": ((), np.bool_),
    "embodiment": ((3,), np.float32),
    "shape_id": ((), np.int16),
}
#: per-trajectory index
TRAJ_KEYS = {"traj_start": np.int64, "traj_length": np.int32, "traj_shape_id": np.int16}
REQUIRED_ATTRS = ("format", "format_version", "obs_layout", "dt", "decimation", "command", "shapes",
                  "expert_ids", "randomization")


class DatasetError(UserError):
    """A dataset file that is missing, of another schema or version, or damaged."""


@dataclass
class Trajectory:
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    embodiment: np.ndarray
    shape_id: int


class Dataset:
    """An open, validated dataset; arrays are read lazily from HDF5 (``h5py`` datasets)."""

    def __init__(self, path: Path, h5) -> None:
        self.path = path
        self.h5 = h5
        self.attrs = {k: _attr(h5.attrs[k]) for k in h5.attrs}
        self.obs_dim = int(h5["observations"].shape[1])

    # arrays -------------------------------------------------------------------------------
    def __getitem__(self, key: str):
        if key not in STEP_KEYS and key not in TRAJ_KEYS:
            raise KeyError(key)
        return self.h5[key]

    def arrays(self) -> dict[str, np.ndarray]:
        """All step arrays in memory (D4RL ``get_dataset`` style)."""
        return {k: self.h5[k][...] for k in STEP_KEYS}

    @property
    def num_steps(self) -> int:
        return int(self.h5["observations"].shape[0])

    @property
    def num_trajectories(self) -> int:
        return int(self.h5["traj_start"].shape[0])

    @property
    def shapes(self) -> list[list[float]]:
        return self.attrs["shapes"]

    def trajectories(self, shape_id: int | None = None) -> Iterator[Trajectory]:
        """Iterate whole trajectories (optionally of one shape)."""
        starts, lengths, sids = (self.h5[k][...] for k in TRAJ_KEYS)
        for s, n, sid in zip(starts, lengths, sids, strict=True):
            if shape_id is not None and sid != shape_id:
                continue
            sl = slice(int(s), int(s) + int(n))
            yield Trajectory(*(self.h5[k][sl] for k in ("observations", "actions", "rewards", "terminals",
                                                         "timeouts", "embodiment")), int(sid))

    def close(self) -> None:
        self.h5.close()

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _attr(v):
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    if isinstance(v, np.generic):
        return v.item()
    return v


def validate(h5, path: Path) -> None:
    """Raise :class:`DatasetError` unless ``h5`` is a dataset of the schema this code reads."""
    fmt = _attr(h5.attrs.get("format", ""))
    if fmt != FORMAT:
        raise DatasetError(f"{path}: not an eat-deploy expert dataset (format {fmt!r}, expected {FORMAT!r})")
    ver = _attr(h5.attrs.get("format_version", -1))
    if ver != FORMAT_VERSION:
        raise DatasetError(f"{path}: dataset format version {ver}, this code reads version {FORMAT_VERSION} "
                           "(re-collect it with this version of eat-deploy)")
    missing = [a for a in REQUIRED_ATTRS if a not in h5.attrs]
    if missing:
        raise DatasetError(f"{path}: metadata attributes missing: {', '.join(missing)}")
    from sim_twin.policy_io import OBS_VERSION, layout_metadata, layout_named

    layout = _attr(h5.attrs["obs_layout"])
    if not isinstance(layout, dict) or layout.get("obs_version") != OBS_VERSION:
        raise DatasetError(f"{path}: observation layout version {layout.get('obs_version') if isinstance(layout, dict) else layout!r}"  # noqa: E501
                           f" != {OBS_VERSION} of sim_twin.policy_io")
    name = layout_named(layout.get("obs_layout"))
    if name is None or layout.get("obs_layout") != layout_metadata(name)["obs_layout"]:
        raise DatasetError(f"{path}: observation layout differs from sim_twin.policy_io's")
    n = None
    for key, (trail, dtype) in STEP_KEYS.items():
        if key not in h5:
            raise DatasetError(f"{path}: array {key!r} missing")
        d = h5[key]
        if n is None:
            n = d.shape[0]
        if d.shape[0] != n:
            raise DatasetError(f"{path}: {key} has {d.shape[0]} steps, observations {n}")
        want = (layout["obs_dim"],) if key == "observations" else trail
        if tuple(d.shape[1:]) != tuple(want):
            raise DatasetError(f"{path}: {key} has shape {d.shape}, expected (N, {', '.join(map(str, want))})")
        if d.dtype != np.dtype(dtype):
            raise DatasetError(f"{path}: {key} has dtype {d.dtype}, expected {np.dtype(dtype)}")
    for key in TRAJ_KEYS:
        if key not in h5:
            raise DatasetError(f"{path}: trajectory index {key!r} missing")
    starts, lengths = h5["traj_start"][...], h5["traj_length"][...]
    if len(starts) and (starts[-1] + lengths[-1] != n or np.any(starts[1:] != starts[:-1] + lengths[:-1])):
        raise DatasetError(f"{path}: trajectory index does not tile the {n} steps (damaged file?)")


def open_dataset(path: str | Path) -> Dataset:
    """Open and validate a dataset for reading; errors are :class:`DatasetError` with the reason."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such dataset file")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: not a readable HDF5 file ({exc})") from None
    try:
        validate(h5, path)
    except Exception:
        h5.close()
        raise
    return Dataset(path, h5)


class DatasetWriter:
    """Append-only writer: whole trajectories, flushed per batch; reopens a file to resume."""

    def __init__(self, path: str | Path, attrs: dict, obs_dim: int, resume: bool = True) -> None:
        import h5py

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and resume:
            self.h5 = h5py.File(self.path, "a")
            validate(self.h5, self.path)
            for k in ("shapes", "expert_ids", "dt", "decimation", "command"):
                old, new = _attr(self.h5.attrs[k]), json.loads(json.dumps(attrs[k]))
                if old != new:
                    self.h5.close()
                    raise DatasetError(f"{self.path}: cannot resume, its {k} ({old}) differs from this "
                                       f"collection's ({new}); use another --out or --overwrite")
        else:
            self.h5 = h5py.File(self.path, "w")
            for k, v in {"format": FORMAT, "format_version": FORMAT_VERSION, **attrs}.items():
                self.h5.attrs[k] = json.dumps(v) if isinstance(v, dict | list | tuple) else v
            for key, (trail, dtype) in STEP_KEYS.items():
                shape = (obs_dim,) if key == "observations" else trail
                self.h5.create_dataset(key, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                                       chunks=(4096, *shape), compression="lzf")
            for key, dtype in TRAJ_KEYS.items():
                self.h5.create_dataset(key, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(1024,))
            self.h5.attrs["complete"] = False
            self.h5.flush()

    def counts(self, nshapes: int) -> np.ndarray:
        """Finished trajectories per shape id."""
        return np.bincount(self.h5["traj_shape_id"][...].astype(np.int64), minlength=nshapes)

    def append(self, trajs: list[Trajectory]) -> None:
        if not trajs:
            return
        h5 = self.h5
        n0 = h5["observations"].shape[0]
        total = sum(len(t.rewards) for t in trajs)
        cols = {
            "observations": np.concatenate([t.observations for t in trajs]),
            "actions": np.concatenate([t.actions for t in trajs]),
            "rewards": np.concatenate([t.rewards for t in trajs]),
            "terminals": np.concatenate([t.terminals for t in trajs]),
            "timeouts": np.concatenate([t.timeouts for t in trajs]),
            "embodiment": np.concatenate([t.embodiment for t in trajs]),
            "shape_id": np.concatenate([np.full(len(t.rewards), t.shape_id) for t in trajs]),
        }
        for key, (_, dtype) in STEP_KEYS.items():
            d = h5[key]
            d.resize(n0 + total, axis=0)
            d[n0:] = cols[key].astype(dtype)
        lengths = np.array([len(t.rewards) for t in trajs])
        starts = n0 + np.concatenate([[0], np.cumsum(lengths)[:-1]])
        m0 = h5["traj_start"].shape[0]
        for key, vals in (("traj_start", starts), ("traj_length", lengths),
                          ("traj_shape_id", [t.shape_id for t in trajs])):
            h5[key].resize(m0 + len(trajs), axis=0)
            h5[key][m0:] = np.asarray(vals, dtype=TRAJ_KEYS[key])
        h5.flush()

    def close(self, complete: bool = False) -> None:
        if complete:
            self.h5.attrs["complete"] = True
        self.h5.close()


__all__ = ["Dataset", "DatasetError", "DatasetWriter", "Trajectory", "open_dataset", "validate"]
