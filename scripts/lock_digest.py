"""The digest of pyproject.toml's dependency tables, recorded in requirements.lock's header.

``scripts/lock`` writes it when it refreshes the lock; ``tests/test_lock.py`` recomputes it, so a
dependency changed in pyproject.toml without refreshing the lock fails the tests. Only the parsed
requirement lists count, so comments and formatting do not.

    python scripts/lock_digest.py [pyproject.toml]
"""

from __future__ import annotations

import hashlib
import json
import sys
import tomllib
from pathlib import Path

HEADER_KEY = "# pyproject-dependencies-sha256:"


def dependency_tables(pyproject: Path) -> dict[str, list[str]]:
    """Base dependencies under ``""`` and each extra under its name, whitespace-normalised and sorted."""
    project = tomllib.loads(Path(pyproject).read_text())["project"]
    tables = {"": project.get("dependencies", []), **project.get("optional-dependencies", {})}
    return {name: sorted("".join(r.split()) for r in reqs) for name, reqs in sorted(tables.items())}


def digest(pyproject: Path) -> str:
    blob = json.dumps(dependency_tables(pyproject), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()


if __name__ == "__main__":
    print(digest(Path(sys.argv[1] if len(sys.argv) > 1 else "pyproject.toml")))
