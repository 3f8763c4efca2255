"""requirements.lock agrees with pyproject.toml, and the environment under test is the lock's."""

from __future__ import annotations

import importlib.util
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parent.parent
LOCK = ROOT / "requirements.lock"
#: the project itself, and the installer venv brings: never pinned in the lock
NOT_LOCKED = {"eat-deploy", "pip"}


def _lock_digest():
    spec = importlib.util.spec_from_file_location("lock_digest", ROOT / "scripts" / "lock_digest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def locked() -> dict[str, Version]:
    pins = {}
    for line in LOCK.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            req = Requirement(line)
            (spec,) = req.specifier
            assert spec.operator == "==", f"requirements.lock: {line!r} is not an exact pin"
            pins[canonicalize_name(req.name)] = Version(spec.version)
    return pins


def project_requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in project["optional-dependencies"].values():
        reqs += [Requirement(r) for r in extra]
    return [r for r in reqs if canonicalize_name(r.name) != "eat-deploy"]


def test_lock_was_refreshed_after_the_last_dependency_change():
    digest = _lock_digest()
    header = [line for line in LOCK.read_text().splitlines() if line.startswith(digest.HEADER_KEY)]
    assert header, f"requirements.lock has no '{digest.HEADER_KEY}' line: refresh it with scripts/lock"
    recorded = header[0].split(":", 1)[1].strip()
    assert recorded == digest.digest(ROOT / "pyproject.toml"), \
        "pyproject.toml's dependencies changed since requirements.lock was written: run scripts/lock"


def test_every_declared_dependency_is_pinned_within_its_range():
    pins = locked()
    for req in project_requirements():
        name = canonicalize_name(req.name)
        assert name in pins, f"{req} is declared in pyproject.toml but not pinned in requirements.lock"
        assert req.specifier.contains(pins[name], prereleases=True), \
            f"requirements.lock pins {name}=={pins[name]}, outside pyproject.toml's {req}"


def _vendored(dist) -> bool:
    """A package's private copy of another (ray ships psutil and colorama in ray/thirdparty_files/ and puts that
    folder on sys.path when imported): not installed by pip, not the lock's business."""
    path = getattr(dist, "_path", None)
    return path is not None and "thirdparty_files" in Path(path).parts


def test_this_environment_is_the_lock():
    """Every installed distribution is pinned, at its installed version (a local label like +cpu aside)."""
    pins = locked()
    drift = []
    for dist in metadata.distributions():
        name = canonicalize_name(dist.metadata["Name"])
        if name in NOT_LOCKED or _vendored(dist):
            continue
        version = Version(Version(dist.version).public)
        if pins.get(name) != version:
            drift.append(f"{name} {version} (lock: {pins.get(name, 'absent')})")
    assert not drift, "installed packages differ from requirements.lock: " + ", ".join(sorted(drift))
