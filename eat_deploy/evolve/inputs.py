"""Parsing and validating what the operator types (pure functions; the wizard only displays).

Each parser returns a value or raises :class:`InputError` with the message the wizard shows
before asking again.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from calibration.parts import MAX_MEASURED_DEVIATION

BUILD_CHOICES = {
    "y": "built as shown", "m": "built as shown, enter measured tube lengths", "e": "other parts fitted: enter them",
    "s": "skip this suggestion", "u": "undo the last trial", "q": "quit (resume later)",
}
RESULT_HELP = ("distance past the edge in metres (e.g. 0.42), 'w' walked through (the cap), 'f REASON' failed, "
               "'r' re-run, 's' skip (discard this build), 'q' quit")
_ALIASES = {"yes": "y", "measured": "m", "measure": "m", "edit": "e", "skip": "s", "undo": "u", "quit": "q",
            "exit": "q"}
_NUM = re.compile(r"^\s*([+-]?(?:\d+(?:\.\d*)?|\.\d+))\s*(m)?\s*$", re.IGNORECASE)


class InputError(ValueError):
    """Input the wizard rejects; the message says what is expected."""


@dataclass(frozen=True)
class ResultInput:
    kind: str  # "done", "failed" or a command: "rerun", "skip", "quit"
    result_m: float | None = None
    walked_through: bool = False
    reason: str | None = None


def parse_build_choice(text: str) -> str:
    t = text.strip().lower()
    t = _ALIASES.get(t, t)
    if t in BUILD_CHOICES:
        return t
    raise InputError(f"not understood: {text.strip()!r}; type one of " + ", ".join(
        f"{k} ({v})" for k, v in BUILD_CHOICES.items()))


def parse_result(text: str, cap_m: float = 1.5) -> ResultInput:
    """A distance [m] in [0, cap], ``w``/``walked``, ``f REASON``, or ``r``/``s``/``q``."""
    raw = text.strip()
    low = raw.lower()
    if not raw:
        raise InputError(f"type the result: {RESULT_HELP}")
    if low in ("w", "walked", "walked through", "through", "cap"):
        return ResultInput("done", cap_m, walked_through=True)
    if low in ("r", "rerun", "re-run"):
        return ResultInput("rerun")
    if low in ("s", "skip", "discard"):
        return ResultInput("skip")
    if low in ("q", "quit", "exit"):
        return ResultInput("quit")
    if low in ("u", "undo"):
        raise InputError("undo is offered at the next build prompt: enter this trial's result first (or 's' to "
                         "discard this build, then 'u')")
    m = re.match(r"^(f|fail|failed)\b[\s:,-]*(.*)$", low)
    if m:
        reason = raw[len(raw) - len(m.group(2)):].strip() if m.group(2) else ""
        if not reason:
            raise InputError("a failed trial needs a reason, e.g. 'f fell at the edge' or 'f e-stop'")
        return ResultInput("failed", reason=reason)
    n = _NUM.match(raw)
    if not n:
        raise InputError(f"not a distance: {raw!r}; {RESULT_HELP}")
    v = float(n.group(1))
    if v < 0:
        raise InputError(f"a distance cannot be negative ({v:g} m); use 0 if it fell before the edge")
    if v > cap_m + 1e-9:
        raise InputError(f"{v:g} m is past the {cap_m:g} m cap: type 'w' (walked through), or check the units (metres)")
    if v >= cap_m - 1e-9:
        return ResultInput("done", cap_m, walked_through=True)
    return ResultInput("done", round(v, 4))


def parse_measured(text: str, nominal_m: float, default_m: float) -> float:
    """A measured tube length [m]; Enter keeps ``default_m``; must be within 10 mm of nominal."""
    raw = text.strip()
    if not raw:
        return default_m
    n = _NUM.match(raw)
    if not n:
        raise InputError(f"not a length: {raw!r}; type metres, e.g. {nominal_m:.3f}, or Enter for {default_m:.3f}")
    v = float(n.group(1))
    if abs(v - nominal_m) > MAX_MEASURED_DEVIATION:
        raise InputError(f"{v:g} m is more than {MAX_MEASURED_DEVIATION * 1000:.0f} mm from the tube's nominal "
                         f"{nominal_m:.3f} m: wrong tube, or not metres?")
    return round(v, 5)


def parse_spacers(text: str) -> list[str]:
    """``S40+S10``, ``S40 S10``, ``S40,S10`` or ``none``/empty."""
    raw = text.strip()
    if raw.lower() in ("", "none", "-", "0"):
        return []
    return [p for p in re.split(r"[+,\s]+", raw) if p]


def parse_yes_no(text: str, default: bool | None = None) -> bool:
    t = text.strip().lower()
    if not t and default is not None:
        return default
    if t in ("y", "yes"):
        return True
    if t in ("n", "no"):
        return False
    raise InputError("please type y or n")
