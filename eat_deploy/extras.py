"""Which optional extra installs which module, and the one line that says so.

The base install is the robot's (``eat-deploy run``); everything else comes in an extra of
``pyproject.toml``. A command that imports a module of a missing extra is told, in one line,
what to install (``eat_deploy.cli.main``), instead of dying with a traceback.
"""

from __future__ import annotations

import importlib.util
import json
import shlex
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from urllib.parse import unquote, urlparse

DISTRIBUTION = "eat-deploy"
#: the pinned versions the suite passes with, at the root of a source checkout
LOCK = "requirements.lock"


@dataclass(frozen=True)
class ExtraModule:
    """One top-level module that only an extra installs."""

    label: str  #: what the user reads
    requirement: str  #: the pyproject requirement that brings it (tests check it is in each extra)
    extras: tuple[str, ...]  #: extras that install it; the first is suggested unless the command names another


#: top-level import name -> what installs it. matplotlib is in [train], [evolve] and [replay]:
#: a command is told the extra it belongs to (``replay ...`` [replay], ``eval`` [train]), any other all three.
OPTIONAL_MODULES: dict[str, ExtraModule] = {
    "mujoco": ExtraModule("MuJoCo", "mujoco", ("twin",)),
    "scipy": ExtraModule("SciPy", "scipy", ("calibrate",)),
    "torch": ExtraModule("PyTorch", "torch", ("train",)),
    "rsl_rl": ExtraModule("rsl-rl-lib", "rsl-rl-lib", ("train",)),
    "h5py": ExtraModule("h5py", "h5py", ("train",)),
    "onnx": ExtraModule("ONNX", "onnx", ("train",)),
    "onnxscript": ExtraModule("onnxscript", "onnxscript", ("train",)),
    "skopt": ExtraModule("scikit-optimize", "scikit-optimize", ("evolve",)),
    "sklearn": ExtraModule("scikit-learn", "scikit-optimize", ("evolve",)),
    "matplotlib": ExtraModule("matplotlib", "matplotlib", ("train", "evolve", "replay")),
    "mcap": ExtraModule("mcap", "mcap", ("replay",)),
    "foxglove": ExtraModule("foxglove-sdk", "foxglove-sdk", ("foxglove", "replay")),
    "ray": ExtraModule("Ray", "ray", ("ray",)),
}


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a blocking finder, a broken parent
        return False


def missing_optional(exc: ModuleNotFoundError) -> ExtraModule | None:
    """The extra's module behind ``exc`` when it is simply not installed, else None (a real bug).

    A missing submodule of an installed package (``mujoco.viewer``) or a missing dependency of an
    optional package is a broken install, not a missing extra, and keeps its traceback.
    """
    top = (exc.name or "").partition(".")[0]
    entry = OPTIONAL_MODULES.get(top)
    if entry is None or _installed(top):
        return None
    return entry


#: commands that live in an extra not named after them
COMMAND_AREAS = {"eval": "train", "report": "train", "experts": "train", "collect": "train"}


def suggested_extras(entry: ExtraModule, command_words: list[str]) -> tuple[str, ...]:
    """The extra a command should install: the one the command belongs to, else all that carry it."""
    areas = [COMMAND_AREAS.get(w, w) for w in command_words]
    named = [x for x in entry.extras if x in areas]
    return tuple(named[:1]) or entry.extras


def install_command(extra: str) -> str:
    """How to add ``extra`` to this install: from the source folder it came from (with its lock), else by name."""
    source = _source_dir()
    if source is None:
        return f"pip install {shlex.quote(f'{DISTRIBUTION}[{extra}]')}"
    editable, path = source
    lock = Path(path) / LOCK
    constraint = f"-c {shlex.quote(str(lock))} " if lock.is_file() else ""
    return f"pip install {constraint}{'-e ' if editable else ''}{shlex.quote(f'{path}[{extra}]')}"


def _source_dir() -> tuple[bool, str] | None:
    """(editable, folder) of a pip install from a local folder that still exists (PEP 610)."""
    try:
        text = metadata.distribution(DISTRIBUTION).read_text("direct_url.json")
    except metadata.PackageNotFoundError:
        return None
    if not text:
        return None
    info = json.loads(text)
    url = urlparse(info.get("url", ""))
    if url.scheme != "file" or "dir_info" not in info:
        return None
    path = Path(unquote(url.path))
    if not (path / "pyproject.toml").is_file():
        return None
    return bool(info["dir_info"].get("editable")), str(path)


def missing_extra_message(command: str, entry: ExtraModule, command_words: list[str]) -> str:
    """``eat-deploy demo needs MuJoCo: pip install 'eat-deploy[twin]'`` (one line)."""
    how = " or ".join(install_command(x) for x in suggested_extras(entry, command_words))
    return f"{command} needs {entry.label}: {how}"
