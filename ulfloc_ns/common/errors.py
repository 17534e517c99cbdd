"""One error type for user mistakes, reported once at each entry point as a one-line message."""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import Iterator


class UserError(ValueError):
    """A mistake in the user's input: a missing or malformed file, a bad line, a setting that cannot
    work. The message names the file (and line) and the problem."""


EXIT_CODE = 2


@contextmanager
def reported(program: str) -> Iterator[None]:
    """Runs a command's body: a UserError (or Ctrl-C) ends it with one line on stderr and exit status 2
    (130 for Ctrl-C), never a traceback."""
    try:
        yield
    except UserError as e:
        print(f"{program}: error: {e}", file=sys.stderr)
        sys.exit(EXIT_CODE)
    except KeyboardInterrupt:
        print(f"{program}: interrupted; finished work is kept and a rerun resumes", file=sys.stderr)
        sys.exit(130)


def report_uncaught(program: str) -> None:
    """Makes an uncaught UserError end `program` (a command we do not own, as ns-train running our
    dataparsers) with one line on stderr and exit status 2; any other exception is reported as before."""
    previous = sys.excepthook

    def hook(kind, value, tb) -> None:
        if issubclass(kind, UserError):
            print(f"{program}: error: {value}", file=sys.stderr)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(EXIT_CODE)  # an excepthook cannot choose the exit status otherwise
        previous(kind, value, tb)

    if not getattr(sys.excepthook, "reports_user_errors", False):
        hook.reports_user_errors = True  # type: ignore[attr-defined]
        sys.excepthook = hook
