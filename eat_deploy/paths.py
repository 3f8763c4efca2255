"""Where commands write: the working directory or the path given, never the installed package.

One rule (docs/calibration.md#where-commands-write): a command writes what ``--out`` names, else
below ``./runs/<command>/`` in the working directory.  The package's own files (bundled policies,
``calibration/data``) are read-only defaults.  A calibration a user writes is read back first:
``./runs/calibrate/`` before the bundled ``calibration/data`` (:data:`calibration.WORK_DIR`).

Every output is checked before the work starts (:func:`check_writable`), so a long fit or a
training run never ends in an unwritable path; every text input is checked to be readable UTF-8
(:func:`check_text`), so a wrong file is named in one line instead of a decoder's message.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from eat_deploy.errors import UserError

#: the root of every command's default outputs, relative to the working directory
RUNS = Path("runs")


def command_dir(command: str) -> Path:
    """The default output folder of ``eat-deploy COMMAND ...``, relative to the working directory.

    ``calibrate`` -> ``runs/calibrate`` (calibration.WORK_DIR, which the calibration library also
    reads from); ``experts`` -> ``runs/experts``.
    """
    return RUNS / command


#: ``experts train``: checkpoints and logs (--runs), and the expert registry it builds (--out)
EXPERTS_RUNS = command_dir("experts")
EXPERTS_REGISTRY = EXPERTS_RUNS / "registry"


def check_writable(path: Path, what: str, folder: bool = False) -> Path:
    """``path`` (a file, or a folder with ``folder``) can be written; else one line, exit 2.

    Nothing is created: the deepest existing folder on the way must take a new file (probed with
    a temporary file, so a read-only mount fails here even for root).
    """
    path = Path(path)
    full = path.absolute()
    if full.exists() and full.is_dir() != folder:
        kind = "a folder" if full.is_dir() else "a file"
        raise UserError(f"cannot write the {what} to {path}: it is {kind}")
    if not folder and full.exists():
        try:
            with open(full, "a"):
                pass
        except OSError as exc:
            raise UserError(f"cannot write the {what} to {path}: {exc.strerror}") from None
        return path
    existing = full if folder else full.parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(f"cannot write the {what} to {path}: {existing} is a file, not a folder")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exc:
        raise UserError(f"cannot write the {what} to {path}: {existing}: {exc.strerror}") from None
    return path


def read_text(path: Path, what: str) -> str:
    """The UTF-8 text of the input file ``path``; else one line naming the file, exit 2."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except IsADirectoryError:
        raise UserError(f"cannot read the {what} {path}: it is a folder") from None
    except OSError as exc:
        raise UserError(f"cannot read the {what} {path}: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{path} is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
                        f"expected the {what}") from None


def check_text(path: Path | None, what: str) -> Path | None:
    """``path`` (None passes) is a readable UTF-8 text file: the check before a library reads it."""
    if path is not None:
        read_text(path, what)
    return path
