"""User-facing errors: printed as one clear line, never as a traceback."""

from __future__ import annotations

from eat_deploy.exit_codes import ExitCode


class UserError(Exception):
    """A mistake in the user's input or environment. ``exit_code`` is what the CLI returns."""

    def __init__(self, message: str, exit_code: int = ExitCode.USAGE) -> None:
        super().__init__(message)
        self.exit_code = exit_code
