"""What the command line reports as the user's to fix: one line, exit code 2, no traceback.

Exceptions that mean "fix your input or your machine" (a missing simulator, missing weights, a bad
grid spec, a locked run folder ...) mix in `UserFacingError`; the command line also treats the
built-in ValueError / KeyError / FileNotFoundError / FileExistsError / NotADirectoryError families
as user errors (bad values, missing paths). `ROBOT_DIFT_DEBUG=1` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Callable, Sequence

from robot_dift.constants import PROG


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


class CommandParser(argparse.ArgumentParser):
    """argparse, with a bad option reported on one line (its usage is one `--help` away)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def run_command(register_cli: Callable[[argparse._SubParsersAction], None], argv: Sequence[str]) -> int:
    """`robot-dift ARGV` for the command whose parser `register_cli` adds (ARGV[0] names it): parse,
    record the exact command line on the arguments, run; a user error is one line on stderr, exit 2."""
    # the libraries' own load/save progress bars ("Loading weights", "Writing model shards") are
    # noise in a command's output; the project's bars (training, evaluation) are its own tqdm
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    argv = list(argv)
    parser = CommandParser(prog=PROG)
    sub = parser.add_subparsers(dest="command", required=True)  # sub-parsers are CommandParser too
    register_cli(sub)
    args = parser.parse_args(argv)
    args.command_line = shlex.join([PROG, *argv])  # results record the exact command
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as err:
        if os.environ.get("ROBOT_DIFT_DEBUG"):
            raise
        print(
            f"{PROG} {argv[0]}: error: {one_line(err)} (ROBOT_DIFT_DEBUG=1 shows the traceback)",
            file=sys.stderr,
        )
        return 2
