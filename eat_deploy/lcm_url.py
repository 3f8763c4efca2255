"""``--lcm-url``: which LCM network a command joins, and opening it.

One rule for every command that talks LCM (run, twin, replay --republish, calibrate excite): the
URL given, else ``$LCM_DEFAULT_URL``, else LCM's own default (udpm, host-only ``ttl=0``).
"""

from __future__ import annotations

import os


def resolve_url(url: str | None) -> str | None:
    """The URL a command uses; None means LCM's own default."""
    return url or os.environ.get("LCM_DEFAULT_URL") or None


def open_lcm(url: str | None):
    """(an ``lcm.LCM`` instance, the URL used or None); a URL LCM refuses is a user error (exit 2)."""
    import lcm

    from eat_deploy.errors import UserError

    url = resolve_url(url)
    try:
        return (lcm.LCM(url) if url else lcm.LCM()), url
    except RuntimeError as exc:
        raise UserError(f"cannot open LCM URL {url!r}: {exc}") from None
