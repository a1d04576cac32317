"""What the command line reports as the user's to fix: one line, exit code 2, no traceback.

Exceptions that mean "fix your input or your machine" (a missing simulator, missing weights, a bad
grid spec, a locked run folder ...) mix in `UserFacingError`; the command line also treats the
built-in ValueError / KeyError / FileNotFoundError / FileExistsError / NotADirectoryError families
as user errors (bad values, missing paths). `ROBOT_DIFT_DEBUG=1` shows the traceback instead.
"""

from __future__ import annotations


class UserFacingError(Exception):
    """Mixin: an error whose message tells the user what to fix (reported without a traceback)."""


USER_ERRORS: tuple[type[BaseException], ...] = (
    UserFacingError,
    ValueError,
    KeyError,
    FileNotFoundError,
    FileExistsError,
    NotADirectoryError,
    IsADirectoryError,
)


def one_line(err: BaseException) -> str:
    """The error's message on one line (KeyError's repr quotes dropped, newlines joined)."""
    msg = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
    return " ".join(str(msg).split()) or type(err).__name__
