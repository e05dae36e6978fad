"""Argument types shared by the ``tvpose`` subcommands."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Callable

#: Set to 1 to see the traceback behind a ``tvpose <command>: error: ...`` line (a bug can raise
#: the same ``ValueError`` as bad input).
TRACEBACK_VARIABLE = "TVPOSE_TRACEBACK"


def report_error(command: str, error: BaseException) -> int:
    """Print ``tvpose <command>: error: <message>`` to stderr and return the exit status 1.

    With the environment variable ``TVPOSE_TRACEBACK`` set (to anything but ``0``) the error is
    raised again instead, with its traceback. Call it in the ``except`` clause.
    """
    if os.environ.get(TRACEBACK_VARIABLE, "0") not in ("", "0"):
        raise error
    print(f"tvpose {command}: error: {error}", file=sys.stderr)
    return 1


def _int_at_least(lowest: int, kind: str) -> Callable[[str], int]:
    # An argparse type: an integer >= lowest; the error names what was given.
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a {kind} integer, instead got {text!r}") from None
        if value < lowest:
            raise argparse.ArgumentTypeError(f"must be a {kind} integer, instead got {value}")
        return value

    parse.__name__ = f"{kind.replace('-', '_')}_int"  # argparse names the type in some messages
    return parse


#: An ``argparse`` type: an integer >= 1 (the error names what was given).
positive_int = _int_at_least(1, "positive")
#: An ``argparse`` type: an integer >= 0 (the error names what was given).
non_negative_int = _int_at_least(0, "non-negative")


def unit_interval(text: str) -> float:
    """An ``argparse`` type: a number in ``[0, 1]`` (a score threshold); the error names what was given."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], instead got {text!r}") from None
    if not 0.0 <= value <= 1.0:  # NaN too
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], instead got {value}")
    return value
