"""Numbers in one-line messages: a value as the user gave it, never a 300-digit expansion (``1e308``) and
never rounded onto the bound it broke (``-1.0000001`` is not "-1")."""

from __future__ import annotations


def shown(value: float) -> str:
    """``value`` in its shortest exact form: '1e+308', '-1.0000001', '0.35', '2'."""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text
