"""Regenerate the Python LCM modules from ``lcm_types/lcm/*.lcm``.

    python -m lcm_types.regenerate            # rewrite the committed modules in lcm_types/
    python -m lcm_types.regenerate --check    # exit 1 if the committed modules are out of date
    python -m lcm_types.regenerate --out DIR  # write them somewhere else

Runs ``lcm-gen --python --ppath OUT lcm_types/lcm/*.lcm`` in one invocation. None of the sources
declares a ``package`` (the Cheetah types must keep their bare names, and a package statement would
carry over to later files of the same run), so every struct becomes a flat module ``OUT/<name>.py``.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from importlib import resources
from pathlib import Path

__all__ = ["LcmGenNotFoundError", "PACKAGE_DIR", "find_lcm_gen", "generate", "main", "sources"]

PACKAGE_DIR = Path(__file__).resolve().parent


class LcmGenNotFoundError(RuntimeError):
    """``lcm-gen`` is not on PATH."""


def find_lcm_gen() -> str:
    """Path of the ``lcm-gen`` executable (shipped by the ``lcm`` pip package)."""
    exe = shutil.which("lcm-gen")
    if exe is None:
        raise LcmGenNotFoundError(
            "lcm-gen not found on PATH. It ships with the LCM Python package: "
            "`pip install 'lcm>=1.5.3'` (then make sure the environment's bin/ directory is on PATH)."
        )
    return exe


def sources() -> list[Path]:
    """The ``.lcm`` source files of the package, sorted by name."""
    root = resources.files("lcm_types").joinpath("lcm")
    paths = sorted(Path(str(entry)) for entry in root.iterdir() if entry.name.endswith(".lcm"))
    if not paths:
        raise FileNotFoundError(f"no .lcm files in {root}")
    return paths


def generate(out_dir: Path) -> list[Path]:
    """Run lcm-gen on every ``.lcm`` source, writing Python modules into ``out_dir``.

    Returns the paths of the generated files (sorted). Generation happens in a scratch directory
    first, so a failing lcm-gen leaves ``out_dir`` untouched and only lcm-gen's own output is
    reported (other files in ``out_dir``, such as ``__init__.py``, are left alone).
    """
    exe = find_lcm_gen()
    out_dir = Path(out_dir)
    srcs = sources()
    with tempfile.TemporaryDirectory(prefix="lcm_gen_") as tmp:
        cmd = [exe, "--python", "--ppath", tmp, *map(str, srcs)]
        result = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            raise RuntimeError(
                f"lcm-gen failed (exit {result.returncode}): {' '.join(cmd)}\n{result.stdout}{result.stderr}"
            )
        produced = sorted(p for p in Path(tmp).rglob("*.py") if p.is_file())
        if not produced:
            raise RuntimeError(f"lcm-gen produced no Python files: {' '.join(cmd)}")
        written: list[Path] = []
        for src in produced:
            dest = out_dir / src.relative_to(tmp)
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dest)
            written.append(dest)
    return written


def _check(target: Path) -> int:
    with tempfile.TemporaryDirectory(prefix="lcm_check_") as tmp:
        fresh = generate(Path(tmp))
        stale = []
        for path in fresh:
            committed = target / path.relative_to(tmp)
            if not committed.is_file() or committed.read_bytes() != path.read_bytes():
                stale.append(committed)
    for path in stale:
        print(f"out of date: {path}", file=sys.stderr)
    if stale:
        print("run `python -m lcm_types.regenerate` and commit the result", file=sys.stderr)
        return 1
    print(f"{len(fresh)} generated modules in {target} are up to date")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lcm_types.regenerate", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--out", type=Path, default=PACKAGE_DIR, help="output folder (default: the package)")
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 when out of date")
    args = parser.parse_args(argv)
    try:
        if args.check:
            return _check(args.out)
        written = generate(args.out)
    except (LcmGenNotFoundError, RuntimeError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
