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

import os
import stat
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


#: the largest text input a command reads (morphology records, joint offsets, twin parameters and policy
#: configs are a few KiB): a bigger file is refused before it is read
MAX_TEXT_BYTES = 16 * 2**20


def _kind(mode: int) -> str:
    """What a file that is neither a regular file nor a folder is, in words."""
    for test, name in ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def check_input_file(path: Path, what: str) -> os.stat_result:
    """``path`` is an existing regular file (a FIFO or a device would block or never end); else one line, exit 2."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise UserError(f"cannot read the {what} {path}: no such file") from None
    except OSError as exc:
        raise UserError(f"cannot read the {what} {path}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise UserError(f"cannot read the {what} {path}: it is a folder")
    if not stat.S_ISREG(st.st_mode):
        raise UserError(f"cannot read the {what} {path}: it is {_kind(st.st_mode)}, not a regular file")
    return st


def check_new_file(path: Path, what: str, force: bool = False) -> Path:
    """An output that must not replace anything by accident (``--log``): a new file, or with ``force`` an
    existing regular file (overwritten).  A symbolic link (its target would be written) and anything that
    is not a regular file are refused, with or without ``force``; then :func:`check_writable`."""
    path = Path(path)
    if path.is_symlink():
        raise UserError(f"refusing to write the {what} to {path}: it is a symbolic link (writing would replace "
                        f"its target, {os.path.realpath(path)}); give a new path")
    if path.exists():
        mode = path.stat().st_mode
        if stat.S_ISDIR(mode):
            raise UserError(f"cannot write the {what} to {path}: it is a folder")
        if not stat.S_ISREG(mode):
            raise UserError(f"cannot write the {what} to {path}: it is {_kind(mode)}, not a regular file")
        if not force:
            raise UserError(f"refusing to overwrite the {what} {path}: it exists; give a new path, or --force")
    return check_writable(path, what)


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
    if full.exists() and not folder and not stat.S_ISREG(full.stat().st_mode):  # opening a FIFO would block
        raise UserError(f"cannot write the {what} to {path}: it is {_kind(full.stat().st_mode)}, not a regular file")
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
    """The UTF-8 text of the input file ``path`` (a regular file of at most :data:`MAX_TEXT_BYTES`); else one
    line naming the file, exit 2."""
    path = Path(path)
    size = check_input_file(path, what).st_size
    too_big = f"the {what} {path} is too big ({{:.0f}} MiB; at most {MAX_TEXT_BYTES / 2**20:.0f} MiB)"
    if size > MAX_TEXT_BYTES:
        raise UserError(too_big.format(size / 2**20))
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_TEXT_BYTES + 1)  # never more, even if the file grows meanwhile
    except OSError as exc:
        raise UserError(f"cannot read the {what} {path}: {exc.strerror or exc}") from None
    if len(data) > MAX_TEXT_BYTES:
        raise UserError(too_big.format(len(data) / 2**20))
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
