"""The JSON of the viewer topics (MCAP export, live view): every float a JSON number, one type per field.

Foxglove Studio's and Lichtblick's JSON-schema parser takes one string ``"type"`` per field, so a float field
is ``"type": "number"`` and its value is always a JSON number, never ``null``.  JSON has no NaN or infinity:
+Inf is written ``1e999`` and -Inf ``-1e999`` (numbers that JSON parsers, JavaScript's and Python's, read back
as +-Infinity), and NaN ``1e999`` too; every non-finite value is named in the message's ``nonfinite`` list
(``"q_des[3]=nan"``), which is there only when there is one.
"""

from __future__ import annotations

import json
import math

#: the property that names a message's non-finite values (``field[i]=nan|inf|-inf``)
NONFINITE = "nonfinite"
NONFINITE_SCHEMA = {"type": "array", "items": {"type": "string"},
                    "description": "the non-finite values, written +-1e999: field[index]=nan, inf or -inf"}
_POS, _NEG = "\u0000eat+inf\u0000", "\u0000eat-inf\u0000"


def dumps(message: dict) -> bytes:
    """``message`` as compact JSON bytes, non-finite floats as above."""
    found: list[str] = []

    def plain(v, path: str):
        if isinstance(v, float) and not math.isfinite(v):
            found.append(f"{path}={'nan' if math.isnan(v) else 'inf' if v > 0 else '-inf'}")
            return _NEG if v < 0 else _POS
        if isinstance(v, list | tuple):
            return [plain(x, f"{path}[{i}]") for i, x in enumerate(v)]
        if isinstance(v, dict):
            return {k: plain(x, f"{path}.{k}" if path else k) for k, x in v.items()}
        return v

    out = plain(message, "")
    if found:
        out[NONFINITE] = found
    text = json.dumps(out, allow_nan=False, separators=(",", ":"))
    return text.replace(json.dumps(_POS), "1e999").replace(json.dumps(_NEG), "-1e999").encode()


__all__ = ["NONFINITE", "NONFINITE_SCHEMA", "dumps"]
