"""Parsing and validating what the operator types (pure functions; the wizard only displays).

Each parser returns a value or raises :class:`InputError` with the message the wizard shows
before asking again.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from calibration.parts import CatalogueError, Tube, check_measured

BUILD_CHOICES = {
    "y": "built as shown", "m": "built as shown, enter measured tube lengths", "e": "other parts fitted: enter them",
    "s": "skip this suggestion", "u": "undo the last trial", "q": "quit, resume later",
}
#: after the other parts are entered, before the trial
PARTS_CHOICES = {"y": "these parts are fitted: start the trial", "e": "enter the parts again",
                 "n": "back to the suggested build"}
#: after ``eat-deploy run`` did not start the trial
RETRY_CHOICES = {"r": "retry eat-deploy run", "s": "skip: discard this build", "q": "quit, resume later"}
RESULT_HELP = ("distance past the edge in metres (e.g. 0.42), 'w' walked through (the cap), 'f REASON' failed, "
               "'r' re-run, 's' skip (discard this build), 'q' quit")
#: what the result prompt offers, after "result of trial N"
RESULT_PROMPT = "metres past the edge (e.g. 0.42), w, f REASON, r, s or q > "
_ALIASES = {"yes": "y", "no": "n", "retry": "r", "measured": "m", "measure": "m", "edit": "e", "skip": "s",
            "undo": "u", "quit": "q", "exit": "q"}
_NUM = re.compile(r"^\s*([+-]?(?:\d+(?:\.\d*)?|\.\d+))\s*(m)?\s*$", re.IGNORECASE)


class InputError(ValueError):
    """Input the wizard rejects; the message says what is expected."""


@dataclass(frozen=True)
class ResultInput:
    kind: str  # "done", "failed" or a command: "rerun", "skip", "quit"
    result_m: float | None = None
    walked_through: bool = False
    reason: str | None = None


def parse_choice(text: str, choices: dict[str, str]) -> str:
    """One of ``choices``' keys (or a word for it: ``yes``, ``skip``, ``quit``...)."""
    t = text.strip().lower()
    t = _ALIASES.get(t, t)
    if t in choices:
        return t
    raise InputError(f"not understood: {text.strip()!r}; type one of " + ", ".join(
        f"{k} ({v})" for k, v in choices.items()))


def parse_build_choice(text: str) -> str:
    return parse_choice(text, BUILD_CHOICES)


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


def parse_measured(text: str, tube: Tube, default_m: float) -> float:
    """A measured tube length [m]; Enter keeps ``default_m``; refused more than 10 mm from the tube's nominal
    (:func:`calibration.parts.check_measured`, as ``calibrate morphology``)."""
    raw = text.strip()
    if not raw:
        return default_m
    n = _NUM.match(raw)
    if not n:
        raise InputError(f"not a length: {raw!r}; type metres, e.g. {tube.nominal_m:.3f}, or Enter for "
                         f"{default_m:.3f}")
    v = float(n.group(1))
    try:
        check_measured(tube, v)
    except CatalogueError as exc:
        raise InputError(str(exc)) from None
    return round(v, 5)


def parse_yes_no(text: str, default: bool | None = None) -> bool:
    t = text.strip().lower()
    if not t and default is not None:
        return default
    if t in ("y", "yes"):
        return True
    if t in ("n", "no"):
        return False
    raise InputError("please type y or n")
